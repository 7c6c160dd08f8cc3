"""Environment step time on one core, with its parts.

    python bench/env_step.py [--steps 400]

Prints one line: median ms per ``AcchServoEnv.step`` (random actions, default joint noise,
episodes reset as they end) and the medians of its parts measured in the same run: IK plus
joint noise plus forward kinematics, render, palette labels, ACCH.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.acch import acch  # noqa: E402
from services.env.acch_servo import AcchServoEnv  # noqa: E402
from timing import median_ms, pin_one_core  # noqa: E402  (bench/timing.py)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=400)
    args = parser.parse_args()
    pin_one_core()
    env = AcchServoEnv()
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    for _ in range(20):  # warm up: JIT, goal cache
        if any(env.step(int(rng.integers(5)))[2:4]):
            env.reset()
    step_times = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
        step_times.append(time.perf_counter() - t0)
        if terminated or truncated:
            env.reset()
    physics = env.physics
    reps = max(50, args.steps // 4)

    def move():
        q = physics.inverse_kinematics(45.0, 30.0) + rng.normal(0, math.radians(0.5), 5)
        physics.set_joints(q)
        physics.achieved_pose()
    ik = median_ms(move, reps)
    render = median_ms(physics.render, reps)
    rgb = physics.render()
    labels = median_ms(lambda: env.palette.labels(rgb), reps)
    lab = env.palette.labels(rgb)
    hist = median_ms(lambda: acch(lab, mask=env.mask), reps)
    print(f"env step (1 core, {args.steps} steps): median {statistics.median(step_times) * 1e3:.2f} ms; "
          f"parts: IK+noise+FK {ik:.3f} ms, render {render:.2f} ms, labels {labels:.3f} ms, "
          f"ACCH {hist:.2f} ms (goal check at episode end, included in the step median's tail)")


if __name__ == "__main__":
    main()
