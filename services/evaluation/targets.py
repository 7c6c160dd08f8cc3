"""The quality targets a controller is held to, and what a report says of them.

The paper's task, over the evaluated object rolls: mean grasp error <= 2 deg, p95 <= 5, max <= 10,
every episode at the top; under a changed light the mean may be 2.5 deg. The precise task (the
object anywhere, the grasp pose to a fraction of a roll step): mean <= 0.5 deg, p95 <= 1.2, max
<= 2.5, and 95% of the episodes converged within 1 cm and 1 deg (the field's test); its position
targets are the floor's (a controller that knows the pose and makes one noisy command:
``bench/precision.py``), which no report alone can hold.
"""

from __future__ import annotations

QUALITY = {"mean_error_deg": 2.0, "p95_error_deg": 5.0, "max_error_deg": 10.0}
UNDER_LIGHT = {**QUALITY, "mean_error_deg": 2.5}
PRECISE = {"mean_error_deg": 0.5, "p95_error_deg": 1.2, "max_error_deg": 2.5}
MIN_CONVERGED = ("1deg_10mm", 0.95)       # the share converged within 1 cm and 1 deg, at least
_SHORT = {"mean_error_deg": "mean", "p95_error_deg": "p95", "max_error_deg": "max"}


def targets_for(report: dict) -> dict:
    """The roll targets of the report's task (``task``: "precise", else the paper's)."""
    return PRECISE if report.get("task") == "precise" else QUALITY


def missed(report: dict, targets: dict | None = None) -> list[str]:
    """The targets ``report`` (eval.json's figures) misses, each as "max 12.30 > 10 deg"."""
    targets = targets_for(report) if targets is None else targets
    out = [f"{_SHORT[k]} {report[k]:.2f} > {v:g} deg" for k, v in targets.items() if report[k] > v]
    if report.get("task") == "precise" and report["converged"][MIN_CONVERGED[0]] < MIN_CONVERGED[1]:
        out.append(f"converged within 1 cm and 1 deg {report['converged'][MIN_CONVERGED[0]]:.1%} < "
                   f"{MIN_CONVERGED[1]:.0%}")
    if report["reached_top_rate"] < 1.0:
        out.append(f"{report['reached_top_rate']:.1%} at the top < 100%")
    return out


def meets(report: dict, targets: dict | None = None) -> bool:
    return not missed(report, targets)


def verdict(report: dict, targets: dict | None = None) -> str:
    """One phrase: every target met, or which were missed."""
    targets = targets_for(report) if targets is None else targets
    wanted = ", ".join(f"{_SHORT[k]} <= {v:g}" for k, v in targets.items())
    extra = f", {MIN_CONVERGED[1]:.0%} converged within 1 cm and 1 deg" if report.get("task") == "precise" else ""
    misses = missed(report, targets)
    return (f"every target met ({wanted} deg{extra}, 100% at the top)" if not misses
            else "targets missed: " + ", ".join(misses))
