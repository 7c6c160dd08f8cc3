"""Calibrate the goal threshold: goal distance against roll offset at elevation 90.

    python bench/calibrate_goal.py [--rolls 12] [--samples 6] [--threshold T] [--write docs/calibration.md]

For object rolls spread over 0..360 and gripper-roll offsets from the goal, renders the final
view noise-free and with the default joint noise (several draws), and prints the goal distance
(docs/calibration.md explains the check) with the share of views judged "goal" at the
threshold. The last line is the one-line summary.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.sim_actor.env import (DEFAULT_JOINT_NOISE_DEG, GOAL_ELEVATION_DEG,  # noqa: E402
                                    AcchServoEnv, roll_error_deg)

OFFSETS_DEG = (0, 1, 2, 2.5, 3, 4, 5, 7.5, 10, 12.5, 15, 20, 30, 45, 90, 180)


def measure(env: AcchServoEnv, object_rolls, samples: int, noise_deg: float, seed: int):
    """rows: (offset, noise-free distance list, noisy distance list, noisy true errors)."""
    rng = np.random.default_rng(seed)
    physics = env.physics
    rows = []
    for offset in OFFSETS_DEG:
        clean, noisy, errors = [], [], []
        for roll in object_rolls:
            physics.set_object_roll(roll)
            joints = physics.inverse_kinematics(GOAL_ELEVATION_DEG, roll + offset)
            physics.set_joints(joints)
            clean.append(env.goal_distance(physics.render(), roll))
            for _ in range(samples):
                physics.set_joints(joints + rng.normal(0, math.radians(noise_deg), joints.shape))
                noisy.append(env.goal_distance(physics.render(), roll))
                errors.append(roll_error_deg(physics.achieved_pose().gripper_roll_deg, roll))
        rows.append((offset, np.array(clean), np.array(noisy), np.array(errors)))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rolls", type=int, default=12, help="object rolls, spread over 0..360")
    parser.add_argument("--samples", type=int, default=6, help="noise draws per roll and offset")
    parser.add_argument("--threshold", type=float, default=None, help="default: the env's")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write", type=Path, default=None, help="write the table as markdown here")
    args = parser.parse_args()
    env = AcchServoEnv()
    threshold = env.goal_check.threshold if args.threshold is None else args.threshold
    rolls = [float(r) for r in np.linspace(0, 360, args.rolls, endpoint=False) + 7.0]
    rows = measure(env, rolls, args.samples, DEFAULT_JOINT_NOISE_DEG, args.seed)
    lines = [
        f"| roll offset (deg) | noise-free distance | noisy: median | p5 | p95 | true grasp error median (deg) | judged goal at {threshold:g} |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for offset, clean, noisy, errors in rows:
        lines.append(f"| {offset:g} | {np.median(clean):.4f} | {np.median(noisy):.4f} | "
                     f"{np.percentile(noisy, 5):.4f} | {np.percentile(noisy, 95):.4f} | "
                     f"{np.median(errors):.2f} | {np.mean(noisy <= threshold):.0%} |")
    table = "\n".join(lines)
    print(table)
    all_noisy = np.concatenate([r[2] for r in rows])
    all_err = np.concatenate([r[3] for r in rows])
    goal = all_noisy <= threshold
    small, large = all_err <= 2.5, all_err >= 20
    summary = (f"goal check (threshold {threshold:g}, {len(rolls)} rolls x {args.samples} noise draws, "
               f"sigma {DEFAULT_JOINT_NOISE_DEG:g} deg): judged goal for {goal[small].mean():.0%} of views "
               f"with grasp error <= 2.5 deg, {goal[(all_err > 2.5) & (all_err < 20)].mean():.0%} of 2.5-20 deg, "
               f"{goal[large].mean():.0%} of >= 20 deg; largest error judged goal {all_err[goal].max():.1f} deg")
    print(summary)
    if args.write:
        args.write.parent.mkdir(parents=True, exist_ok=True)
        args.write.write_text(args.write.read_text().split("<!-- table -->")[0] + "<!-- table -->\n\n"
                              + table + "\n\n" + summary + "\n" if args.write.exists() else table + "\n")


if __name__ == "__main__":
    main()
