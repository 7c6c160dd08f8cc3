"""The control rate a real arm needs: time from a camera image to an action, on one core.

    python bench/control_rate.py [--checkpoint runs/train/checkpoint.msgpack] [--episodes 20]
                                 [--states 8192] [--seed 0] [camera flags, e.g. --jpeg-quality 70]

Everything the controller does with a frame is timed, as ``AcchServoEnv.perceive`` and
``GreedyPolicy.action`` do it: the tone correction and colour constancy (the full search on an
episode's first frame, a refinement after), the smoothing, the palette labels, the ACCH, the
nearest stored state and the argmax. The frames are the camera images of greedy episodes over
random object rolls of the object the checkpoint records (recorded first, then replayed
through the timing), with the image
smoothing and tone correction the checkpoint's states were labelled with
(``run_eval.checkpoint_view``). The codebook is filled up to ``--states`` (the learner's
budget, 8,192) with the ACCHs of more real views
(random actions, random lights, random cameras), as a long run's codebook would be: the search
is linear in the states. One line: p50 and p99 per frame, as a share of a 50 Hz frame period
(20 ms; target p99 under a fifth of it), the first frames apart, each stage's median and p99
over the servo loop's frames, and the stage that dominates.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.timing import pin_one_core  # noqa: E402

FRAME_MS = 1000.0 / 50.0        # the paper's visual servo loops: about 50 Hz


def record_episodes(env, policy, n: int, rng) -> list[list[np.ndarray]]:
    """The camera images of ``n`` greedy episodes over random rolls, one list per episode."""
    from services.evaluation.policy import rollout
    frames: list[np.ndarray] = []
    perceive = env.perceive
    env.perceive = lambda image: (frames.append((image, env.elevation_deg)), perceive(image))[1]
    episodes = []
    for i in range(n):
        frames.clear()
        rollout(env, policy, float(rng.uniform(0, 360)), seed=i)
        episodes.append(list(frames))
    env.perceive = perceive
    return episodes


def fill_codebook(env, codebook, states: int, rng) -> int:
    """Add real views' ACCHs (random actions, light and camera) until ``states`` are stored."""
    from services.world.camera import CameraRandomizer
    from services.world.light import DEFAULT_LIGHT, LightRandomizer
    lights, cameras, added = LightRandomizer(0.35, 1.6, 1.8), CameraRandomizer(), 0
    while codebook.size < min(states, codebook.budget):
        env.set_light(lights.sample(rng))
        camera, placement = cameras.sample(rng)
        env.set_camera(camera)
        env.set_placement(placement)
        obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
        done = False
        while not done and codebook.size < states:
            codebook.add(obs)
            added += 1
            obs, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
            done = terminated or truncated
    env.set_light(DEFAULT_LIGHT)
    env.set_camera(None)
    env.set_placement((0.0, 0.0))
    return added


