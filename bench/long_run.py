"""A long training run: does every service's memory stay flat?

    python bench/long_run.py [--minutes 60] [--out runs/long]

Runs ``acch-servo train --minutes M --no-stop-on-convergence`` (the default recipe, 2 actors)
and reads each service's resident memory (VmRSS, from /proc) every ``--every`` seconds. One
line: for each service its RSS after the first tenth of the run and at its end, and the peak;
the growth of the run folder's logs (status.jsonl, episodes.jsonl) per hour; the episodes and
transitions of the run. Writes OUT/memory.json (every sample) and OUT/memory.png.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services import processes  # noqa: E402
from services.monitor.jsonl import DEFAULT_KEEP, DEFAULT_MAX_MB, read_lines  # noqa: E402

SERVICES = ("router", "learner", "monitor", "actor")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--every", type=float, default=10.0, help="seconds between samples")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "long")
    parser.add_argument("--port", type=int, default=7471)
    args = parser.parse_args()
    if not args.minutes > 0 or not args.every > 0:
        parser.error("--minutes and --every must be > 0")
    run = args.out / "run"
    if (run / "checkpoint.msgpack").exists():
        parser.error(f"{run} holds a run already; give another --out")
    args.out.mkdir(parents=True, exist_ok=True)
    train = subprocess.Popen([sys.executable, "-m", "services.cli", "train", "--minutes", str(args.minutes),
                              "--no-stop-on-convergence", "--no-eval", "--out", str(run), "--run-id", "long",
                              "-l", f"tcp/127.0.0.1:{args.port}"], cwd=ROOT,
                             stdout=open(args.out / "train.log", "w"), stderr=subprocess.STDOUT)
    samples, started = [], time.time()
    while train.poll() is None:
        roles = processes.children_by_role(train.pid)
        sample = {"t": time.time() - started}
        for role, pids in roles.items():
            values = [v for v in (processes.rss_mb(p) for p in pids) if v is not None]
            if values:
                sample[role] = max(values)
        logs = {name: sum(p.stat().st_size for p in run.glob(name + "*"))       # with its rotated files
                for name in ("status.jsonl", "episodes.jsonl")}
        sample.update(logs)
        samples.append(sample)
        time.sleep(args.every)
    (args.out / "memory.json").write_text(json.dumps(samples))
    span = samples[-1]["t"] - samples[0]["t"] if len(samples) > 1 else 0.0
    early = [s for s in samples if s["t"] >= 0.1 * span] or samples
    parts = []
    for role in SERVICES:
        values = [s[role] for s in samples if role in s]
        if values:
            first = next((s[role] for s in early if role in s), values[0])
            parts.append(f"{role} {first:.0f} -> {values[-1]:.0f} MB (peak {max(values):.0f})")
    hours = max(span / 3600, 1e-9)
    growth = ", ".join(f"{name} {samples[-1][name] / 1e6 / hours:.1f} MB/h" for name in ("status.jsonl", "episodes.jsonl"))
    episodes = len(read_lines(run / "episodes.jsonl"))
    print(f"long run ({span / 60:.0f} min, {episodes} episodes; train exit {train.returncode}): RSS after the first "
          f"tenth -> at the end: {'; '.join(parts)}; logs grow {growth} (each rotates at {DEFAULT_MAX_MB:g} MB, "
          f"at most {(DEFAULT_KEEP + 1) * DEFAULT_MAX_MB:g} MB kept)", flush=True)
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(7, 3.5))
        for role in SERVICES:
            points = [(s["t"] / 60, s[role]) for s in samples if role in s]
            if points:
                ax.plot(*zip(*points), label=role)
        ax.set_xlabel("minutes")
        ax.set_ylabel("RSS (MB)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.out / "memory.png", dpi=100)
    except Exception as exc:  # noqa: BLE001 - the figure is a courtesy
        print(f"long run: no figure ({exc})", flush=True)


if __name__ == "__main__":
    main()
