"""Throughput of the actor-learner system on this machine (real processes, loopback).

    python bench/throughput.py [--seconds 20] [--view default|ideal]

Prints one line: env steps/s of the in-process loop (the actor's own code with the learner
called directly, one process) and of 1 and 2 actor processes through a router and a learner,
all with the default recipe's view (a random light and a random real camera each episode,
images smoothed and tone-corrected; ``--view ideal``: the scene's light, the ideal camera);
the evaluation's rolls per second with 1 and 2 workers (a checkpoint of the in-process run);
the learner's ingest capacity (transitions applied per second spent applying them, from the
learner's own counters, for a synthetic publisher of pre-encoded batches); Q broadcast latency
p50/p99 (creation stamp to arrival at a subscriber, during the 1-actor run); policy lag p50/p99
(the learner's own measure during the 2-actor run: for each transition, its version when it
applied it minus the version the actor acted with).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import services  # noqa: E402,F401  (first: one BLAS thread, as in every service process)
import numpy as np  # noqa: E402

from protocol import keys  # noqa: E402
from protocol.messages import (EpisodeSummary, LearnerStatus, QTableSnapshot, TransitionBatch,  # noqa: E402
                               decode, encode)
from services import processes  # noqa: E402

from services.in_process import connect  # noqa: E402

RANDOM = ["--epsilon-start", "1", "--epsilon-end", "1"]


def view_settings(view: str) -> dict:
    """The actor's settings of ``view``: the default recipe's light, camera and view, or none."""
    from services.recipes import DEFAULT_ALGO, RECIPES

    if view == "ideal":
        return {}
    recipe = RECIPES[DEFAULT_ALGO]
    return {"light_randomize": recipe.light_randomize, "camera_randomize": recipe.camera_randomize, **recipe.view()}


def view_flags(view: str) -> list[str]:
    settings = view_settings(view)
    if not settings:
        return []
    return ["--light-randomize", settings["light_randomize"], "--camera-randomize", settings["camera_randomize"],
            "--smoothing-px", f"{settings['smoothing_px']:g}", "--tone-correction",
            "on" if settings["tone_correction"] else "off"]


def in_process_steps_per_s(seconds: float, view: str, checkpoint_path: Path) -> float:
    """The whole system in one process, no zenoh: the actor's episode loop, the learner
    applying each batch as it is flushed, and the actor's replica refreshed from it; its
    table saved to ``checkpoint_path`` for the evaluation's part."""
    from services.learner import checkpoint
    from services.learner.core import LearnerSettings, TabularLearner
    from services.sim_actor.actor import Actor
    from services.sim_actor.config import ActorConfig

    learner = TabularLearner(LearnerSettings())
    actor = Actor(ActorConfig(epsilon_start=1.0, epsilon_end=1.0, **view_settings(view)), "bench")
    connect(learner, actor)
    steps, episode = 0, 0
    actor.episode(0, 0.0, lambda: None)   # warm-up
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        episode += 1
        steps += actor.episode(episode, float(episode % 360), lambda: None).steps
    rate = steps / (time.perf_counter() - t0)
    arrays, meta = learner.state_dict()
    checkpoint.save(checkpoint_path, arrays, {**meta, "version": 1, "saved_at": time.time()})
    actor.env.close()
    return rate


def eval_rolls_per_s(checkpoint_path: Path, workers: int, rolls: int = 36) -> float:
    """Rolls per second of ``acch-servo eval``'s own pool (spawned workers, each its env) over
    ``rolls`` object rolls, after the workers are up (their first roll is not counted)."""
    from services.evaluation.run_eval import checkpoint_view, evaluate, parse_rolls
    from services.evaluation.policy import GreedyPolicy
    from services.env.acch_servo import AcchServoEnv

    policy = GreedyPolicy.load(checkpoint_path)
    env = AcchServoEnv()
    view = checkpoint_view(policy, env.palette.digest, checkpoint_path)
    env.close()
    stamps = []
    evaluate(checkpoint_path, parse_rolls(f"0:{rolls + workers}:1"), workers, 0.5, 0,
             progress=lambda done, total: stamps.append(time.perf_counter()), view=view)
    return (len(stamps) - workers) / (stamps[-1] - stamps[workers - 1])


def zenoh_steps_per_s(n_actors: int, seconds: float, tmp: Path, lags: list, latencies: list,
                      view: str = "default") -> float:
    endpoint = f"tcp/127.0.0.1:{processes.free_port()}"
    run = f"bench-{n_actors}"
    flags = ["-e", endpoint, "--run-id", run]
    with processes.router(endpoint), \
            processes.running(["learner", "--out", tmp / run, *flags], tmp / f"{run}-learner.log"):
        session = processes.zenoh_client(endpoint)
        summaries, version = [], [0]

        def on_q(sample):
            snapshot = decode(sample.payload.to_bytes(), QTableSnapshot)
            latencies.append(time.time() - snapshot.wall_time)
            version[0] = max(version[0], snapshot.version)

        def on_episode(sample):
            summary = decode(sample.payload.to_bytes(), EpisodeSummary)
            summaries.append((time.time(), summary))

        def on_status(sample):
            lag = decode(sample.payload.to_bytes(), LearnerStatus).policy_lag
            if lag:
                lags[:] = [lag["p50"], lag["p99"]]
        subs = [session.declare_subscriber(keys.qtable(run), on_q),
                session.declare_subscriber(keys.all_episodes(run), on_episode),
                session.declare_subscriber(keys.learner_status(run), on_status)]
        actors = [processes.start(["actor", "--actor-index", k, "--actors", n_actors, *RANDOM, *flags,
                                   *view_flags(view)],
                                  tmp / f"{run}-actor{k}.log") for k in range(n_actors)]
        try:
            processes.wait_for(lambda: len({s.actor_id for _, s in summaries}) == n_actors, 60,
                               message="every actor's first episode")
            start = time.time()
            time.sleep(seconds)
            window = [s for t, s in summaries if start <= t <= start + seconds]
        finally:
            for proc in actors:
                processes.stop(proc)
            for sub in subs:
                sub.undeclare()
            session.close()
    return sum(s.steps for s in window) / seconds


