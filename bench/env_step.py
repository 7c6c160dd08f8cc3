"""An env step and an episode's reset, the ideal camera's against the default recipe's, on one core.

    python bench/env_step.py [--steps 400] [--seed 0]

The ideal camera's view (``AcchServoEnv()``: the scene's light, no camera effects, raw images)
and the default recipe's (``acch-servo train``'s: a random light and a random real camera each
episode, as an actor draws them, images smoothed and tone-corrected) take the same number of
random-action steps in the same process, in alternating blocks so a neighbour's load falls on
both alike; episodes reset as they end (random object rolls). Prints one line: each view's mean
step and reset, the step in renders and the default's ratios to the ideal's, and the parts of a
step (ms per step, ideal / default): render, camera effects, smoothing, tone read, light read
(the colour-constancy estimate and correction), labels, ACCH, the goal check at an episode's end
(everything it does, its goal image's render included), the nearest state (a codebook of the
run's own states, as an actor's replica searches it) and the rest (kinematics, bookkeeping).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import services  # noqa: E402,F401  (first: one BLAS thread, as in every service process)
from services.acch import Codebook  # noqa: E402
from services.env import acch_servo  # noqa: E402
from services.env.acch_servo import AcchServoEnv  # noqa: E402
from services.recipes import DEFAULT_ALGO, RECIPES  # noqa: E402
from services.world.camera import CameraRandomizer  # noqa: E402
from services.world.light import LightRandomizer  # noqa: E402
from timing import pin_one_core  # noqa: E402  (bench/timing.py)

PARTS = ("render", "camera effects", "smoothing", "tone read", "light read", "labels", "ACCH", "goal check",
         "nearest state")
BLOCKS = 4          # alternating blocks of steps per view


class Parts:
    """Time spent in each part during steps (``phase == "step"``); a part's calls made inside
    another timed part (the goal check's renders and ACCHs) are the outer part's."""

    def __init__(self):
        self.ms = dict.fromkeys(PARTS, 0.0)
        self.phase, self.depth = "reset", 0

    def wrap(self, name: str, fn):
        @functools.wraps(fn)
        def timed(*args, **kwargs):
            if self.depth or self.phase != "step":
                return fn(*args, **kwargs)
            self.depth += 1
            started = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.ms[name] += (time.perf_counter() - started) * 1e3
                self.depth -= 1
        return timed


class View:
    """One view's env, its episode draws and its timings."""

    def __init__(self, name: str, seed: int):
        self.name, self.rng = name, np.random.default_rng(seed)
        if name == "ideal":
            self.env, self.lights, self.cameras = AcchServoEnv(), None, None
        else:
            recipe = RECIPES[DEFAULT_ALGO]
            self.env = AcchServoEnv(**recipe.view())
            self.lights, self.cameras = LightRandomizer.parse(recipe.light_randomize), CameraRandomizer()
        self.parts = Parts()
        self.codebook = Codebook(self.env.observation_space.shape[0], harmonic=self.env.state_harmonic())
        self.steps, self.resets = [], []
        self._instrument()
        self.obs, _ = self.reset()

    def _instrument(self) -> None:
        env, parts = self.env, self.parts
        env.physics.render = parts.wrap("render", env.physics.render)
        env._smoothed = parts.wrap("smoothing", env._smoothed)
        env._read_tone = parts.wrap("tone read", env._read_tone)
        env.palette.labels = parts.wrap("labels", env.palette.labels)
        env.constancy.estimate = parts.wrap("light read", env.constancy.estimate)
        env.constancy.correct = parts.wrap("light read", env.constancy.correct)
        env.goal_comparison = parts.wrap("goal check", env.goal_comparison)

    def reset(self):
        """A new episode as an actor starts one: its light and camera drawn, then the reset."""
        env = self.env
        if self.lights is not None:
            env.set_light(self.lights.sample(self.rng))
            camera, placement = self.cameras.sample(self.rng)
            env.set_camera(camera)
            env.set_placement(placement)
        self.parts.phase = "reset"
        started = time.perf_counter()
        obs, info = env.reset(seed=int(self.rng.integers(2**31)))
        self.resets.append((time.perf_counter() - started) * 1e3)
        return obs, info

    def run(self, steps: int, record: bool = True) -> None:
        for _ in range(steps):
            self.parts.phase = "step" if record else "reset"
            started = time.perf_counter()
            self.obs, _, terminated, truncated, _ = self.env.step(int(self.rng.integers(5)))
            elapsed = (time.perf_counter() - started) * 1e3
            looked = time.perf_counter()
            self.codebook.lookup_or_add(self.obs)
            if record:
                self.steps.append(elapsed)
                self.parts.ms["nearest state"] += (time.perf_counter() - looked) * 1e3
            if terminated or truncated:
                self.obs, _ = self.reset()
        if not record:
            self.steps.clear()
            self.resets.clear()
            self.parts.ms = dict.fromkeys(PARTS, 0.0)

    def per_step(self) -> dict[str, float]:
        n = len(self.steps)
        parts = {k: v / n for k, v in self.parts.ms.items()}
        parts["rest"] = statistics.fmean(self.steps) - sum(v for k, v in parts.items() if k != "nearest state")
        return parts


def instrument_modules(views: list[View]) -> None:
    """The env's module-level camera model and ACCH, timed for whichever view is stepping."""
    camera_image, acch = acch_servo.camera_image, acch_servo.acch

    def current():
        return next(v for v in views if v.active)

    acch_servo.camera_image = lambda *a, **k: current().parts.wrap("camera effects", camera_image)(*a, **k)
    acch_servo.acch = lambda *a, **k: current().parts.wrap("ACCH", acch)(*a, **k)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=400, help="random-action steps per view (default 400)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.steps < BLOCKS:
        parser.error(f"--steps must be at least {BLOCKS}")
    pin_one_core()
    views = [View("ideal", args.seed), View("default", args.seed)]
    instrument_modules(views)
    for view in views:                  # warm up: compiled code, palette caches, first goal images
        view.active = True
        view.run(40, record=False)
        view.active = False
    for block in range(BLOCKS):
        for view in views:
            view.active = True
            view.run(args.steps // BLOCKS)
            view.active = False
    ideal, default = views
    step = {v.name: statistics.fmean(v.steps) for v in views}
    reset = {v.name: statistics.fmean(v.resets) for v in views}
    parts = {v.name: v.per_step() for v in views}
    render_ms = parts["ideal"]["render"]        # a step's own render (one a step)
    print(f"env_step (1 core, {len(ideal.steps)} random-action steps a view): ideal step {step['ideal']:.2f} ms "
          f"(mean) = {step['ideal'] / render_ms:.2f} renders of {render_ms:.2f} ms, reset {reset['ideal']:.1f} ms "
          f"({len(ideal.resets)}); default step {step['default']:.2f} ms = {step['default'] / step['ideal']:.2f}x the "
          f"ideal's, reset {reset['default']:.1f} ms = {reset['default'] / reset['ideal']:.2f}x ({len(default.resets)}); "
          f"parts per step, ideal / default ms: "
          + ", ".join(f"{k} {parts['ideal'][k]:.2f} / {parts['default'][k]:.2f}" for k in (*PARTS, "rest")), flush=True)
    for view in views:
        view.env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
