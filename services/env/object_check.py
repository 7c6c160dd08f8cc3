"""``acch-servo check-object NAME|FOLDER [--task precise|paper]``: before training, can this
object be learned to every target of the task, and if not, why and what would help.

What it measures (``measure``) is what limits the task on an object, on its own rendered views
(``bench/objects.py`` prints the same figures beside every training run):

* on its goal views (18 object rolls): the largest share of the object's top (the colours the
  empty cell does not show) in one palette colour, and the goal check's rotation read against a
  true turn of 5 deg (its error);
* on its start views through the ideal camera, how far the light and tone reads stray from none,
  and how often one start view reads a known tone curve (gamma 0.75, 1.33) the right way; through
  a sensor's read noise alone (6/255), how far the light read strays;
* the share of right top views the goal check judges goal through a random real camera;
* how far the codebook (services/acch/codebook.py) puts two views of one top pose apart (joint
  noise 0.5 deg), in units of its threshold (past 1: each is a new state); the views on either
  side of the goal (gripper roll goal +- 10, 20, 30 deg, elevations 60-85; below 2 they share
  states, which cannot tell which way to turn); one gripper roll at elevations 85 and 75; and how far a
  random real camera moves the top view's state against a 5-degree turn;
* for the precise task, its fine phase (services/env/precise.py) after 24 approaches that end off
  the goal, each through a random real camera with the object anywhere in its disk: within 10 deg
  of it when the texture, the turn read and the goal's two sides let the ACCH guide the learned
  approach there (the paper task's targets), anywhere when they do not; the share ending within
  1 deg and 1 cm.

``findings`` turns them into one sentence each, for the task: the paper's task is limited by the
texture, the turn read, which way to turn, one pose and the goal through a real camera; the
precise task, which turns and centres from the goal image at the top, by the fine phase, one
pose and the goal through a real camera (its approach's reward). The bounds separate the objects
that met every target from those that did not (docs/objects.md has the runs behind each bound).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass

import numpy as np

FINE_EPISODES = 24     # the precise task's fine phase: episodes measured (about 0.2 s each)


def _goal_views(env) -> dict:
    """The largest one-colour share of the object's own pixels in a goal view (the colours the
    empty cell does not show: its top, not the turntable around it), and the goal check's
    rotation read against a true 5-deg turn (median error)."""
    from services.acch import rotation_deg
    from services.env.precise import PreciseServo
    n, bins = env.n_colors, env.goal_check.n_angle_bins
    background = PreciseServo(env).background
    shares, misses = [], []
    for roll in range(0, 180, 10):
        goal_roll = env.goal_rolls(roll)[0]
        image = env.goal_image(roll, goal_roll)
        labels = env.labels(image)
        top = labels[env.mask & ~background.labels[labels]]
        shares.append(np.bincount(top, minlength=n).max() / max(1, top.size))
        turned = env.goal_features(env.goal_image(roll, goal_roll + 5.0))
        misses.append(abs(abs(rotation_deg(turned, env.goal_features(image), n, bins, env.object.symmetry_deg)) - 5.0))
    return {"one_colour_share": float(np.max(shares)), "rotation_read_error_5deg": float(np.median(misses)),
            "goal_tolerance_deg": env.goal_check.tolerance_deg}


def _start_views(env) -> dict:
    """What the default view reads at the start views through the ideal camera under the scene's
    own light, which should be no correction: the largest gain's distance from 1 (median) and
    the share of views given a tone curve."""
    gains, toned = [], []
    for roll in range(0, 360, 20):
        env.physics.set_object_roll(roll)
        env.physics.set_joints(env.physics.inverse_kinematics(0.0, 0.0))
        env.new_view()
        env.perceive(env.physics.render())
        gains.append(float(np.abs(np.asarray(env._gains)[:3] - 1.0).max()))
        toned.append(env._tone not in (None, 1.0))
    return {"light_misread": float(np.median(gains)), "tone_misread_share": float(np.mean(toned))}


def _goal_through_a_real_camera(env, cameras, rng) -> dict:
    """The right view as a training episode meets it: the start view read first (light and
    tone), then the top view at the goal roll with the default joint noise; the share judged goal."""
    from services.world.camera import apply
    seen = []
    for roll in range(0, 360, 20):
        camera, placement = cameras.sample(rng)
        env.set_camera(camera)
        env.set_placement(placement)
        env.physics.set_object_roll(roll)
        env.physics.move_to(0.0, 0.0, 0.5, rng)
        env.new_view()
        env.perceive(apply(env.physics.render(), env.camera, rng))
        env.physics.move_to(90.0, env.goal_rolls(roll)[0], 0.5, rng)
        env.perceive(apply(env.physics.render(), env.camera, rng))
        turned, _, coherent = env.goal_comparison(env._image, roll)
        seen.append(env.goal_check.is_goal(turned, coherent))
    return {"goal_seen_real_camera": float(np.mean(seen))}


def _tone_and_light_reads(env, rng) -> dict:
    """The tone read of one start view through a known curve (the share read the right way, for
    gamma 0.75 and 1.33), and the light read through read noise 6/255 alone (median stray)."""
    from services.world.camera import CameraSettings, apply
    right = []
    for gamma in (0.75, 1.33):
        for roll in range(0, 360, 20):
            env.physics.set_object_roll(roll)
            env.physics.set_joints(env.physics.inverse_kinematics(0.0, 0.0))
            image = apply(env.physics.render(), CameraSettings(gamma=gamma), rng)
            evidence = env.constancy.tone_evidence(env._smoothed(image))
            read = 1.0 if evidence is None else env.constancy.decide_tone(evidence, 1)[0]
            right.append((read - 1.0) * (gamma - 1.0) > 0)
    env.set_placement((0.0, 0.0))
    noisy = []
    env.set_camera(CameraSettings(read_noise=6.0))
    for roll in range(0, 360, 30):
        env.physics.set_object_roll(roll)
        env.physics.move_to(0.0, 0.0)
        env.new_view()
        env.perceive(apply(env.physics.render(), env.camera, rng))
        noisy.append(float(np.abs(np.asarray(env._gains)[:3] - 1.0).max()))
    return {"tone_read_right": float(np.mean(right)), "light_misread_noise": float(np.median(noisy))}


def _top_state(env, rng, roll, gripper_roll, camera, joint_noise_deg=0.0, elevation=90.0):
    """The state ACCH of one pose, its own start view read first (as an episode meets it)."""
    from services.world.camera import apply
    env.set_camera(camera)
    env.physics.set_object_roll(roll)
    env.physics.move_to(0.0, 0.0)
    env.new_view()
    env.perceive(apply(env.physics.render(), env.camera, rng))
    env.physics.move_to(elevation, gripper_roll, joint_noise_deg, rng)
    return env.perceive(apply(env.physics.render(), env.camera, rng))


def _apart(env, one, other) -> float:
    """How far the codebook puts ``other`` from a state made of ``one``, in thresholds."""
    from services.acch.codebook import Codebook
    codebook = Codebook(one.shape[0], harmonic=env.state_harmonic())
    codebook.add(one)
    return codebook.match(other)[1] / codebook.threshold


def _top_states(env, cameras, rng) -> dict:
    """How far a real camera moves the top view's state against a 5-deg turn (L1), and how far
    apart the codebook puts two views of one top pose (joint noise 0.5 deg)."""
    from services.acch import distance
    turn_moves, camera_moves, pose_spread = [], [], []
    for roll in range(0, 180, 20):
        goal_roll = env.goal_rolls(roll)[0]
        ideal = _top_state(env, rng, roll, goal_roll, None)
        turn_moves.append(distance(ideal, _top_state(env, rng, roll, goal_roll + 5.0, None), "l1"))
        camera_moves.append(distance(ideal, _top_state(env, rng, roll, goal_roll, cameras.sample(rng)[0]), "l1"))
        pose_spread.append(_apart(env, ideal, _top_state(env, rng, roll, goal_roll, None, 0.5)))
    return {"state_turn_5deg": float(np.median(turn_moves)), "state_real_camera": float(np.median(camera_moves)),
            "top_pose_spread": float(np.median(pose_spread))}


def _near_the_goal(env, rng) -> dict:
    """The views either side of the goal (the nearest pair over d = 10, 20, 30 deg of the medians
    over rolls and elevations 60-85), and one gripper roll at elevations 85 and 75 (the median, and
    the share below 1), in thresholds, noise-free."""
    sides = {d: [] for d in (10.0, 20.0, 30.0)}
    for elevation in (60.0, 75.0, 85.0):
        for roll in range(0, 180, 30):
            goal_roll = env.goal_rolls(roll)[0]
            for d in sides:
                sides[d].append(_apart(env, _top_state(env, rng, roll, goal_roll + d, None, elevation=elevation),
                                       _top_state(env, rng, roll, goal_roll - d, None, elevation=elevation)))
    heights = []
    for roll in range(0, 180, 30):
        goal_roll = env.goal_rolls(roll)[0]
        for d in (-30.0, -20.0, -10.0, 10.0, 20.0, 30.0):
            heights.append(_apart(env, _top_state(env, rng, roll, goal_roll + d, None, elevation=85.0),
                                  _top_state(env, rng, roll, goal_roll + d, None, elevation=75.0)))
    return {"goal_sides_apart": float(min(np.median(v) for v in sides.values())),
            "elevations_apart": float(np.median(heights)), "elevations_one_state": float(np.mean(np.array(heights) < 1.0))}


def _approach(env, gripper_roll_deg: float) -> dict:
    """A coarse approach to ``gripper_roll_deg``: rising all the way, turning on the way up (the
    diagonal actions) until within half a roll step of it; the last step's info."""
    while True:
        d = ((gripper_roll_deg - env.roll_deg + 180.0) % 360.0) - 180.0
        action = 3 if d > 2.5 else (4 if d < -2.5 else 2)
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return info