def learner_ingest(tmp: Path, n_batches: int = 1500, batch: int = 64) -> float:
    """Transitions/s the learner applies from pre-encoded batches."""
    import zenoh

    rng = np.random.default_rng(0)
    n_states = 200
    protos = rng.random((n_states, 2100)).astype(np.float32) * (rng.random((n_states, 2100)) < 0.2)
    protos /= protos.sum(1, keepdims=True)
    endpoint = f"tcp/127.0.0.1:{processes.free_port()}"
    run = "bench-ingest"

    def make(seq, first):
        if first:   # the first batch brings every state, in order, as a new ACCH
            n = n_states
            ids = -(np.arange(n + 1) % n_states + 1)
            new = protos
        else:
            n = batch
            ids, new = rng.integers(0, n_states, n + 1), np.zeros((0, 2100), np.float32)
        return encode(TransitionBatch(
            run_id=run, actor_id="synthetic", first_seq=seq, episode_id=np.zeros(n, np.int64),
            step=np.arange(n, dtype=np.int32), state=ids[:-1].astype(np.int32),
            action=rng.integers(0, 5, n).astype(np.int8), reward=np.zeros(n, np.float32),
            next_state=ids[1:].astype(np.int32), terminated=np.zeros(n, bool),
            truncated=np.zeros(n, bool), policy_version=np.zeros(n, np.int64), new_acchs=new))
    payloads = [make(0, True)] + [make(n_states + k * batch, False) for k in range(n_batches)]
    total = n_states + n_batches * batch
    status = [None]
    with processes.router(endpoint), \
            processes.running(["learner", "--out", tmp / run, "-e", endpoint, "--run-id", run],
                              tmp / "ingest-learner.log"):
        session = processes.zenoh_client(endpoint)
        subs = [session.declare_subscriber(keys.learner_status(run), lambda s: status.__setitem__(
            0, decode(s.payload.to_bytes(), LearnerStatus)))]
        processes.wait_for(lambda: status[0] is not None, 30, message="learner status")
        pub = session.declare_publisher(keys.transitions(run, "synthetic"),
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(payloads[0])
        processes.wait_for(lambda: status[0].transitions_applied >= n_states, 30, message="first batch")
        before = status[0]
        for payload in payloads[1:]:
            pub.put(payload)
        processes.wait_for(lambda: status[0].transitions_applied >= total, 120, interval=0.01,
                           message="all transitions applied")
        after = status[0]
        for sub in subs:
            sub.undeclare()
        session.close()
    # the learner's own clock: seconds it spent applying these batches
    return (after.transitions_applied - before.transitions_applied) / (after.apply_seconds - before.apply_seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="measuring window per actor count")
    parser.add_argument("--view", choices=("default", "ideal"), default="default",
                        help="the default recipe's light, camera and view (default), or the ideal camera's")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        local = in_process_steps_per_s(args.seconds, args.view, tmp / "checkpoint.msgpack")
        eval_one, eval_two = (eval_rolls_per_s(tmp / "checkpoint.msgpack", workers) for workers in (1, 2))
        lags: list[float] = []
        latencies: list[float] = []
        one = zenoh_steps_per_s(1, args.seconds, tmp, [], latencies, args.view)
        two = zenoh_steps_per_s(2, args.seconds, tmp, lags, [], args.view)
        ingest = learner_ingest(tmp)
    lat = np.array(latencies) * 1e3
    print(f"throughput ({args.view} view, 2 cores): in-process {local:.0f} steps/s; zenoh 1 actor {one:.0f} steps/s "
          f"({one / local:.0%} of in-process), 2 actors {two:.0f} steps/s ({two / one:.2f}x one, "
          f"{two / local:.2f}x in-process); eval {eval_one:.1f} rolls/s with 1 worker, {eval_two:.1f} with 2 "
          f"({eval_two / eval_one:.2f}x); "
          f"learner ingest {ingest:,.0f} transitions/s; Q broadcast latency p50 {np.percentile(lat, 50):.2f} ms "
          f"p99 {np.percentile(lat, 99):.2f} ms; policy lag p50 {lags[0] if lags else float('nan'):.0f} "
          f"p99 {lags[1] if lags else float('nan'):.0f} versions")


if __name__ == "__main__":
    main()
