"""Any textured object: the default training on every built-in object (and any folder), held
to every target, beside what ``acch-servo check-object`` said of it before training.

    python bench/objects.py [--objects all|NAME|FOLDER,...] [--task precise|paper] [--seeds 3]
                            [--steps 20000] [--every 5000] [--workers 2] [--out runs/objects-TASK]
                            [--resume] [--replot] [--reevaluate] [--views-only PNG]

Each (object, seed) run is the default recipe (``acch-servo train``'s: hindsight, 20,000 env
steps under a random light and camera, its image smoothing and tone correction) on ``--task``
(the default's, precise; or the paper's) with the actor's episode loop and the learner in-process
(``services/in_process.py``, as ``bench/few_trials.py``, whose run it is). At the first episode
end past every ``--every`` steps and at the end the greedy controller is evaluated on the held-out
rolls (0.5:360:1, noise seed 1), at the end also on the 360 training rolls (0:360:1, seed 0).
Targets: the task's (services/evaluation/targets.py; the paper's: mean <= 2 deg, p95 <= 5, max
<= 10, every episode at the top).

Per object, before the runs, ``acch-servo check-object``'s measurements and verdict
(services/env/object_check.py): the runs say whether the verdict was right.

``--reevaluate`` evaluates the saved checkpoints (DIR/NAME-seedK/) again with the controller as
the code has it now, on both roll sets, and replaces the end figures (the earlier evaluations
during training stay as they were measured; each run records ``reevaluated``).

Prints one line per object (the check's verdict; the seeds meeting every target; mean / p95 / max
at the end on both roll sets, the worst run's; training time; states) and a summary line (the
worst max over every run, and whether the check's verdicts matched the runs); writes
DIR/objects.json, DIR/objects.md (the docs' two tables: the runs, the limits) and DIR/views.png
(each object's start and goal views side by side).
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

from services.evaluation.targets import meets, missed  # noqa: E402

HELD_OUT = "0.5:360:1"


def limits(name: str, task: str) -> dict:
    """What limits ``task`` on an object (the module docstring): ``acch-servo check-object
    --task TASK``'s measurements (services/env/object_check.py), with its verdict."""
    from services.env.object_check import findings, measure

    measured = measure(name, task=task)
    return {**measured, "check_passes": all(f.ok for f in findings(measured, task))}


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
        lines = [obj.name, "x".join(f"{v * 100:.3g}" for v in obj.size_m) + " cm", f"grasp mod {obj.symmetry_deg:g} deg"]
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


def reevaluate(job: tuple) -> tuple[str, int, str, dict]:
    """One saved run's checkpoint, evaluated again on one roll set: (name, seed, rolls, figures)."""
    from services.evaluation.policy import GreedyPolicy
    from services.evaluation.run_eval import parse_rolls
    from services.learner import checkpoint
    from services.recipes import DEFAULT_ALGO, RECIPES
    from services.env.acch_servo import AcchServoEnv

    name, seed, rolls, out, noise_seed, spec, task = job
    policy = GreedyPolicy.load(Path(out) / f"{name}-seed{seed}" / checkpoint.CHECKPOINT_NAME)
    env = AcchServoEnv(object=spec, task=task, **RECIPES[DEFAULT_ALGO].view())   # the view the run trained with
    return name, seed, rolls, evaluate_policy(env, policy, parse_rolls(rolls), noise_seed)


def met(run: dict) -> bool:
    """Every target of its task, at the end, on both roll sets."""
    return meets(run["points"][-1]) and meets(run["train_rolls"])