def _fine_phase(task_object, cameras, rng, within_deg: float | None) -> dict:
    """The precise task's fine phase after ``FINE_EPISODES`` approaches, each the object at a
    random roll and place in its disk, through a random real camera, the approach ending off the
    goal by a turn drawn within ``within_deg`` either way (None: half the grasp's symmetry, so
    anywhere), on the 5-deg grid; the share ending within 1 deg and 1 cm (the field's test) and
    the worst roll and position errors."""
    from services.env.acch_servo import AcchServoEnv
    from services.recipes import DEFAULT_ALGO, RECIPES

    env = AcchServoEnv(object=task_object, task="precise", **RECIPES[DEFAULT_ALGO].view())
    rolls, positions = [], []
    try:
        spread = env.object.symmetry_deg / 2.0 if within_deg is None else within_deg
        for k in range(FINE_EPISODES):
            env.set_camera(cameras.sample(rng)[0])
            roll = float(rng.uniform(0.0, 360.0))
            env.reset(seed=k, options={"object_roll_deg": roll})
            info = _approach(env, round((env.goal_rolls(roll)[0] + rng.uniform(-spread, spread)) / 5.0) * 5.0)
            rolls.append(info["roll_error_deg"])
            positions.append(info["position_error_mm"])
    finally:
        env.close()
    rolls, positions = np.array(rolls), np.array(positions)
    return {"fine_after_deg": spread, "fine_converged": float(np.mean((rolls <= 1.0) & (positions <= 10.0))),
            "fine_max_roll_deg": float(rolls.max()), "fine_max_position_mm": float(positions.max())}


