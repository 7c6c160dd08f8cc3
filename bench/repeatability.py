"""Every time: the README's first command N times, each run held to every target.

    python bench/repeatability.py [--runs 5] [--first-seed 0] [--out runs/repeatability]
                                  [--workers 2] [--train-arg=--steps=5000 ...] [--reevaluate | --rejudge]

Each run is ``acch-servo train --seed K`` exactly as a user types it (the default recipe,
through the services: router, learner, two actors, monitor, on their own loopback port), which
ends with its evaluation over the 360 rolls; then the same checkpoint on the held-out rolls
(``--rolls 0.5:360:1 --seed 1``) and under three lights (a warm cast, a cool cast, 0.35x; the
360 rolls). Targets: the task's (services/evaluation/targets.py). The precise task (the
default's) on the two roll sets: roll mean <= 0.5 deg, p95 <= 1.2, max <= 2.5, the position's
p95 and max within 1.3x the floor's, 95% within 1 deg and 1 cm; under the lights roll mean <=
0.8 and p95 <= 1.5, the position's p95 within 1.5x the floor's (bench/precision.py's
conditions). The paper's task (``--train-arg=--task=paper``): mean <= 2 deg, p95 <= 5, max <=
10, under the lights a mean of 2.5. Every episode at the top. Prints one line per run and one
summary line (how many runs met every target); writes OUT/repeatability.json and the docs'
table, OUT/repeatability.md. A run that fails is reported with why, and the others go on.
``--reevaluate`` evaluates OUT's checkpoints again with the controller as the code has it now
(every condition; the training and its time as OUT/repeatability.json recorded them);
``--rejudge`` holds OUT's stored evaluations to the targets as the code has them now.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.evaluation import targets  # noqa: E402

LIGHTS = {"warm": "1.1,0.85,0.6", "cool": "0.7,0.9,1.26", "0.35x": "0.35,0.35,0.35"}
FIGURES = ("mean_error_deg", "p95_error_deg", "max_error_deg", "reached_top_rate", "success_rate", "task",
           "p95_position_mm", "max_position_mm", "converged", "floor")     # the last four: the precise task's


def machine() -> str:
    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), platform.processor() or "unknown CPU") \
        if Path("/proc/cpuinfo").is_file() else platform.processor()
    import os
    return f"{os.cpu_count()} cores, {model}"


def train(seed: int, out: Path, extra: list[str]) -> dict:
    """One ``acch-servo train --seed SEED``; its train.json, time and the eval it ended with."""
    from services.processes import free_port
    argv = [sys.executable, "-m", "services.cli", "train", "--seed", str(seed), "--out", str(out),
            "--run-id", f"repeat-{seed}", "-l", f"tcp/127.0.0.1:{free_port()}", *extra]
    started = time.time()
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True)
    (out.parent / f"seed-{seed}.log").write_text(proc.stdout + proc.stderr)
    if proc.returncode != 0:
        said = (proc.stderr.strip() or proc.stdout.strip() or "no output").splitlines()[-1]
        raise RuntimeError(f"train exited with code {proc.returncode}: {said}")
    eval_started = next((line for line in proc.stdout.splitlines() if "train: evaluating" in line), None)
    settings = json.loads((out / "train.json").read_text())
    return {"train_s": time.time() - started, "first_line": proc.stdout.splitlines()[0], "settings": settings,
            "evaluated": eval_started is not None}


def evaluate(checkpoint: Path, out: Path, workers: int, again: bool = False, stored: bool = False) -> dict:
    """Every condition's figures; ``again``: none taken from the train's own evaluation;
    ``stored``: each taken from the evaluation OUT holds (none made)."""
    from services.evaluation.run_eval import evaluate_checkpoint
    conditions = {"360 rolls": {}, "held-out": dict(rolls_spec="0.5:360:1", seed=1)}
    conditions.update({f"light {name}": dict(light=rgb) for name, rgb in LIGHTS.items()})
    figures = {}
    for name, kwargs in conditions.items():
        # where each condition's evaluation is kept: the train's own for the 360 rolls, else evals/NAME
        kept = out / "eval" if name == "360 rolls" else out / "evals" / name.replace(" ", "-")
        done = kept / "eval.json"
        if stored and not done.is_file():
            raise RuntimeError(f"{done} does not exist; run --reevaluate to evaluate again")
        if stored or (name == "360 rolls" and not again and done.is_file()):
            report = json.loads(done.read_text())
        else:
            report = evaluate_checkpoint(checkpoint, out / "evals" / name.replace(" ", "-"), workers=workers,
                                         figures=False, **kwargs)
        figures[name] = {k: report[k] for k in FIGURES if k in report}
        figures[name]["worst_rolls"] = sorted(report["per_roll"], key=lambda r: -r["error_deg"])[:3]
    return figures


def states(checkpoint: Path) -> int:
    from services.learner import load_trained
    return int(len(load_trained(checkpoint).codebook))     # the views stored (a state's rows: its elevation bands)


def verdicts(figures: dict) -> list[str]:
    """What a run missed: its task's targets on the two roll sets, under the lights their own
    (services/evaluation/targets.py)."""
    missed = []
    for name, report in figures.items():
        misses = targets.missed_under_condition(report) if name.startswith("light") else targets.missed(report)
        missed += [f"{name} {m}" for m in misses]
    return missed


def run_line(seed: int, row: dict) -> str:
    if "error" in row:
        return f"seed {seed}: FAILED: {row['error']}"
    parts = [f"{name} {f['mean_error_deg']:.2f}/{f['p95_error_deg']:.2f}/{f['max_error_deg']:.2f}"
             + (f" pos {f['p95_position_mm']:.1f}/{f['max_position_mm']:.1f} mm conv {f['converged']['1deg_10mm']:.0%}"
                if "converged" in f else "")
             + f"{'' if f['reached_top_rate'] == 1 else ' top ' + format(f['reached_top_rate'], '.0%')}"
             for name, f in row["figures"].items()]
    return (f"seed {seed}: train {row['train_s']:.0f} s, {row['states']} states; " + "; ".join(parts) + " (mean/p95/max deg); "
            + ("every target met" if not row["missed"] else "missed: " + ", ".join(row["missed"])))


def table(rows: dict) -> str:
    names = next((list(r["figures"]) for r in rows.values() if "figures" in r), [])
    head = "| seed | train s | " + " | ".join(f"{n} mean / p95 / max" for n in names) + " | every target |"
    lines = [head, "| ---: | ---: | " + " | ".join("---" for _ in names) + " | --- |"]
    for seed, row in rows.items():
        if "error" in row:
            lines.append(f"| {seed} | failed: {row['error']} |" + " |" * (len(names) + 1))
            continue
        cells = [f"{f['mean_error_deg']:.2f} / {f['p95_error_deg']:.2f} / {f['max_error_deg']:.2f}"
                 + (f", position p95 {f['p95_position_mm']:.1f} mm" if "p95_position_mm" in f else "")
                 for f in (row["figures"][n] for n in names)]
        lines.append(f"| {seed} | {row['train_s']:.0f} | " + " | ".join(cells) + " | "
                     + ("yes" if not row["missed"] else "no: " + ", ".join(row["missed"])) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=5, help="runs, seeds FIRST..FIRST+RUNS-1 (default 5)")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "repeatability")
    parser.add_argument("--workers", type=int, default=2, help="evaluation workers (default 2)")
    parser.add_argument("--train-arg", action="append", default=[], metavar="ARG",
                        help="an extra flag for every train (repeatable), e.g. --train-arg=--algo=dyna; "
                             "none: the README's first command")
    parser.add_argument("--reevaluate", action="store_true", help="evaluate OUT's checkpoints again with the "
                        "controller as it is now (no training)")
    parser.add_argument("--rejudge", action="store_true", help="hold OUT's stored evaluations to the targets as "
                        "they are now (no training, no evaluation)")
    args = parser.parse_args(argv)
    if not 1 <= args.runs <= 100:
        parser.error(f"--runs must lie in 1..100, got {args.runs}")
    if args.first_seed < 0:
        parser.error(f"--first-seed must be >= 0, got {args.first_seed}")
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        parser.error(f"--out {args.out} cannot be created: {exc.strerror}")
    seeds = range(args.first_seed, args.first_seed + args.runs)
    kept = {}
    if args.reevaluate and args.rejudge:
        parser.error("give --reevaluate (evaluate again) or --rejudge (judge the stored evaluations), not both")
    if args.reevaluate or args.rejudge:
        store = args.out / "repeatability.json"
        kept = json.loads(store.read_text())["runs"] if store.is_file() else {}
        missing = [s for s in seeds if str(s) not in kept or "error" in kept[str(s)]
                   or not (args.out / f"seed-{s}" / "checkpoint.msgpack").is_file()]
        if missing:
            parser.error(f"--{'reevaluate' if args.reevaluate else 'rejudge'}: {args.out} holds no finished run of seed {', '.join(map(str, missing))} "
                         f"(repeatability.json and seed-K/checkpoint.msgpack); run those without --reevaluate")
    else:
        for seed in seeds:
            if (args.out / f"seed-{seed}" / "checkpoint.msgpack").is_file():
                parser.error(f"{args.out / f'seed-{seed}'} already holds a run; give another --out")

    rows: dict[int, dict] = {}
    started = time.time()
    try:
        for seed in seeds:
            out = args.out / f"seed-{seed}"
            try:
                row = kept[str(seed)] if args.reevaluate or args.rejudge else train(seed, out, args.train_arg)
                row["figures"] = evaluate(out / "checkpoint.msgpack", out, args.workers, again=args.reevaluate,
                                          stored=args.rejudge)
                row["states"] = states(out / "checkpoint.msgpack")
                row["missed"] = verdicts(row["figures"])
            except Exception as exc:  # noqa: BLE001 - a failed run is reported, the others go on
                row = {"error": str(exc).splitlines()[0] if str(exc) else type(exc).__name__}
            rows[seed] = row
            print(run_line(seed, row), flush=True)
            (args.out / "repeatability.json").write_text(json.dumps(
                {"machine": machine(), "train_args": args.train_arg,
                 "runs": {**kept, **{str(k): v for k, v in rows.items()}}}, indent=1, default=str))
    except KeyboardInterrupt:
        print("repeatability: interrupted; the runs that finished:", flush=True)
    (args.out / "repeatability.md").write_text(table(rows))
    done = [r for r in rows.values() if "error" not in r]
    met = sum(not r["missed"] for r in done)
    failed = [s for s, r in rows.items() if "error" in r]
    recipe = done[0]["settings"] if done else {}
    first = (f"algo {recipe['algo']}, {recipe['steps'] or recipe['episodes']} {'env steps' if recipe['steps'] else 'episodes'}"
             f", {recipe['actors']} actors, light {recipe['light_randomize'] or 'fixed'}"
             f", camera {recipe.get('camera_randomize') or 'ideal'}"
             + (f", smoothing {recipe['smoothing_px']:g} px" if recipe.get("smoothing_px") else "")
             + (", tone corrected" if recipe.get("tone_correction") else "")) if done else "-"
    worst = max(((r["figures"][n]["max_error_deg"], n, s) for s, r in rows.items() if "error" not in r
                 for n in r["figures"]), default=None)
    print(f"repeatability ({len(rows)} of {args.runs} runs of acch-servo train{' ' + ' '.join(args.train_arg) if args.train_arg else ''}"
          f" [{first}], {machine()}): {met}/{len(rows)} runs met every target"
          + (f", {len(failed)} failed (seeds {', '.join(map(str, failed))})" if failed else "")
          + (f"; worst max {worst[0]:.2f} deg (seed {worst[2]}, {worst[1]})" if worst else "")
          + (f"; train time median {statistics.median(r['train_s'] for r in done):.0f} s (with its 360-roll eval)"
             if done else "")
          + f"; {time.time() - started:.0f} s in all; table {args.out / 'repeatability.md'}", flush=True)
    return 0 if done and met == len(rows) == args.runs else 1


if __name__ == "__main__":
    sys.exit(main())