def line(name: str, runs: list[dict], limit: dict) -> str:
    def figs(rows):
        return ", ".join(f"{r['mean_error_deg']:.2f}/{r['p95_error_deg']:.2f}/{r['max_error_deg']:.2f}"
                         + (f" pos {r['p95_position_mm']:.1f}/{r['max_position_mm']:.1f} mm"
                            f" conv {r['converged']['1deg_10mm']:.0%}" if "p95_position_mm" in r else "")
                         + ("" if r["reached_top_rate"] == 1 else f" top {r['reached_top_rate']:.0%}") for r in rows)
    check = "passes" if limit.get("check_passes") else "fails"
    misses = sorted({f"{label} {m}" for r in runs for label, rows in (("held-out", r["points"][-1]),
                     ("0:360:1", r["train_rolls"])) for m in missed(rows)})
    return (f"{name}: check {check}; {sum(met(r) for r in runs)}/{len(runs)} seeds meet every target"
            f"{' (missed: ' + '; '.join(misses) + ')' if misses else ''}; at the end "
            f"held-out {figs([r['points'][-1] for r in runs])}, 0:360:1 {figs([r['train_rolls'] for r in runs])} "
            f"(mean/p95/max deg); train {statistics.median(r['wall_s'] for r in runs):.0f} s, states "
            f"{'/'.join(str(r['states']) for r in runs)}")


def table(by_object: dict, limit: dict) -> str:
    """Two tables: the runs beside the check's verdict, and the limits the check measured."""
    def worst(rows):
        return max(rows, key=lambda r: r["max_error_deg"])
    def pose(rows):      # the precise task's: position p95 / max against the floor's, converged (1 deg, 1 cm)
        r = max(rows, key=lambda r: r["max_position_mm"])
        floor = r.get("floor") or {}
        return (f" {r['p95_position_mm']:.1f} / {r['max_position_mm']:.1f}"
                + (f" (floor {floor['p95_position_mm']:.1f} / {floor['max_position_mm']:.1f})" if floor else "")
                + f" | {min(x['converged']['1deg_10mm'] for x in rows):.0%} |")
    precise = all("p95_position_mm" in r["train_rolls"] for runs in by_object.values() for r in runs)
    rows = ["| object | check | seeds meeting every target | worst 0:360:1 mean / p95 / max | "
            "worst held-out mean / p95 / max |"
            + (" worst position p95 / max, mm | converged 1 deg, 1 cm |" if precise else "") + " states |",
            "| --- | --- | ---: | --- | --- |" + (" --- | ---: |" if precise else "") + " --- |"]
    for name, runs in by_object.items():
        train, held = worst([r["train_rolls"] for r in runs]), worst([r["points"][-1] for r in runs])
        both = [r["train_rolls"] for r in runs] + [r["points"][-1] for r in runs]
        rows.append(f"| {name} | {'passes' if limit[name].get('check_passes') else 'fails'} | "
                    f"{sum(met(r) for r in runs)}/{len(runs)} | "
                    f"{train['mean_error_deg']:.2f} / {train['p95_error_deg']:.2f} / {train['max_error_deg']:.2f} | "
                    f"{held['mean_error_deg']:.2f} / {held['p95_error_deg']:.2f} / {held['max_error_deg']:.2f} |"
                    + (pose(both) if precise else "")
                    + f" {min(r['states'] for r in runs)}-{max(r['states'] for r in runs)} |")
    fine = all("fine_converged" in limit[name] for name in by_object)     # the precise task's check
    rows += ["", "| object | one colour | 5-deg turn read off | goal's two sides apart | one pose's views apart "
             "| goal seen (real camera) |" + (" fine phase: after approaches within, converged |" if fine else ""),
             "| --- | ---: | ---: | ---: | ---: | ---: |" + (" ---: |" if fine else "")]
    for name in by_object:
        lim = limit[name]
        rows.append(f"| {name} | {lim['one_colour_share']:.0%} | {lim['rotation_read_error_5deg']:.2f} deg | "
                    f"{lim['goal_sides_apart']:.1f}x | {lim['top_pose_spread']:.1f}x | "
                    f"{lim['goal_seen_real_camera']:.0%} |"
                    + (f" {lim['fine_after_deg']:g} deg, {lim['fine_converged']:.0%} |" if fine else ""))
    return "\n".join(rows) + "\n"


