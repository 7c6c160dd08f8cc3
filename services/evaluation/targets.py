"""The quality targets a controller is held to, and what a report says of them.

Over the evaluated object rolls: mean grasp error <= 2 deg, p95 <= 5, max <= 10, every episode
at the top (elevation 90); under a changed light the mean may be 2.5 deg.
"""

from __future__ import annotations

QUALITY = {"mean_error_deg": 2.0, "p95_error_deg": 5.0, "max_error_deg": 10.0}
UNDER_LIGHT = {**QUALITY, "mean_error_deg": 2.5}
_SHORT = {"mean_error_deg": "mean", "p95_error_deg": "p95", "max_error_deg": "max"}


def missed(report: dict, targets: dict = QUALITY) -> list[str]:
    """The targets ``report`` (eval.json's figures) misses, each as "max 12.30 > 10 deg"."""
    out = [f"{_SHORT[k]} {report[k]:.2f} > {v:g} deg" for k, v in targets.items() if report[k] > v]
    if report["reached_top_rate"] < 1.0:
        out.append(f"{report['reached_top_rate']:.1%} at the top < 100%")
    return out


def meets(report: dict, targets: dict = QUALITY) -> bool:
    return not missed(report, targets)


def verdict(report: dict, targets: dict = QUALITY) -> str:
    """One phrase: every target met, or which were missed."""
    wanted = ", ".join(f"{_SHORT[k]} <= {v:g}" for k, v in targets.items())
    misses = missed(report, targets)
    return (f"every target met ({wanted} deg, 100% at the top)" if not misses
            else "targets missed: " + ", ".join(misses))
