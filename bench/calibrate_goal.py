"""Calibrate the goal check: the rotation it reads against the true roll offset at elevation 90.

    python bench/calibrate_goal.py [--rolls 12] [--samples 6] [--write docs/calibration.md]

For object rolls spread over 0..360 and gripper-roll offsets from the goal, renders the final
view noise-free and with the default joint noise (several draws), and prints the rotation the
check reads from the images (docs/calibration.md explains it) against the true grasp error,
the L1 distance, and the share of views judged "goal". The last line is the one-line summary.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.sim_actor.env import (DEFAULT_JOINT_NOISE_DEG, GOAL_ELEVATION_DEG,  # noqa: E402
                                    AcchServoEnv, roll_error_deg)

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
            physics.set_object_roll(roll)
            physics.move_to(GOAL_ELEVATION_DEG, roll + offset)
            clean.append(abs(env.goal_comparison(physics.render(), roll)[0]))
            for _ in range(samples):
                physics.move_to(GOAL_ELEVATION_DEG, roll + offset, noise_deg, rng)
                r, d, c = env.goal_comparison(physics.render(), roll)
                rot.append(abs(r))
                dist.append(d)
                goal.append(env.goal_check.is_goal(r, c))
                errors.append(roll_error_deg(physics.achieved_pose().gripper_roll_deg, roll))
        rows.append((offset, *(np.array(v) for v in (clean, rot, dist, errors, goal))))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rolls", type=int, default=12, help="object rolls, spread over 0..360")
    parser.add_argument("--samples", type=int, default=6, help="noise draws per roll and offset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write", type=Path, default=None, help="write the table as markdown here")
    args = parser.parse_args()
    env = AcchServoEnv()
    tol = env.goal_check.tolerance_deg
    rolls = [float(r) for r in np.linspace(0, 360, args.rolls, endpoint=False) + 7.0]
    rows = measure(env, rolls, args.samples, DEFAULT_JOINT_NOISE_DEG, args.seed)
    lines = [
        "| roll offset (deg) | read rotation, noise-free | noisy: true grasp error median | read rotation median | "
        "median abs(read - true) | p95 abs(read - true) | L1 distance median | judged goal |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for offset, clean, rot, dist, errors, goal in rows:
        miss = np.abs(rot - errors)
        lines.append(f"| {offset:g} | {np.median(clean):.2f} | {np.median(errors):.2f} | {np.median(rot):.2f} | "
                     f"{np.median(miss):.2f} | {np.percentile(miss, 95):.2f} | {np.median(dist):.3f} | "
                     f"{np.mean(goal):.0%} |")
    table = "\n".join(lines)
    print(table)
    err = np.concatenate([r[4] for r in rows])
    goal = np.concatenate([r[5] for r in rows]).astype(bool)
    near = (err >= tol - 0.5) & (err <= tol + 0.5)
    summary = (f"goal check (tolerance {tol:g} deg, {len(rolls)} rolls x {args.samples} noise draws, "
               f"sigma {DEFAULT_JOINT_NOISE_DEG:g} deg): judged goal for {goal[err <= tol - 0.5].mean():.0%} of views "
               f"with grasp error <= {tol - 0.5:g} deg, {goal[near].mean():.0%} within 0.5 deg of the tolerance, "
               f"{goal[err >= tol + 0.5].mean():.0%} of >= {tol + 0.5:g} deg; largest error judged goal "
               f"{err[goal].max():.2f} deg")
    print(summary)
    if args.write:
        args.write.parent.mkdir(parents=True, exist_ok=True)
        args.write.write_text(args.write.read_text().split("<!-- table -->")[0] + "<!-- table -->\n\n"
                              + table + "\n\n" + summary + "\n" if args.write.exists() else table + "\n")


if __name__ == "__main__":
    main()