def object_names(spec: str, parser) -> dict[str, str]:
    """--objects: name -> what ``--object`` takes (a built-in's name, or a folder)."""
    from services.errors import UsageError
    from services.world.builtin_objects import BUILT_IN
    from services.world.catalog import resolve

    if spec == "all":
        return {name: name for name in BUILT_IN}
    out = {}
    for item in (part.strip() for part in spec.split(",")):
        if item:
            try:
                out[resolve(item).name] = item
            except UsageError as exc:
                parser.error(f"--objects: {exc}")
    if not out:
        parser.error(f"--objects: none given; give all, or names of {', '.join(BUILT_IN)}, or folders")
    return out


def parse(argv):
    from services.recipes import DEFAULT_ALGO, RECIPES

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", default="all", help="all (the built-ins), or names and folders, comma-separated")
    parser.add_argument("--task", choices=("precise", "paper"), default=RECIPES[DEFAULT_ALGO].task,
                        help=f"the task trained and held to its targets (default {RECIPES[DEFAULT_ALGO].task})")
    parser.add_argument("--seeds", type=int, default=3, help="seeds per object (default 3)")
    parser.add_argument("--steps", type=int, default=RECIPES[DEFAULT_ALGO].steps,
                        help=f"env steps per run (default {RECIPES[DEFAULT_ALGO].steps}, the default recipe's)")
    parser.add_argument("--every", type=int, default=5000, help="evaluate every this many env steps (default 5000)")
    parser.add_argument("--workers", type=int, default=2, help="runs at once (default 2)")
    parser.add_argument("--out", type=Path, default=None, help="default runs/objects-TASK")
    parser.add_argument("--replot", action="store_true", help="only print the lines and redraw from the JSON "
                        "(the limits are measured again and stored)")
    parser.add_argument("--reevaluate", action="store_true", help="evaluate the saved checkpoints again with "
                        "the controller as it is now (the end figures; needs DIR/objects.json and the checkpoints)")
    parser.add_argument("--resume", action="store_true", help="keep the runs DIR/objects.json holds and run "
                        "only the others")
    parser.add_argument("--views-only", type=Path, default=None, metavar="PNG",
                        help="only draw every object's start and goal views into PNG")
    args = parser.parse_args(argv)
    args.names = object_names(args.objects, parser)
    args.out = args.out or Path(f"runs/objects-{args.task}")
    if not (1 <= args.seeds <= 20 and args.steps >= 1 and args.every >= 1 and args.workers >= 1):
        parser.error("--seeds must lie in 1..20, and --steps, --every and --workers must be >= 1")
    return parser, args


def rerun(args, parser, saved: dict) -> list[dict]:
    """--reevaluate: the saved checkpoints evaluated again; the runs with their new end figures."""
    from services.learner import checkpoint
    results = saved["runs"]
    runs = {(r["name"], r["seed"]): r for r in results if r["name"] in args.names and r["seed"] < args.seeds}
    missing = [f"{n}-seed{k}" for n, k in runs if not (args.out / f"{n}-seed{k}" / checkpoint.CHECKPOINT_NAME).is_file()]
    if missing:
        parser.error(f"--reevaluate: no checkpoint in {args.out} for {', '.join(missing)}; train those runs again")
    jobs = [(n, k, rolls, str(args.out), noise_seed, args.names[n], args.task) for n, k in runs
            for rolls, noise_seed in ((HELD_OUT, 1), ("0:360:1", 0))]
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for done, (n, k, rolls, figures) in enumerate(pool.imap_unordered(reevaluate, jobs), 1):
            run = runs[(n, k)]
            if rolls == HELD_OUT:
                run["points"][-1] = {**run["points"][-1], **figures}
            else:
                run["train_rolls"] = figures
            run["reevaluated"] = time.strftime("%Y-%m-%d")
            (args.out / "objects.json").write_text(json.dumps({**saved, "runs": results}, indent=1))
            print(f"  {n} seed {k} on {rolls}: mean {figures['mean_error_deg']:.2f} p95 "
                  f"{figures['p95_error_deg']:.2f} max {figures['max_error_deg']:.2f} deg ({done}/{len(jobs)})",
                  file=sys.stderr, flush=True)
    return results