def measure(task_object, progress=None, task: str = "precise") -> dict:
    """The object's limits (the module docstring) under the default recipe's view, for ``task``
    (the precise task's fine phase too); ``progress`` (a callable taking a short phrase) hears
    each part as it starts."""
    from services.env.acch_servo import AcchServoEnv
    from services.recipes import DEFAULT_ALGO, RECIPES
    from services.world.camera import CameraRandomizer

    say = progress or (lambda phrase: None)
    env = AcchServoEnv(object=task_object)
    try:
        say("goal views")
        out = _goal_views(env)
        env.set_view(**RECIPES[DEFAULT_ALGO].view())
        say("start views")
        out.update(_start_views(env))
        cameras, rng = CameraRandomizer.parse("real"), np.random.default_rng(0)
        say("the goal through a real camera")
        out.update(_goal_through_a_real_camera(env, cameras, rng))
        say("tone and light reads")
        out.update(_tone_and_light_reads(env, rng))
        say("top states")
        out.update(_top_states(env, cameras, rng))
        say("near the goal")
        out.update(_near_the_goal(env, rng))
    finally:
        env.close()
    if task == "precise":
        near = guides_the_approach(out)
        say("the fine phase after approaches that end " + ("near the goal" if near else "anywhere"))
        out.update(_fine_phase(task_object, cameras, rng, NEAR_DEG if near else None))
    return out


