"""What the field reports of a visual servo: its final pose, by how far it ended from the goal.

A run *converges* when it ends within a roll error and a position error: 1 deg and 5 mm here, and
the field's common 1 cm and 1 deg (CONVERGED). The position error is the gripper axis's distance
from the object's grasp centre in the table plane (``KatanaPhysics.grasp_offset_m``); the roll
error the grasp error (``roll_error_deg``). Reported over the precise task's episodes, where the
object stands anywhere near its place; the paper's task judges the roll alone.
"""

from __future__ import annotations

import numpy as np

CONVERGED = (("1deg_5mm", 1.0, 5.0), ("1deg_10mm", 1.0, 10.0))   # (name, deg, mm)


def pose_figures(results: list[dict]) -> dict:
    """The position error's mean, median, p95 and max (mm), the converged shares, and the fine
    phase's mean commands, over episodes that report a position (the precise task's)."""
    rows = [r for r in results if r.get("position_error_mm") is not None]
    if not rows:
        return {}
    position = np.array([r["position_error_mm"] for r in rows])
    roll = np.array([r["error_deg"] for r in rows])
    return {"mean_position_mm": float(position.mean()), "median_position_mm": float(np.median(position)),
            "p95_position_mm": float(np.percentile(position, 95)), "max_position_mm": float(position.max()),
            "converged": {name: float(np.mean((roll <= deg) & (position <= mm))) for name, deg, mm in CONVERGED},
            "mean_fine_steps": float(np.mean([r.get("fine_steps", 0) for r in rows]))}


def pose_line(report: dict) -> str:
    """The position figures and converged shares in a phrase ("" when there are none)."""
    if "mean_position_mm" not in report:
        return ""
    shares = report["converged"]
    fine = f", fine phase {report['mean_fine_steps']:.1f} commands" if report.get("task") == "precise" else ""
    return (f"; position error {report['mean_position_mm']:.2f} mm (p95 {report['p95_position_mm']:.2f}, max "
            f"{report['max_position_mm']:.2f}), converged {shares['1deg_5mm']:.0%} within 1 deg and 5 mm, "
            f"{shares['1deg_10mm']:.0%} within 1 deg and 1 cm{fine}")
