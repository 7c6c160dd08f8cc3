"""What the field reports of a visual servo: its final pose, by how far it ended from the goal.

A run *converges* when it ends within a roll error and a position error: 1 deg and 5 mm here, and
the field's common 1 cm and 1 deg (CONVERGED). The position error is the gripper axis's distance
from the object's grasp centre in the table plane (``KatanaPhysics.grasp_offset_m``); the roll
error the grasp error (``roll_error_deg``). Reported over the precise task's episodes, where the
object stands anywhere near its place; the paper's task judges the roll alone.

The **floor** of an episode's cell (``floor_of``): where a controller that knows the true pose
ends with one command to it, through the same joint noise (drawn anew, as the physics draws it at
every command). The precise task's position targets are the floor's on the same rolls and
placements (``services/evaluation/targets.py``).
"""

from __future__ import annotations

import numpy as np

CONVERGED = (("1deg_5mm", 1.0, 5.0), ("1deg_10mm", 1.0, 10.0))   # (name, deg, mm)


def floor_of(env, object_roll_deg: float, seed: int) -> dict:
    """The floor of the cell as the episode left it (its object's roll and placement): the exact
    goal pose over the object's grasp centre, commanded once with the env's joint noise (drawn
    from ``seed``); its roll and position errors."""
    from services.task import GOAL_ELEVATION_DEG

    physics = env.physics
    placement = physics.placement_offset_mm
    physics.move_to(GOAL_ELEVATION_DEG, env.goal_rolls(object_roll_deg)[0], env.joint_noise_deg,
                    np.random.default_rng([seed, 1]), aim_mm=placement)
    return {"error_deg": env.roll_error(physics.achieved_pose().gripper_roll_deg, object_roll_deg)[0],
            "position_error_mm": physics.grasp_offset_m() * 1000.0, "placement_offset_mm": list(placement)}


def floor_figures(floors: list[dict]) -> dict:
    """The floor's roll error (mean, p95, max), position error and converged shares."""
    roll = np.array([f["error_deg"] for f in floors])
    return {"mean_error_deg": float(roll.mean()), "p95_error_deg": float(np.percentile(roll, 95)),
            "max_error_deg": float(roll.max()),
            **{k: v for k, v in pose_figures(floors).items() if k != "mean_fine_steps"}}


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
    floor = report.get("floor")
    floor = "" if not floor else (
        f"; the floor (the true pose, one noisy command) roll {floor['mean_error_deg']:.2f} / {floor['p95_error_deg']:.2f} / "
        f"{floor['max_error_deg']:.2f} deg, position p95 {floor['p95_position_mm']:.2f} max {floor['max_position_mm']:.2f} "
        f"mm, converged {floor['converged']['1deg_10mm']:.0%} within 1 deg and 1 cm")
    return (f"; position error {report['mean_position_mm']:.2f} mm (p95 {report['p95_position_mm']:.2f}, max "
            f"{report['max_position_mm']:.2f}), converged {shares['1deg_5mm']:.0%} within 1 deg and 5 mm, "
            f"{shares['1deg_10mm']:.0%} within 1 deg and 1 cm{fine}{floor}")