@dataclass(frozen=True)
class Finding:
    ok: bool
    sentence: str


# the bounds of each finding: on their right side every object's runs met every target (docs/objects.md)
MAX_ONE_COLOUR = 0.98        # share of the object's top, in the goal view, in one colour
MIN_GOAL_SIDES = 1.0         # the views either side of the goal, x threshold
MAX_POSE_SPREAD = 1.0        # two views of one top pose, x threshold
MIN_GOAL_SEEN = 0.75         # the right top view judged goal through a real camera
MIN_FINE_CONVERGED = 0.85    # the precise task: the fine phase's episodes within 1 deg and 1 cm
NEAR_DEG = 10.0              # ... after approaches within this of the goal (the paper task's max) when
                             # the ACCH guides them, else anywhere


def findings(limits: dict, task: str = "precise") -> list[Finding]:
    """One sentence per limit of ``task``, each saying whether it lets the object be learned to
    every target of that task, and if not, what would help. The paper's task: the texture, the
    goal check's read of a turn, which way to turn near the goal, one pose, the goal through a real
    camera. The precise task turns from the goal image at the top, so what limits it is the fine
    phase after where the learned approach ends (near the goal when the first three let the ACCH
    guide it, else anywhere), one pose and the goal through a real camera (the approach's reward)."""
    paper = _paper_findings(limits)
    if task == "paper":
        return paper
    return [_fine_finding(limits, paper[:3])] + paper[3:]


def guides_the_approach(limits: dict) -> bool:
    """The texture, the goal check's read of a turn and the views either side of the goal let the
    learned approach end within a step or two of the goal (the paper's task's targets)."""
    return all(f.ok for f in _paper_findings(limits)[:3])


def _fine_finding(limits: dict, approach: list[Finding]) -> Finding:
    converged, near = limits["fine_converged"], all(f.ok for f in approach)
    where = (f"within {limits['fine_after_deg']:g} deg of the goal (the ACCH guides the approach there)" if near else
             "anywhere (the ACCH cannot guide the approach near the goal: "
             + ", ".join(f.sentence.split(":")[0] for f in approach if not f.ok) + ")")
    ok = converged >= MIN_FINE_CONVERGED
    return Finding(ok, f"the fine phase: after approaches that end {where}, {converged:.0%} of {FINE_EPISODES} "
                   f"episodes end within 1 deg and 1 cm (worst {limits['fine_max_roll_deg']:.2f} deg, "
                   f"{limits['fine_max_position_mm']:.1f} mm)" + (
                       f" (at least {MIN_FINE_CONVERGED:.0%})" if ok else
                       f", under {MIN_FINE_CONVERGED:.0%}: the top and its outline look alike at rolls the grasp "
                       "tells apart; a texture on the top, the grasp's true symmetry, or a larger object"))