def train_all(args, limit: dict, kept: dict) -> list[dict]:
    """The runs not yet kept, seed by seed (with the time to run only some, every object has its first seeds)."""
    from services.recipes import DEFAULT_ALGO
    results = [r for r in kept["runs"] if r["name"] in args.names and r["seed"] < args.seeds]
    done = {(r["name"], r["seed"]) for r in results}
    jobs = [(DEFAULT_ALGO, seed, args.steps, args.every, HELD_OUT, str(args.out),
             {"object": spec, "task": args.task}, name)
            for seed in range(args.seeds) for name, spec in args.names.items() if (name, seed) not in done]
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for result in pool.imap_unordered(run_one, jobs):
            results.append(result)
            (args.out / "objects.json").write_text(json.dumps({"task": args.task, "runs": results, "limits": limit},
                                                              indent=1))
    return results


def main(argv: list[str] | None = None) -> int:
    parser, args = parse(argv)
    names = args.names
    if args.views_only:
        print(f"objects: views of {len(names)} objects in {views(list(names.values()), args.views_only)}")
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    store = args.out / "objects.json"
    started = time.time()
    if args.replot or args.reevaluate:
        flag = "--replot" if args.replot else "--reevaluate"
        if not store.is_file():
            parser.error(f"{flag}: {store} does not exist; run without {flag} first")
        saved = json.loads(store.read_text())
        if saved.get("task", args.task) != args.task:
            parser.error(f"{flag}: {store} holds runs of the {saved['task']} task; give --task {saved['task']}")
        limit = {name: limits(spec, args.task) for name, spec in names.items()}   # measured again: the code as it is
        saved["limits"] = {**saved.get("limits", {}), **limit}
        store.write_text(json.dumps(saved, indent=1))
        results = rerun(args, parser, saved) if args.reevaluate else saved["runs"]
    else:
        kept = json.loads(store.read_text()) if args.resume and store.is_file() else {"runs": [], "limits": {}}
        limit = {name: limits(spec, args.task) for name, spec in names.items()}     # seconds each: the code as it is
        results = train_all(args, limit, kept)
    by_object = {name: sorted((r for r in results if r["name"] == name), key=lambda r: r["seed"]) for name in names}
    by_object = {name: runs for name, runs in by_object.items() if runs}
    for name, runs in by_object.items():
        print(line(name, runs, limit[name]), flush=True)
    (args.out / "objects.md").write_text(table(by_object, limit))
    views([names[n] for n in by_object], args.out / "views.png")
    all_met = [name for name, runs in by_object.items() if all(met(r) for r in runs)]
    agree = [name for name in by_object if bool(limit[name].get("check_passes")) == (name in all_met)]
    worst = max(max(r["train_rolls"]["max_error_deg"], r["points"][-1]["max_error_deg"])
                for runs in by_object.values() for r in runs)
    counts = sorted({len(runs) for runs in by_object.values()})     # the runs held, not --seeds (--reevaluate)
    seeds = str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
    print(f"objects ({len(by_object)} objects x {seeds} seeds, {args.steps} env steps, default recipe, task "
          f"{args.task}): every target on every seed for {len(all_met)}/{len(by_object)} ({', '.join(all_met) or 'none'}); "
          f"worst max {worst:.2f} deg; the check's verdict matched the runs for {len(agree)}/{len(by_object)}; "
          f"{time.time() - started:.0f} s; table {args.out / 'objects.md'}, views {args.out / 'views.png'}", flush=True)
    return 0 if len(all_met) == len(by_object) else 1


if __name__ == "__main__":
    sys.exit(main())
