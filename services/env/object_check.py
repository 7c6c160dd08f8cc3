"""``acch-servo check-object NAME|FOLDER``: before training, can this object be learned to every
target, and if not, why and what would help.

What it measures (``measure``) is what limits the ACCH on an object, on its own rendered views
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
  random real camera moves the top view's state against a 5-degree turn.

``findings`` turns them into one sentence each, with the bounds that separate the objects that
met every target from those that did not (docs/objects.md has the runs behind each bound).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass

import numpy as np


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


def measure(task_object, progress=None) -> dict:
    """The object's limits (the module docstring) under the default recipe's view; ``progress``
    (a callable taking a short phrase) hears each part as it starts."""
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
    return out


@dataclass(frozen=True)
class Finding:
    ok: bool
    sentence: str


# the bounds of each finding: on their right side every object's runs met every target (docs/objects.md)
MAX_ONE_COLOUR = 0.92        # share of the object's top, in the goal view, in one colour
MIN_GOAL_SIDES = 2.0         # the views either side of the goal, x threshold
MAX_POSE_SPREAD = 1.0        # two views of one top pose, x threshold
MIN_GOAL_SEEN = 0.75         # the right top view judged goal through a real camera


def findings(limits: dict) -> list[Finding]:
    """One sentence per limit, each saying whether it lets the object be learned to every target,
    and if not, what would help."""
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
                "apart" + (" (2x or more: states of their own, noise and all)" if sides >= MIN_GOAL_SIDES else
                           ", under 2x: states shared by both sides, which cannot tell which way to turn; a top "
                           "texture that differs either side of the grasp axis, or another grasp axis")),
        Finding(spread <= MAX_POSE_SPREAD,
                f"one pose: two views of one top pose under the joint noise lie {spread:.1f}x the threshold apart"
                + (" (under 1x: one state)" if spread <= MAX_POSE_SPREAD else
                   ", over 1x: the noise alone makes new states; a larger object, or a coarser texture")),
        Finding(seen >= MIN_GOAL_SEEN,
                f"the goal through a real camera: the right top view is judged goal {seen:.0%} of the time" + (
                    f" (at least {MIN_GOAL_SEEN:.0%})" if seen >= MIN_GOAL_SEEN else
                    f", under {MIN_GOAL_SEEN:.0%}: a larger object, or a top with more contrast")),
    ]


def verdict(found: list[Finding]) -> str:
    if all(f.ok for f in found):
        return "can be learned to every target (mean <= 2, p95 <= 5, max <= 10 deg)"
    return "may miss the targets: " + "; ".join(f.sentence.split(":")[0] for f in found if not f.ok)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("object", metavar="NAME|FOLDER", help="a built-in object, or a folder with object.json "
                        "(docs/objects.md)")
    parser.add_argument("--json", action="store_true", help="print the limits and findings as one JSON line too")


def run(args: argparse.Namespace) -> int:
    """Exit 0 when the object can be learned to every target, 1 when a finding says it may not,
    2 when it cannot be read."""
    import json

    from services.world.catalog import resolve

    task_object = resolve(args.object)          # UsageError (one sentence, exit 2) when unreadable
    t0 = time.perf_counter()
    print(f"check-object {task_object.name}: measuring its views...", file=sys.stderr, flush=True)
    limits = measure(task_object, lambda phrase: print(f"  {phrase}", file=sys.stderr, flush=True))
    found = findings(limits)
    for finding in found:
        print(f"{'ok  ' if finding.ok else 'MISS'} {finding.sentence}")
    print(f"{task_object.name} {verdict(found)} ({time.perf_counter() - t0:.0f} s)")
    if args.json:
        print(json.dumps({"object": task_object.name, "limits": limits,
                          "findings": [{"ok": f.ok, "sentence": f.sentence} for f in found]}))
    return 0 if all(f.ok for f in found) else 1