def _paper_findings(limits: dict) -> list[Finding]:
    share, sides = limits["one_colour_share"], limits["goal_sides_apart"]
    spread, seen = limits["top_pose_spread"], limits["goal_seen_real_camera"]
    read, tolerance = limits["rotation_read_error_5deg"], limits["goal_tolerance_deg"]
    return [
        Finding(share <= MAX_ONE_COLOUR,
                f"texture: {share:.0%} of the object's top is one colour" + (
                    f" (at most {MAX_ONE_COLOUR:.0%} lets the ACCH tell rolls apart)" if share <= MAX_ONE_COLOUR else
                    f", more than the {MAX_ONE_COLOUR:.0%} that lets the ACCH tell rolls apart: print a texture on "
                    "the top")),
        Finding(5.0 - read > tolerance,
                f"turns: the goal check reads a 5-deg turn of the top as {5.0 - read:.2f} deg" + (
                    f" (beyond its {tolerance:.2f}-deg tolerance: it tells the goal from a step off)"
                    if 5.0 - read > tolerance else
                    f", within its {tolerance:.2f}-deg tolerance: a step off looks like the goal; a top texture "
                    "without that symmetry, or another grasp axis")),
        Finding(sides >= MIN_GOAL_SIDES,
                f"which way to turn: the views either side of the goal lie {sides:.1f}x the codebook's threshold "
                "apart" + (f" ({MIN_GOAL_SIDES:g}x or more: states of their own)" if sides >= MIN_GOAL_SIDES else
                           f", under {MIN_GOAL_SIDES:g}x: states shared by both sides, which cannot tell which way to "
                           "turn; a top texture that differs either side of the grasp axis, or another grasp axis")),
        Finding(spread <= MAX_POSE_SPREAD,
                f"one pose: two views of one top pose under the joint noise lie {spread:.1f}x the threshold apart"
                + (" (under 1x: one state)" if spread <= MAX_POSE_SPREAD else
                   ", over 1x: the noise alone makes new states; a larger object, or a coarser texture")),
        Finding(seen >= MIN_GOAL_SEEN,
                f"the goal through a real camera: the right top view is judged goal {seen:.0%} of the time" + (
                    f" (at least {MIN_GOAL_SEEN:.0%})" if seen >= MIN_GOAL_SEEN else
                    f", under {MIN_GOAL_SEEN:.0%}: a larger object, or a top with more contrast")),
    ]


def verdict(found: list[Finding], task: str = "precise") -> str:
    if all(f.ok for f in found):
        return "can be learned to every target of the " + (
            "paper's task (mean <= 2, p95 <= 5, max <= 10 deg)" if task == "paper" else
            "precise task (mean <= 0.5, p95 <= 1.2, max <= 2.5 deg, 95% within 1 deg and 1 cm)")
    return "may miss the targets: " + "; ".join(f.sentence.split(":")[0] for f in found if not f.ok)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from services.env.tasks import TASKS
    from services.recipes import DEFAULT_ALGO, RECIPES

    default = RECIPES[DEFAULT_ALGO].task
    parser.add_argument("object", metavar="NAME|FOLDER", help="a built-in object, or a folder with object.json "
                        "(docs/objects.md)")
    parser.add_argument("--task", choices=TASKS, default=default,
                        help=f"the task whose targets the object is checked against (default {default}, the default's)")
    parser.add_argument("--json", action="store_true", help="print the limits and findings as one JSON line too")


def run(args: argparse.Namespace) -> int:
    """Exit 0 when the object can be learned to every target of the task, 1 when a finding says
    it may not, 2 when it cannot be read."""
    import json

    from services.world.catalog import resolve

    task_object = resolve(args.object)          # UsageError (one sentence, exit 2) when unreadable
    t0 = time.perf_counter()
    print(f"check-object {task_object.name} ({args.task} task): measuring its views...", file=sys.stderr, flush=True)
    limits = measure(task_object, lambda phrase: print(f"  {phrase}", file=sys.stderr, flush=True), args.task)
    found = findings(limits, args.task)
    for finding in found:
        print(f"{'ok  ' if finding.ok else 'MISS'} {finding.sentence}")
    print(f"{task_object.name} {verdict(found, args.task)} ({time.perf_counter() - t0:.0f} s)")
    if args.json:
        print(json.dumps({"object": task_object.name, "task": args.task, "limits": limits,
                          "findings": [{"ok": f.ok, "sentence": f.sentence} for f in found]}))
    return 0 if all(f.ok for f in found) else 1
