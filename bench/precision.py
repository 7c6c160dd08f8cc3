"""The grasp pose at the field's precision: the floor, the precise task's controller and the paper
task's, on the same rolls and placements.

    python bench/precision.py --precise CKPT [--paper CKPT] [--rolls 0:360:1] [--conditions ideal,...]
                              [--seed 1] [--workers 2] [--out runs/precision]

Every episode's object stands anywhere within the arm's room around its place (40 mm for every
built-in object), at a placement drawn from the episode's seed, the same for every row:

* **floor**: a controller that knows the true pose and makes its one last command with the same
  joint noise (0.5 deg on every joint, drawn anew at the command) from straight above;
* **precise**: the precise task's controller (``acch-servo train``'s default): the learned
  approach, centred from the image, then the fine phase at the top (services/env/precise.py);
* **paper** (with ``--paper``): a controller of the paper's task, which aims at the object's place
  wherever it stands.

One line per condition and row (roll mean / p95 / max deg, position p95 / max mm, converged within
1 deg and 5 mm, within 1 deg and 1 cm, mean steps), then a summary line against the targets:
roll mean <= 0.5, p95 <= 1.2, max <= 2.5 (or 1.2x the floor's where the floor lies above),
position p95 and max within 1.3x the floor's, 95% converged within 1 cm and 1 deg (or 0.95x the
floor's share); under a camera or light condition (bench/reality.py's, bench/illumination.py's)
roll mean <= 0.8, p95 <= 1.5, position p95 within 1.5x the floor's. OUT/precision.json.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from services.evaluation import targets  # noqa: E402

IDEAL_TARGETS = {**targets.PRECISE, "position": targets.FLOOR_POSITION}
CONDITION_TARGETS = {**targets.PRECISE_UNDER_CONDITION, "position": targets.CONDITION_POSITION}
FIGURES = ("mean_error_deg", "p95_error_deg", "max_error_deg", "p95_position_mm", "max_position_mm", "mean_steps")
_worker: dict = {}


def conditions() -> dict:
    """Every condition by name: the ideal cell, bench/reality.py's cameras, bench/illumination.py's lights."""
    from illumination import LIGHTS
    from reality import CONDITIONS
    named = {name: {"camera": c} for name, c in CONDITIONS.items() if "placement" not in c}
    named.update({f"light {name}": {"light": light} for name, light in LIGHTS.items() if name != "as trained"})
    return named


def _init(object_spec, noise_deg: float, condition: dict, paths: dict, views: dict) -> None:
    from services.env.acch_servo import AcchServoEnv
    from services.evaluation.policy import GreedyPolicy
    from services.world.camera import CameraSettings

    camera = CameraSettings(**condition.get("camera", {}))
    light = condition.get("light", (1.0, 1.0, 1.0))
    _worker["envs"] = {"floor": AcchServoEnv(object=object_spec, task="precise", joint_noise_deg=noise_deg,
                                             camera=camera, light=light)}
    _worker["policies"] = {}
    for row, path in paths.items():
        policy = GreedyPolicy.load(Path(path))
        _worker["policies"][row] = policy
        _worker["envs"][row] = AcchServoEnv(object=object_spec, task=policy.trained.task, joint_noise_deg=noise_deg,
                                            camera=camera, light=light, **views[row])


def floor_episode(env, roll: float, seed: int) -> dict:
    """The floor (``services.evaluation.grasp.floor_of``) of the episode's cell: the exact goal
    pose over where the object stands, one command with joint noise."""
    from services.evaluation.grasp import floor_of

    env.reset(seed=seed, options={"object_roll_deg": roll})
    return {**floor_of(env, roll, seed), "steps": 1, "outcome": "goal"}


def _episode(job) -> dict:
    from services.evaluation.policy import rollout

    index, roll, seed = job
    envs, out = _worker["envs"], {"index": index}
    out["floor"] = floor_episode(envs["floor"], roll, seed)
    placement = out["floor"]["placement_offset_mm"]
    for row, policy in _worker["policies"].items():
        out[row] = rollout(envs[row], policy, roll, seed, placement_offset_mm=placement)
    return out


def figures(rows: list[dict]) -> dict:
    from services.evaluation.grasp import pose_figures

    errors = np.array([r["error_deg"] for r in rows])
    return {"mean_error_deg": float(errors.mean()), "p95_error_deg": float(np.percentile(errors, 95)),
            "max_error_deg": float(errors.max()), "mean_steps": float(np.mean([r["steps"] for r in rows])),
            "reached_top_rate": float(np.mean([r["outcome"] in ("goal", "crash") for r in rows])),
            **pose_figures(rows)}


def misses(precise: dict, floor: dict, ideal: bool) -> list[str]:
    """The targets the precise controller misses under one condition (see the module docstring)."""
    wanted = IDEAL_TARGETS if ideal else CONDITION_TARGETS
    out = []
    for key in ("mean_error_deg", "p95_error_deg", "max_error_deg"):
        if key in wanted:
            bound = max(wanted[key], 1.2 * floor[key]) if ideal else wanted[key]
            if precise[key] > bound:
                out.append(f"roll {key.split('_')[0]} {precise[key]:.2f} > {bound:.2f} deg")
    for key in (("p95_position_mm", "max_position_mm") if ideal else ("p95_position_mm",)):
        bound = wanted["position"] * floor[key]
        if precise[key] > bound:
            out.append(f"position {key.split('_')[0]} {precise[key]:.2f} > {bound:.2f} mm")
    if ideal:
        share = precise["converged"]["1deg_10mm"]
        bound = min(0.95, 0.95 * floor["converged"]["1deg_10mm"])
        if share < bound:
            out.append(f"converged within 1 cm and 1 deg {share:.1%} < {bound:.1%}")
    if precise["reached_top_rate"] < 1.0:
        out.append(f"{precise['reached_top_rate']:.1%} at the top")
    return out


def line(name: str, label: str, f: dict) -> str:
    c = f["converged"]
    return (f"{name:26s} {label:8s} roll {f['mean_error_deg']:5.2f} / {f['p95_error_deg']:5.2f} / "
            f"{f['max_error_deg']:5.2f} deg, position p95 {f['p95_position_mm']:5.2f} max {f['max_position_mm']:5.2f} mm, "
            f"converged {c['1deg_5mm']:4.0%} (1 deg, 5 mm) {c['1deg_10mm']:4.0%} (1 deg, 1 cm), {f['mean_steps']:5.1f} steps")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--precise", type=Path, required=True, help="a checkpoint of the precise task")
    parser.add_argument("--paper", type=Path, default=None, help="a checkpoint of the paper's task, beside it")
    parser.add_argument("--rolls", default="0:360:1")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--noise-deg", type=float, default=0.5)
    parser.add_argument("--conditions", default="ideal", help="comma-separated names, or 'all' (default ideal)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "precision")
    args = parser.parse_args(argv)
    from services.errors import UsageError
    from services.evaluation.policy import GreedyPolicy
    from services.evaluation.run_eval import (checkpoint_object, checkpoint_view, episode_seeds, parse_rolls)
    from services.env.acch_servo import AcchServoEnv
    from services.learner import CheckpointError

    named = conditions()
    names = list(named) if args.conditions == "all" else [n.strip() for n in args.conditions.split(",")]
    if [n for n in names if n not in named]:
        parser.error(f"unknown conditions {[n for n in names if n not in named]}; known: {', '.join(named)}")
    paths = {"precise": args.precise, **({"paper": args.paper} if args.paper else {})}
    views, objects = {}, {}
    try:
        rolls = parse_rolls(args.rolls)
        for row, path in paths.items():
            policy = GreedyPolicy.load(path)
            if row == "precise" and policy.trained.task != "precise":
                raise UsageError(f"--precise {path} was trained on the paper's task, not the precise one")
            objects[row] = checkpoint_object(policy, path)
            env = AcchServoEnv(object=objects[row], task=policy.trained.task)
            views[row] = checkpoint_view(policy, env.palette.digest, path)
            env.close()
    except (UsageError, CheckpointError) as exc:
        parser.exit(2, f"precision.py: error: {exc}\n")
    jobs = [(i, r, s) for i, (r, s) in enumerate(zip(rolls, episode_seeds(args.seed, len(rolls))))]
    args.out.mkdir(parents=True, exist_ok=True)
    report, started = {"rolls": args.rolls, "seed": args.seed, "conditions": {}}, time.time()
    summary = []
    for name in names:
        ctx = mp.get_context("spawn")
        with ctx.Pool(args.workers, initializer=_init, initargs=(objects["precise"], args.noise_deg, named[name],
                                                               {k: str(v) for k, v in paths.items()}, views)) as pool:
            episodes = sorted(pool.imap_unordered(_episode, jobs, chunksize=4), key=lambda e: e["index"])
        rows = {label: figures([e[label] for e in episodes]) for label in ("floor", *paths)}
        report["conditions"][name] = rows
        for label, f in rows.items():
            print(line(name, label, f), flush=True)
        missed = misses(rows["precise"], rows["floor"], name == "ideal")
        summary.append((name, missed))
        (args.out / "precision.json").write_text(json.dumps(report, indent=1))
    met = [n for n, m in summary if not m]
    print(f"precision ({len(rolls)} rolls, placements within the arm's room, seed {args.seed}): the precise controller "
          f"meets every target under {len(met)}/{len(summary)} conditions"
          + "".join(f"; {n}: {', '.join(m)}" for n, m in summary if m)
          + f"; {time.time() - started:.0f} s; {args.out / 'precision.json'}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
