"""The quality targets a controller is held to, and what a report says of them.

The paper's task, over the evaluated object rolls: mean grasp error <= 2 deg, p95 <= 5, max <= 10,
every episode at the top; under a changed light the mean may be 2.5 deg. The precise task (the
object anywhere, the grasp pose to a fraction of a roll step): mean <= 0.5 deg, p95 <= 1.2, max
<= 2.5 (or 1.2x the floor's figure where the floor lies above), the position error's p95 and max
within 1.3x the floor's, and 95% of the episodes converged within 1 cm and 1 deg, the field's test
(or 0.95x the floor's share where the floor's is lower). The floor: a controller that knows the
pose and makes one command to it through the same joint noise, on the same rolls and placements
(``services/evaluation/grasp.floor_of``; eval reports it).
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


FLOOR_ROLL, FLOOR_POSITION, FLOOR_CONVERGED = 1.2, 1.3, 0.95   # the precise task's bounds against its floor


def bounds(report: dict, targets: dict | None = None) -> dict:
    """Each figure's bound for ``report``: ``targets`` (default its task's); for the precise task the
    converged share too and, with a floor in the report, the floor's bounds (roll targets of
    ``PRECISE`` raised to 1.2x the floor's, position p95 and max at 1.3x, the share at 0.95x)."""
    precise = report.get("task") == "precise"
    wanted = dict(targets_for(report) if targets is None else targets)
    floor = report.get("floor") if precise else None
    if precise:
        wanted["converged"] = MIN_CONVERGED[1]
    if floor:
        if wanted.keys() >= PRECISE.keys() and all(wanted[k] == v for k, v in PRECISE.items()):
            wanted.update({k: max(v, FLOOR_ROLL * floor[k]) for k, v in PRECISE.items()})
        wanted.update({key: FLOOR_POSITION * floor[key] for key in ("p95_position_mm", "max_position_mm")})
        wanted["converged"] = min(MIN_CONVERGED[1], FLOOR_CONVERGED * floor["converged"][MIN_CONVERGED[0]])
    return wanted


def missed(report: dict, targets: dict | None = None) -> list[str]:
    """The targets ``report`` (eval.json's figures) misses, each as "max 12.30 > 10 deg"."""
    wanted = bounds(report, targets)
    out = [f"{_SHORT[k]} {report[k]:.2f} > {wanted[k]:.3g} deg" for k in _SHORT if k in wanted and report[k] > wanted[k]]
    out += [f"position {k.split('_')[0]} {report[k]:.2f} > {wanted[k]:.2f} mm" for k in ("p95_position_mm", "max_position_mm")
            if k in wanted and report[k] > wanted[k]]
    if "converged" in wanted and report["converged"][MIN_CONVERGED[0]] < wanted["converged"]:
        out.append(f"converged within 1 cm and 1 deg {report['converged'][MIN_CONVERGED[0]]:.1%} < "
                   f"{wanted['converged']:.1%}")
    if report["reached_top_rate"] < 1.0:
        out.append(f"{report['reached_top_rate']:.1%} at the top < 100%")
    return out


def meets(report: dict, targets: dict | None = None) -> bool:
    return not missed(report, targets)


# the precise task under a changed light or camera (bench/precision.py's conditions, bench/repeatability.py's
# lights): roll mean and p95, the position's p95 within 1.5x the floor's, every episode at the top
PRECISE_UNDER_CONDITION = {"mean_error_deg": 0.8, "p95_error_deg": 1.5}
CONDITION_POSITION = 1.5


def missed_under_condition(report: dict) -> list[str]:
    """What ``report`` misses of its task's targets under a changed light or camera: the paper
    task's ``UNDER_LIGHT``; the precise task's ``PRECISE_UNDER_CONDITION`` and position."""
    if report.get("task") != "precise":
        return missed(report, UNDER_LIGHT)
    out = [f"{_SHORT[k]} {report[k]:.2f} > {v:.3g} deg" for k, v in PRECISE_UNDER_CONDITION.items() if report[k] > v]
    floor = report.get("floor")
    if floor and report["p95_position_mm"] > CONDITION_POSITION * floor["p95_position_mm"]:
        out.append(f"position p95 {report['p95_position_mm']:.2f} > {CONDITION_POSITION * floor['p95_position_mm']:.2f} mm")
    if report["reached_top_rate"] < 1.0:
        out.append(f"{report['reached_top_rate']:.1%} at the top < 100%")
    return out


def verdict(report: dict, targets: dict | None = None) -> str:
    """One phrase: every target met, or which were missed."""
    bound = bounds(report, targets)
    wanted = ", ".join(f"{_SHORT[k]} <= {bound[k]:.3g}" for k in _SHORT if k in bound)
    extra = "" if "converged" not in bound else (
        (f", position p95 <= {bound['p95_position_mm']:.2f} and max <= {bound['max_position_mm']:.2f} mm (1.3x the floor's)"
         if "p95_position_mm" in bound else "") + f", {bound['converged']:.1%} converged within 1 cm and 1 deg")
    misses = missed(report, targets)
    return (f"every target met ({wanted} deg{extra}, 100% at the top)" if not misses
            else "targets missed: " + ", ".join(misses))
