"""Any textured object: the default training on every built-in object, held to every target.

    python bench/objects.py [--objects all|NAME,...] [--seeds 3] [--steps 20000] [--every 5000]
                            [--workers 2] [--out runs/objects] [--resume] [--replot] [--reevaluate]

Each (object, seed) run is the default recipe (``acch-servo train``'s: hindsight, 20,000 env
steps under a random light and camera, its image smoothing and tone correction) with the actor's
episode loop and the learner in-process (``services/in_process.py``, as ``bench/few_trials.py``,
whose run it is). At the first episode end past every ``--every`` steps and at the end the greedy
controller is evaluated on the held-out rolls (0.5:360:1, noise seed 1), at the end also on the
360 training rolls (0:360:1, seed 0). Targets: mean <= 2 deg, p95 <= 5, max <= 10, every
episode at the top.

Besides, per object, what limits the ACCH, measured on its goal views (noise-free, 18 object
rolls): the largest share of the camera's disk in one palette colour, and the goal check's
rotation read against a true turn of 5 deg (its error); on its start views through the ideal
camera, how far the light and tone read stray from none, and how often one start view reads a
known tone curve (gamma 0.75, 1.33) the right way; and the share of right top views the
goal check judges goal through a random real camera (``--camera-randomize real``); through a
sensor's read noise alone (6/255), how far the light read strays; and how far a random real
camera moves the top view's state (L1 of the default view's ACCH), against a 5-degree turn;
and how far apart the codebook's metric puts two views of one top pose (joint noise 0.5 deg),
in units of its threshold (past 1: each is a new state), and the views on either side of the
goal (gripper roll goal +- 10, 20, 30 deg, elevations 60-85; below 1: one state, which cannot
tell which way to turn); and two views of one gripper roll (goal +- 10, 20, 30 deg) at elevations
85 and 75 (below 1: one state, whose values cannot say how many rises are left).

``--reevaluate`` evaluates the saved checkpoints (DIR/NAME-seedK/) again with the controller as
the code has it now, on both roll sets, and replaces the end figures (the earlier evaluations
during training stay as they were measured; each run records ``reevaluated``).

Prints one line per object (steps to every target per seed, first/for good; mean / p95 / max
at the end on both roll sets; training time; states; the limits) and a summary line;
writes DIR/objects.json, DIR/objects.md (the docs' table) and DIR/views.png (each object's start
and goal views side by side; ``--views-only`` draws just that, e.g. for the README's picture).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from few_trials import evaluate_policy, run_one, steps_to_targets  # noqa: E402

from services.evaluation.targets import meets  # noqa: E402

HELD_OUT = "0.5:360:1"


def limits(name: str) -> dict:
    """What limits the ACCH on an object (the module docstring): on its goal views the largest
    share of the disk in one colour and the rotation read's error at a true 5 deg; on its start
    views (elevation 0, where each episode reads the light and the camera's tone curve), what
    the default view reads there through the ideal camera under the scene's own light, which
    should be no correction: the largest gain's distance from 1 (median) and the share of
    views given a tone curve."""
    from services.acch import rotation_deg
    from services.recipes import DEFAULT_ALGO, RECIPES
    from services.env.acch_servo import AcchServoEnv

    env = AcchServoEnv(object=name)
    n, bins = env.n_colors, env.goal_check.n_angle_bins
    shares, misses = [], []
    for roll in range(0, 180, 10):
        goal_roll = env.goal_rolls(roll)[0]
        image = env.goal_image(roll, goal_roll)
        labels = env.labels(image)[env.mask]
        shares.append(np.bincount(labels.ravel(), minlength=n).max() / labels.size)
        turned = env.goal_features(env.goal_image(roll, goal_roll + 5.0))
        misses.append(abs(abs(rotation_deg(turned, env.goal_features(image), n, bins)) - 5.0))
    env.set_view(**RECIPES[DEFAULT_ALGO].view())
    gains, toned = [], []
    for roll in range(0, 360, 20):
        env.physics.set_object_roll(roll)
        env.physics.set_joints(env.physics.inverse_kinematics(0.0, 0.0))
        env.new_view()
        env.perceive(env.physics.render())
        gains.append(float(np.abs(np.asarray(env._gains)[:3] - 1.0).max()))
        toned.append(env._tone not in (None, 1.0))
    # the right view through a real camera, as a training episode meets it: the start view read
    # first (light and tone), then the top view at the goal roll, with the default joint noise
    from services.world.camera import CameraRandomizer, apply
    cameras, rng, seen = CameraRandomizer.parse("real"), np.random.default_rng(0), []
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
    from services.acch import distance
    from services.world.camera import CameraSettings
    # the tone read of one start view through a known curve: the share read the right way
    # (an exponent on the curve's side of 1), for gamma 0.75 and 1.33
    right = []
    for gamma in (0.75, 1.33):
        for roll in range(0, 360, 20):
            env.physics.set_object_roll(roll)
            env.physics.set_joints(env.physics.inverse_kinematics(0.0, 0.0))
            image = apply(env.physics.render(), CameraSettings(gamma=gamma), rng)
            evidence = env.constancy.tone_evidence(env._smoothed(image))
            read = 1.0 if evidence is None else env.constancy.decide_tone(evidence, 1)[0]
            right.append((read - 1.0) * (gamma - 1.0) > 0)
    # the light read through a noisy sensor alone (read noise 6/255): it should still read none
    env.set_placement((0.0, 0.0))
    noisy = []
    env.set_camera(CameraSettings(read_noise=6.0))
    for roll in range(0, 360, 30):
        env.physics.set_object_roll(roll)
        env.physics.move_to(0.0, 0.0)
        env.new_view()
        env.perceive(apply(env.physics.render(), env.camera, rng))
        noisy.append(float(np.abs(np.asarray(env._gains)[:3] - 1.0).max()))
    # how far a real camera moves the top view's state, against how far a 5-degree turn does
    def top_state(roll, gripper_roll, camera, joint_noise_deg=0.0, elevation=90.0):
        env.set_camera(camera)
        env.physics.set_object_roll(roll)
        env.physics.move_to(0.0, 0.0)
        env.new_view()
        env.perceive(apply(env.physics.render(), env.camera, rng))
        env.physics.move_to(elevation, gripper_roll, joint_noise_deg, rng)
        return env.perceive(apply(env.physics.render(), env.camera, rng))
    # and how far apart the codebook (its metric, services/acch/codebook.py) puts two views of one
    # top pose, noise-free and with the default joint noise: past its threshold, a new state
    from services.acch.codebook import Codebook

    def apart(one, other):
        """How far the codebook puts ``other`` from a state made of ``one``, in thresholds."""
        codebook = Codebook(one.shape[0], harmonic=env.state_harmonic())
        codebook.add(one)
        return codebook.match(other)[1] / codebook.threshold
    turn_moves, camera_moves, pose_spread = [], [], []
    for roll in range(0, 180, 20):
        goal_roll = env.goal_rolls(roll)[0]
        ideal = top_state(roll, goal_roll, None)
        turn_moves.append(distance(ideal, top_state(roll, goal_roll + 5.0, None), "l1"))
        camera_moves.append(distance(ideal, top_state(roll, goal_roll, cameras.sample(rng)[0]), "l1"))
        again = top_state(roll, goal_roll, None, 0.5)    # the pose again, its own start view read first
        pose_spread.append(apart(ideal, again))
    # and how far apart it puts the views on either side of the goal (gripper roll goal + d and
    # goal - d, noise-free, elevations 60-85): below 1 they are one state, which cannot tell which
    # way to turn; the nearest pair (over d = 10, 20, 30 deg) of the medians over rolls and elevations
    sides = {d: [] for d in (10.0, 20.0, 30.0)}
    for elevation in (60.0, 75.0, 85.0):
        for roll in range(0, 180, 30):
            goal_roll = env.goal_rolls(roll)[0]
            for d in sides:
                sides[d].append(apart(top_state(roll, goal_roll + d, None, elevation=elevation),
                                      top_state(roll, goal_roll - d, None, elevation=elevation)))
    # and how far apart it puts two views of one gripper roll 10 deg of elevation apart near the top
    # (elevations 85 and 75, gripper roll goal +- 10, 20, 30 deg, noise-free): below 1 they are one
    # state, whose values cannot say how many rises are left (the median, and the share below 1)
    heights = []
    for roll in range(0, 180, 30):
        goal_roll = env.goal_rolls(roll)[0]
        for d in (-30.0, -20.0, -10.0, 10.0, 20.0, 30.0):
            heights.append(apart(top_state(roll, goal_roll + d, None, elevation=85.0),
                                 top_state(roll, goal_roll + d, None, elevation=75.0)))
    env.close()
    return {"elevations_apart": float(np.median(heights)), "elevations_one_state": float(np.mean(np.array(heights) < 1.0)),
            "one_colour_share": float(np.max(shares)), "rotation_read_error_5deg": float(np.median(misses)),
            "goal_seen_real_camera": float(np.mean(seen)), "light_misread_noise": float(np.median(noisy)),
            "tone_read_right": float(np.mean(right)), "top_pose_spread": float(np.median(pose_spread)),
            "goal_sides_apart": float(min(np.median(v) for v in sides.values())),
            "state_turn_5deg": float(np.median(turn_moves)), "state_real_camera": float(np.median(camera_moves)),
            "light_misread": float(np.median(gains)), "tone_misread_share": float(np.mean(toned)),
            "goal_tolerance_deg": env.goal_check.tolerance_deg}


def views(names: list[str], path: Path) -> Path:
    """Each object's start view (elevation 0, gripper roll 0) and goal view (elevation 90), the
    object at roll 30, side by side: one row per object, named."""
    import cv2

    from services.env.acch_servo import AcchServoEnv

    tiles = []
    for name in names:
        env = AcchServoEnv(object=name)
        physics = env.physics
        physics.set_object_roll(30.0)
        physics.set_joints(physics.inverse_kinematics(0.0, 0.0))
        start = physics.render()
        goal = env.goal_image(30.0)
        label = np.full((200, 150, 3), 255, np.uint8)
        obj = env.object
        lines = [name, "x".join(f"{v * 100:.3g}" for v in obj.size_m) + " cm", f"grasp mod {obj.symmetry_deg:g} deg"]
        for k, text in enumerate(lines):
            cv2.putText(label, text, (6, 80 + 24 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(np.hstack([label, start, np.full((200, 4, 3), 255, np.uint8), goal]))
        env.close()
    pairs = [np.hstack([tiles[i], np.full((200, 12, 3), 255, np.uint8),
                        tiles[i + 1] if i + 1 < len(tiles) else np.full_like(tiles[i], 255)])
             for i in range(0, len(tiles), 2)]
    picture = np.vstack([np.vstack([p, np.full((6, p.shape[1], 3), 255, np.uint8)]) for p in pairs])
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), picture[..., ::-1])
    return path


def reevaluate(job: tuple[str, int, str, str, int]) -> tuple[str, int, str, dict]:
    """One saved run's checkpoint, evaluated again on one roll set: (name, seed, rolls, figures)."""
    from services.evaluation.policy import GreedyPolicy
    from services.evaluation.run_eval import parse_rolls
    from services.learner import checkpoint
    from services.recipes import DEFAULT_ALGO, RECIPES
    from services.env.acch_servo import AcchServoEnv

    name, seed, rolls, out, noise_seed = job
    policy = GreedyPolicy.load(Path(out) / f"{name}-seed{seed}" / checkpoint.CHECKPOINT_NAME)
    env = AcchServoEnv(object=name, **RECIPES[DEFAULT_ALGO].view())   # the view the run trained with
    return name, seed, rolls, evaluate_policy(env, policy, parse_rolls(rolls), noise_seed)


def line(name: str, runs: list[dict], limit: dict) -> str:
    needed = [steps_to_targets(r) for r in runs]
    held = [r["points"][-1] for r in runs]
    train = [r["train_rolls"] for r in runs]

    def figs(rows):
        return ", ".join(f"{r['mean_error_deg']:.2f}/{r['p95_error_deg']:.2f}/{r['max_error_deg']:.2f}"
                         + ("" if r["reached_top_rate"] == 1 else f" top {r['reached_top_rate']:.0%}") for r in rows)
    met = sum(n[1] is not None and meets(t) for n, t in zip(needed, train))
    shown = ", ".join("/".join("-" if v is None else str(v) for v in n) for n in needed)
    return (f"{name}: {met}/{len(runs)} seeds meet every target; steps to targets (first/for good) [{shown}]; "
            f"at the end held-out {figs(held)}, 0:360:1 {figs(train)} (mean/p95/max deg); "
            f"train {statistics.median(r['wall_s'] for r in runs):.0f} s, states "
            f"{'/'.join(str(r['states']) for r in runs)}; one colour {limit['one_colour_share']:.0%} of the top view, "
            f"rotation read off by {limit['rotation_read_error_5deg']:.2f} deg at 5 (tolerance "
            f"{limit.get('goal_tolerance_deg', 2.5):g}); on the ideal camera the light read off by "
            f"{limit.get('light_misread', float('nan')):.2f}, a tone curve read on {limit.get('tone_misread_share', float('nan')):.0%} "
            f"of the start views, a known curve (gamma 0.75, 1.33) read the right way on "
            f"{limit.get('tone_read_right', float('nan')):.0%}; through read noise 6/255 the light read off by "
            f"{limit.get('light_misread_noise', float('nan')):.2f}; a real camera moves the top view's state "
            f"{limit.get('state_real_camera', float('nan')) / limit.get('state_turn_5deg', float('nan')):.1f}x as far as "
            f"a 5-deg turn does; two views of one top pose (joint noise) lie "
            f"{limit.get('top_pose_spread', float('nan')):.1f}x the codebook's threshold apart, the views on either "
            f"side of the goal (elevation 60-85) {limit.get('goal_sides_apart', float('nan')):.1f}x, one gripper roll at "
            f"elevations 85 and 75 {limit.get('elevations_apart', float('nan')):.1f}x (one state "
            f"{limit.get('elevations_one_state', float('nan')):.0%}); "
            f"the right top view judged goal through a real camera "
            f"{limit.get('goal_seen_real_camera', float('nan')):.0%}")


def table(by_object: dict, limit: dict) -> str:
    rows = ["| object | seeds meeting every target | steps to targets (per seed) | held-out mean / p95 / max "
            "(per seed) | 0:360:1 mean / p95 / max (per seed) | states | train s | one colour | rotation read off at 5 deg "
            "| light read off (ideal camera) | tone read (ideal camera) | known curve read the right way "
            "| light read off (read noise 6/255) "
            "| top state moved by a real camera / by a 5-deg turn | one top pose's views apart (x threshold) "
            "| the goal's two sides apart (x threshold) | elevations 85 and 75 apart (x threshold; one state) "
            "| goal seen (real camera) |",
            "| --- | ---: | --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: "
            "| ---: |"]
    for name, runs in by_object.items():
        needed = [steps_to_targets(r) for r in runs]
        train = [r["train_rolls"] for r in runs]
        met = sum(n[1] is not None and meets(t) for n, t in zip(needed, train))

        def figs(rows):
            return "; ".join(f"{r['mean_error_deg']:.2f} / {r['p95_error_deg']:.2f} / {r['max_error_deg']:.2f}"
                             for r in rows)
        rows.append(f"| {name} | {met}/{len(runs)} | {', '.join('-' if n[1] is None else str(n[1]) for n in needed)} | "
                    f"{figs([r['points'][-1] for r in runs])} | {figs(train)} | "
                    f"{'/'.join(str(r['states']) for r in runs)} | {statistics.median(r['wall_s'] for r in runs):.0f} | "
                    f"{limit[name]['one_colour_share']:.0%} | {limit[name]['rotation_read_error_5deg']:.2f} | "
                    f"{limit[name].get('light_misread', float('nan')):.2f} | "
                    f"{limit[name].get('tone_misread_share', float('nan')):.0%} of start views | "
                    f"{limit[name].get('tone_read_right', float('nan')):.0%} | "
                    f"{limit[name].get('light_misread_noise', float('nan')):.2f} | "
                    f"{limit[name].get('state_real_camera', float('nan')):.3f} / "
                    f"{limit[name].get('state_turn_5deg', float('nan')):.3f} | "
                    f"{limit[name].get('top_pose_spread', float('nan')):.1f} | "
                    f"{limit[name].get('goal_sides_apart', float('nan')):.1f} | "
                    f"{limit[name].get('elevations_apart', float('nan')):.1f}; "
                    f"{limit[name].get('elevations_one_state', float('nan')):.0%} | "
                    f"{limit[name].get('goal_seen_real_camera', float('nan')):.0%} |")
    return "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    from services.world.builtin_objects import BUILT_IN
    from services.recipes import DEFAULT_ALGO, RECIPES

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", default="all", help=f"all, or some of {','.join(BUILT_IN)} (comma-separated)")
    parser.add_argument("--seeds", type=int, default=3, help="seeds per object (default 3)")
    parser.add_argument("--steps", type=int, default=RECIPES[DEFAULT_ALGO].steps,
                        help=f"env steps per run (default {RECIPES[DEFAULT_ALGO].steps}, the default recipe's)")
    parser.add_argument("--every", type=int, default=5000, help="evaluate every this many env steps (default 5000)")
    parser.add_argument("--workers", type=int, default=2, help="runs at once (default 2)")
    parser.add_argument("--out", type=Path, default=Path("runs/objects"))
    parser.add_argument("--replot", action="store_true", help="only print the lines and redraw from the JSON "
                        "(the limits are measured again and stored)")
    parser.add_argument("--reevaluate", action="store_true", help="evaluate the saved checkpoints again with "
                        "the controller as it is now (the end figures; needs DIR/objects.json and the checkpoints)")
    parser.add_argument("--resume", action="store_true", help="keep the runs DIR/objects.json holds and run "
                        "only the others")
    parser.add_argument("--views-only", type=Path, default=None, metavar="PNG",
                        help="only draw every object's start and goal views into PNG")
    args = parser.parse_args(argv)
    names = list(BUILT_IN) if args.objects == "all" else [n.strip() for n in args.objects.split(",") if n.strip()]
    unknown = [n for n in names if n not in BUILT_IN]
    if unknown or not names:
        parser.error(f"--objects: {', '.join(unknown) or 'none given'}; give all or some of {', '.join(BUILT_IN)}")
    if args.views_only:
        print(f"objects: views of {len(names)} objects in {views(names, args.views_only)}")
        return 0
    if not (1 <= args.seeds <= 20 and args.steps >= 1 and args.every >= 1 and args.workers >= 1):
        parser.error("--seeds must lie in 1..20, and --steps, --every and --workers must be >= 1")
    args.out.mkdir(parents=True, exist_ok=True)
    store = args.out / "objects.json"
    started = time.time()
    if args.replot or args.reevaluate:
        flag = "--replot" if args.replot else "--reevaluate"
        if not store.is_file():
            parser.error(f"{flag}: {store} does not exist; run without {flag} first")
        saved = json.loads(store.read_text())
        results = saved["runs"]
        limit = {name: limits(name) for name in names}      # measured again: quick, and what the code is now
        saved["limits"] = {**saved.get("limits", {}), **limit}
        store.write_text(json.dumps(saved, indent=1))
    if args.reevaluate:
        from services.learner import checkpoint
        runs = {(r["name"], r["seed"]): r for r in results if r["name"] in names and r["seed"] < args.seeds}
        missing = [f"{n}-seed{k}" for n, k in runs if not (args.out / f"{n}-seed{k}" / checkpoint.CHECKPOINT_NAME).is_file()]
        if missing:
            parser.error(f"--reevaluate: no checkpoint in {args.out} for {', '.join(missing)}; train those runs again")
        jobs = [(n, k, rolls, str(args.out), noise_seed) for n, k in runs
                for rolls, noise_seed in ((HELD_OUT, 1), ("0:360:1", 0))]
        with mp.get_context("spawn").Pool(args.workers) as pool:
            for done, (n, k, rolls, figures) in enumerate(pool.imap_unordered(reevaluate, jobs), 1):
                run = runs[(n, k)]
                if rolls == HELD_OUT:
                    run["points"][-1] = {**run["points"][-1], **figures}
                else:
                    run["train_rolls"] = figures
                run["reevaluated"] = time.strftime("%Y-%m-%d")
                store.write_text(json.dumps({**saved, "runs": results}, indent=1))
                print(f"  {n} seed {k} on {rolls}: mean {figures['mean_error_deg']:.2f} p95 "
                      f"{figures['p95_error_deg']:.2f} max {figures['max_error_deg']:.2f} deg ({done}/{len(jobs)})",
                      file=sys.stderr, flush=True)
    elif not args.replot:
        kept = json.loads(store.read_text()) if args.resume and store.is_file() else {"runs": [], "limits": {}}
        results = [r for r in kept["runs"] if r["name"] in names and r["seed"] < args.seeds]
        done = {(r["name"], r["seed"]) for r in results}
        limit = {name: kept["limits"].get(name) or limits(name) for name in names}
        # seed by seed: with the time to run only some, every object has its first seeds
        jobs = [(DEFAULT_ALGO, seed, args.steps, args.every, HELD_OUT, str(args.out), {"object": name}, name)
                for seed in range(args.seeds) for name in names if (name, seed) not in done]
        with mp.get_context("spawn").Pool(args.workers) as pool:
            for result in pool.imap_unordered(run_one, jobs):
                results.append(result)
                store.write_text(json.dumps({"runs": results, "limits": limit}, indent=1))
    by_object = {name: sorted((r for r in results if r["name"] == name), key=lambda r: r["seed"]) for name in names}
    by_object = {name: runs for name, runs in by_object.items() if runs}
    for name, runs in by_object.items():
        print(line(name, runs, limit[name]), flush=True)
    (args.out / "objects.md").write_text(table(by_object, limit))
    views(list(by_object), args.out / "views.png")
    all_met = [name for name, runs in by_object.items()
               if all(steps_to_targets(r)[1] is not None and meets(r["train_rolls"]) for r in runs)]
    print(f"objects ({len(by_object)} objects x {args.seeds} seeds, {args.steps} env steps, default recipe): "
          f"every target on every seed for {len(all_met)}/{len(by_object)} ({', '.join(all_met) or 'none'}); "
          f"{time.time() - started:.0f} s; table {args.out / 'objects.md'}, views {args.out / 'views.png'}", flush=True)
    return 0 if len(all_met) == len(by_object) else 1


if __name__ == "__main__":
    sys.exit(main())
