"""Chaos: the default training run while a random service is killed every 20-60 s.

    python bench/chaos.py [--seed 0] [--out runs/chaos] [--baseline runs/<run>/eval/eval.json]

Runs ``acch-servo train --seed S`` (the README's first command) and, from 20 s in, every U(20, 60)
s (seeded) sends SIGKILL to one of its services, each of actor, learner, router and monitor once
a round in a seeded order; ``train`` restarts each (``services/train.py``). A viewer session counts every row each
actor incarnation published (the last sequence number seen on the wire, resends included).
One line: kills by kind; transitions generated / applied / lost (target 0 lost: what a killed
actor had published is counted as generated, so rows it had not yet got to a learner are lost);
the time from each kill until the run's status shows new transitions applied again (p50 / max);
the final controller's mean / p95 / max grasp error against a run without kills (``--baseline``:
an ``eval.json`` of one, else this script trains one first); each service's peak RSS. Writes
OUT/chaos.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocol import keys  # noqa: E402
from protocol.messages import TransitionBatch, decode  # noqa: E402
from services import processes, secrets  # noqa: E402
from services.learner import checkpoint  # noqa: E402

KINDS = ("actor", "learner", "router", "monitor")


def status_applied(run: Path) -> tuple[int, int]:
    """(status lines, transitions applied in the last) of the run's status.jsonl."""
    try:
        lines = (run / "status.jsonl").read_text().splitlines()
        return len(lines), json.loads(lines[-1])["transitions_applied"] if lines else 0
    except (OSError, ValueError, KeyError, IndexError):
        return 0, 0


def train(run: Path, run_id: str, seed: int, port: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.cli", "train", "--seed", str(seed), "--out", str(run),
                             "--run-id", run_id, "-l", f"tcp/127.0.0.1:{port}"], cwd=ROOT,
                            stdout=open(run.parent / f"{run.name}.log", "w"), stderr=subprocess.STDOUT)


def watch_wire(endpoint: str, run: Path, run_id: str, stop: threading.Event, seen: dict) -> None:
    """Every transition batch on the wire: (actor, incarnation) -> the end of the last row seen."""
    while not stop.is_set() and not (run / "secrets" / "trust.json").is_file():
        time.sleep(0.1)
    login = secrets.credentials(run / "secrets", secrets.VIEWER)
    while not stop.is_set():
        try:
            session = processes.zenoh_client(endpoint, login=login)
            break
        except Exception:  # noqa: BLE001 - the router is not up yet
            time.sleep(0.5)
    else:
        return

    def on_batch(sample):
        batch = decode(sample.payload.to_bytes(), TransitionBatch)
        key = (batch.actor_id, batch.incarnation)
        seen[key] = max(seen.get(key, 0), batch.first_seq + len(batch))
    sub = session.declare_subscriber(keys.all_transitions(run_id), on_batch)
    stop.wait()
    sub.undeclare()
    session.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "chaos")
    parser.add_argument("--baseline", type=Path, default=None, help="eval.json of a run without kills")
    parser.add_argument("--port", type=int, default=7481)
    args = parser.parse_args()
    if args.baseline is not None and not args.baseline.is_file():
        parser.error(f"--baseline {args.baseline} does not exist")
    args.out.mkdir(parents=True, exist_ok=True)
    for name in ("chaos", "baseline"):
        if (args.out / name / checkpoint.CHECKPOINT_NAME).exists():
            parser.error(f"{args.out / name} holds a run already; give another --out")
    started = time.time()
    if args.baseline is None:
        print("chaos: training the run without kills first", flush=True)
        base = train(args.out / "baseline", "chaos-baseline", args.seed, args.port + 1)
        if base.wait() != 0:
            raise SystemExit(f"chaos: the run without kills failed; see {args.out / 'baseline.log'}")
        args.baseline = args.out / "baseline" / "eval" / "eval.json"
    run, run_id = args.out / "chaos", "chaos"
    endpoint = f"tcp/127.0.0.1:{args.port}"
    wire, stop = {}, threading.Event()
    watcher = threading.Thread(target=watch_wire, args=(endpoint, run, run_id, stop, wire), daemon=True)
    proc = train(run, run_id, args.seed, args.port)
    watcher.start()
    rng = np.random.default_rng(args.seed)
    kills, recoveries, peak = [], [], {}
    next_kill = time.time() + 20.0     # and not before the run's first status
    pending = None       # (kill time, status lines then, applied then)
    order: list = []
    while proc.poll() is None:
        time.sleep(0.5)
        roles = processes.children_by_role(proc.pid)
        for role, pids in roles.items():
            peak[role] = max(peak.get(role, 0.0), max((processes.rss_mb(p) or 0.0) for p in pids))
        lines, applied = status_applied(run)
        if pending is not None and lines > pending[1] and applied > pending[2]:
            recoveries.append(time.time() - pending[0])
            pending = None
        if time.time() >= next_kill and pending is None and lines > 0:      # training under way
            if not order:        # every kind once a round, in a seeded order
                order = list(rng.permutation(KINDS))
            kind = str(order.pop(0))
            if roles.get(kind):
                victim = roles[kind][int(rng.integers(len(roles[kind])))]
                try:
                    import os
                    import signal
                    os.kill(victim, signal.SIGKILL)
                    kills.append(kind)
                    pending = (time.time(), lines, applied)
                except ProcessLookupError:
                    pass
            next_kill = time.time() + float(rng.uniform(20.0, 60.0))
    stop.set()
    watcher.join(10)
    if proc.returncode != 0:
        raise SystemExit(f"chaos: train exited {proc.returncode}; see {args.out / 'chaos.log'}")
    _, meta = checkpoint.load(run / checkpoint.CHECKPOINT_NAME)
    applied = int(meta["counters"]["transitions_applied"])
    generated = int(sum(wire.values()))
    final, base = (json.loads(p.read_text()) for p in (run / "eval" / "eval.json", args.baseline))
    by_kind = ", ".join(f"{kinds} {kills.count(kinds)}" for kinds in KINDS)
    rec = np.array(recoveries) if recoveries else np.array([np.nan])
    fig = lambda e: f"{e['mean_error_deg']:.2f} / {e['p95_error_deg']:.2f} / {e['max_error_deg']:.2f}"  # noqa: E731
    line = (f"chaos (seed {args.seed}): {len(kills)} kills ({by_kind}); transitions generated {generated:,}, "
            f"applied {applied:,}, lost {generated - applied:,} (gaps counted {meta['counters']['gaps']}); "
            f"recovered in p50 {np.nanmedian(rec):.1f} s, max {np.nanmax(rec):.1f} s; final controller "
            f"{fig(final)} deg against {fig(base)} without kills; peak RSS "
            + ", ".join(f"{role} {mb:.0f} MB" for role, mb in sorted(peak.items()))
            + f"; {time.time() - started:.0f} s")
    (args.out / "chaos.json").write_text(json.dumps({"kills": kills, "recoveries_s": recoveries, "generated": generated,
                                                     "applied": applied, "peak_rss_mb": peak, "final": final,
                                                     "baseline": base, "line": line}, indent=2))
    print(line, flush=True)


if __name__ == "__main__":
    main()
