"""Calibrate the goal check: the rotation it reads against the true roll offset at elevation 90.

    python bench/calibrate_goal.py [--rolls 12] [--samples 6] [--object NAME|FOLDER|all]
                                   [--write docs/calibration.md]

For object rolls spread over 0..360 and gripper-roll offsets from the goal, renders the final
view noise-free and with the default joint noise (several draws), and prints the rotation the
check reads from the images (docs/calibration.md explains it) against the true grasp error,
the L1 distance, and the share of views judged "goal". The last line is the one-line summary.
``--object``: another object (its grasp's goal, its symmetry's error), or ``all`` built-in
ones, each table under its name (``--write`` puts them after the file's ``<!-- table -->``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.env.acch_servo import DEFAULT_JOINT_NOISE_DEG, GOAL_ELEVATION_DEG, AcchServoEnv  # noqa: E402

OFFSETS_DEG = (0, 1, 1.5, 2, 2.5, 3, 3.5, 4, 5, 7.5, 10, 20, 45, 90, 135, 180)


def measure(env: AcchServoEnv, object_rolls, samples: int, noise_deg: float, seed: int):
    """rows: (offset, noise-free |rotation|s, noisy |rotation|s, noisy distances, noisy true
    errors, noisy goal verdicts)."""
    rng = np.random.default_rng(seed)
    physics = env.physics
    rows = []
    for offset in OFFSETS_DEG:
        clean, rot, dist, errors, goal = [], [], [], [], []
        for roll in object_rolls:
            goal_roll = env.goal_rolls(roll)[0]
            physics.set_object_roll(roll)
            physics.move_to(GOAL_ELEVATION_DEG, goal_roll + offset)
            clean.append(abs(env.goal_comparison(physics.render(), roll)[0]))
            for _ in range(samples):
                physics.move_to(GOAL_ELEVATION_DEG, goal_roll + offset, noise_deg, rng)
                r, d, c = env.goal_comparison(physics.render(), roll)
                rot.append(abs(r))
                dist.append(d)
                goal.append(env.goal_check.is_goal(r, c))
                errors.append(env.roll_error(physics.achieved_pose().gripper_roll_deg, roll)[0])
        rows.append((offset, *(np.array(v) for v in (clean, rot, dist, errors, goal))))
    return rows


def calibrate(env: AcchServoEnv, rolls: list[float], samples: int, seed: int) -> tuple[str, str]:
    """(the markdown table, the one-line summary) of one object."""
    tol = env.goal_check.tolerance_deg
    rows = measure(env, rolls, samples, DEFAULT_JOINT_NOISE_DEG, seed)
    lines = [
        "| roll offset (deg) | read rotation, noise-free | noisy: true grasp error median | read rotation median | "
        "median abs(read - true) | p95 abs(read - true) | L1 distance median | judged goal |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for offset, clean, rot, dist, errors, goal in rows:
        miss = np.abs(rot - errors)
        lines.append(f"| {offset:g} | {np.median(clean):.2f} | {np.median(errors):.2f} | {np.median(rot):.2f} | "
                     f"{np.median(miss):.2f} | {np.percentile(miss, 95):.2f} | {np.median(dist):.3f} | "
                     f"{np.mean(goal):.0%} |")
    err = np.concatenate([r[4] for r in rows])
    goal = np.concatenate([r[5] for r in rows]).astype(bool)
    near = (err >= tol - 0.5) & (err <= tol + 0.5)
    name = env.object.name
    summary = (f"goal check on {name} (tolerance {tol:g} deg, {len(rolls)} rolls x {samples} noise draws, "
               f"sigma {DEFAULT_JOINT_NOISE_DEG:g} deg): judged goal for {goal[err <= tol - 0.5].mean():.0%} of views "
               f"with grasp error <= {tol - 0.5:g} deg, {goal[near].mean():.0%} within 0.5 deg of the tolerance, "
               f"{goal[err >= tol + 0.5].mean():.0%} of >= {tol + 0.5:g} deg; largest error judged goal "
               f"{err[goal].max() if goal.any() else float('nan'):.2f} deg")
    return "\n".join(lines), summary


def main() -> None:
    from services.world.builtin_objects import BUILT_IN

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rolls", type=int, default=12, help="object rolls, spread over 0..360")
    parser.add_argument("--samples", type=int, default=6, help="noise draws per roll and offset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--object", default="milk-pack", metavar="NAME|FOLDER|all",
                        help="the object (default milk-pack), or all built-in ones")
    parser.add_argument("--write", type=Path, default=None, help="write the table(s) as markdown here")
    args = parser.parse_args()
    if args.rolls < 1 or args.samples < 1:
        parser.error("--rolls and --samples must be >= 1")
    rolls = [float(r) for r in np.linspace(0, 360, args.rolls, endpoint=False) + 7.0]
    names = list(BUILT_IN) if args.object == "all" else [args.object]
    tables = []
    for name in names:
        env = AcchServoEnv(object=name)
        table, summary = calibrate(env, rolls, args.samples, args.seed)
        env.close()
        if len(names) > 1:
            print(f"{name}:")
        print(table)
        print(summary, flush=True)
        tables.append((f"### {name}\n\n" if len(names) > 1 else "") + table + "\n\n" + summary + "\n")
    if args.write:
        args.write.parent.mkdir(parents=True, exist_ok=True)
        text = "\n".join(tables)
        args.write.write_text(args.write.read_text().split("<!-- table -->")[0] + "<!-- table -->\n\n"
                              + text if args.write.exists() else text)


if __name__ == "__main__":
    main()