def main() -> int:
    from services.world.camera import add_arguments as camera_flags
    from services.world.camera import describe, from_args as camera_from_args

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "runs" / "train" / "checkpoint.msgpack",
                        help="a trained controller (default: the README's first command's, runs/train)")
    parser.add_argument("--episodes", type=int, default=20, help="greedy episodes to replay (default 20)")
    parser.add_argument("--states", type=int, default=8192, help="codebook size to search (default 8192, the budget)")
    parser.add_argument("--seed", type=int, default=0)
    camera_flags(parser)
    args = parser.parse_args()
    if not 1 <= args.episodes <= 10000:
        parser.error(f"--episodes must lie in 1..10000, got {args.episodes}")
    if not 1 <= args.states <= 1 << 20:
        parser.error(f"--states must lie in 1..1048576, got {args.states}")
    if not args.checkpoint.is_file():
        parser.error(f"--checkpoint {args.checkpoint} does not exist: train one first (acch-servo train)")
    from services.errors import UsageError
    try:
        camera, placement = camera_from_args(args)
    except UsageError as exc:
        parser.error(str(exc))

    from services.evaluation.policy import GreedyPolicy
    from services.evaluation.run_eval import check_palette, checkpoint_object, checkpoint_view
    from services.learner import CheckpointError
    from services.task.actions import InPlace
    from services.env.acch_servo import AcchServoEnv

    pin_one_core()
    try:
        policy = GreedyPolicy.load(args.checkpoint)
        task_object = checkpoint_object(policy, args.checkpoint)    # the object it was trained on
    except (CheckpointError, UsageError) as exc:
        parser.error(str(exc))
    env = AcchServoEnv(object=task_object, task=policy.trained.task)
    env.set_view(**checkpoint_view(policy, env.palette.digest, args.checkpoint))
    try:
        check_palette(policy, env)
    except UsageError as exc:
        parser.error(str(exc))
    rng = np.random.default_rng(args.seed)
    trained_states = policy.codebook.size
    if args.states > policy.codebook.budget:
        policy.codebook.set_rule(policy.codebook.metric, policy.codebook.threshold, args.states, policy.codebook.harmonic)
    print(f"control rate: filling the codebook from {trained_states} to {args.states} states with real views..."
          if args.states > trained_states else f"control rate: the codebook holds {trained_states} states already",
          file=sys.stderr, flush=True)
    fill_codebook(env, policy.codebook, args.states, rng)
    rows = policy.codebook.n_rows
    policy.q = np.concatenate([policy.q, np.zeros((rows - policy.q.shape[0], policy.q.shape[1]),
                                                  policy.q.dtype)]) if rows > policy.q.shape[0] else policy.q
    env.set_camera(camera)
    env.set_placement(placement)
    episodes = record_episodes(env, policy, args.episodes, rng)

    # stages apart (on a copy of the pipeline's parts, same order), then the whole, per frame
    stage_ms = {"tone+constancy": [], "smoothing+labels": [], "ACCH": [], "nearest state": [], "argmax": []}
    from services.acch import acch
    from services.task.actions import greedy_action
    first, later = [], []
    for frames in episodes:
        env.new_view()
        in_place = InPlace()
        for step, (image, elevation) in enumerate(frames):
            t0 = time.perf_counter()
            obs = env.perceive(image)
            decided = policy.decide(obs, in_place, elevation_deg=elevation)
            t1 = time.perf_counter()
            in_place = policy.next_in_place(in_place, decided, elevation)
            (first if step == 0 else later).append((t1 - t0) * 1e3)
        env.new_view()
        for step, (image, elevation) in enumerate(frames):       # the stages of the same frames
            t0 = time.perf_counter()
            env.perceive(image)
            gains, corrected = env._gains, env._image
            t1 = time.perf_counter()
            labels = env.labels(corrected, gains)
            t2 = time.perf_counter()
            state_acch = acch(labels, env.n_colors, env.n_angle_bins, env.radius, env.mask)
            t3 = time.perf_counter()
            state = policy.state(state_acch, elevation)
            t4 = time.perf_counter()
            greedy_action(policy.q[policy.codebook.row(state, elevation)], InPlace(), False,
                          no_rise_into_crash=True)   # as policy.action
            t5 = time.perf_counter()
            for name, dt in zip(stage_ms, (t1 - t0 - (t3 - t1), t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
                if step:                     # the servo loop's frames, as its p50 and p99
                    stage_ms[name].append(dt * 1e3)
    env.close()
    every, loop, first = np.array(first + later), np.array(later), np.array(first)
    p50, p99 = np.percentile(loop, 50), np.percentile(loop, 99)
    medians = {name: float(np.median(v)) for name, v in stage_ms.items()}
    tails = {name: float(np.percentile(v, 99)) for name, v in stage_ms.items()}
    top = max(medians, key=medians.get)
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor()) if Path("/proc/cpuinfo").is_file() \
        else platform.processor()
    print(f"control rate ({len(every)} frames of {len(episodes)} greedy episodes, {policy.codebook.size} states, "
          f"camera {describe(camera, placement)}, 1 core of {cpu}): image to action in the servo loop p50 "
          f"{p50:.2f} ms, p99 {p99:.2f} ms = {p99 / FRAME_MS:.3f} of a 50 Hz frame (target < 0.2: "
          f"{'met' if p99 / FRAME_MS < 0.2 else 'MISSED'}); an episode's first frame (the light read in full, "
          f"at rest) p50 {np.median(first):.2f} ms, p99 {np.percentile(first, 99):.2f} ms; every frame p99 "
          f"{np.percentile(every, 99):.2f} ms; stages (median ms): "
          + ", ".join(f"{k} {v:.2f}" for k, v in medians.items()) + "; (p99 ms): "
          + ", ".join(f"{k} {v:.2f}" for k, v in tails.items()) + f"; {top} dominates", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
