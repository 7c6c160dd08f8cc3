"""Many actors against one learner: N synthetic actors, each its own process, replaying at a
fixed rate the transitions and new ACCHs recorded from a real run (no rendering), against one
router and the real learner with the default algorithm.

    python bench/scale.py [--actors 1,2,4,8,16,32] [--rate 300] [--seconds 10] [--secrets]

The recording: ``--record-steps`` env steps of the in-process system (real MuJoCo renders, the
actor's own loop, the default learner), cached in ``runs/scale/recording.npz``. The learner is
resumed from a checkpoint holding the states the recording made in its first 80 %; the actors
refer to those by id and send every later state as a new ACCH, as actors do (the learner adds it
or matches it). Each actor flushes a batch every 50 ms (``--rate`` / 20 transitions), acts with
the Q version its replica holds, and counts the Q-table and codebook bytes it receives.

One line per N: offered and applied transitions/s (applied = offered when the learner keeps
up; the line checks that every transition sent was applied in the end), policy lag p50/p99
(the learner's: its version when applying minus the version acted with), Q broadcast latency
p50/p99 (the learner's stamp to an actor's arrival; p99 also without the first 2 s, when all
actors start at once and the codebook grows in a burst), bytes/s to each actor, the router's and
the learner's and all actors' CPU (cores) and how busy the machine was, and, where a target
(applied = offered, lag p50 <= 2, settled p99 latency <= 50 ms) is missed, which process was the
bottleneck. ``--secrets``: every batch signed by its actor's own key and checked by the learner
(``protocol/signing.py``, as ``acch-servo train`` runs by default); the line adds the share of
the learner's ingest time spent checking signatures (``verify_seconds`` over it and
``apply_seconds``: how much the checks lower the rate a saturated learner could ingest).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import services  # noqa: E402,F401  (first: one BLAS thread, as in every service process)
import numpy as np  # noqa: E402

from protocol import keys  # noqa: E402
from protocol.messages import LearnerStatus, QTableSnapshot, TransitionBatch, decode, encode  # noqa: E402
from services import processes  # noqa: E402

RECORDING = Path("runs/scale/recording.npz")
FLUSH_S = 0.05
SETTLE_S = 2.0   # latency is quoted also without the first seconds, when every actor starts at once
PRELOAD = 0.8


# -- the recording ----------------------------------------------------------------------------
def record(steps: int, path: Path) -> None:
    """A real run in process: the actor's loop (MuJoCo renders), the default learner; each
    transition with the learner's state ids, and the codebook with each state's first row."""
    from services.in_process import connect
    from services.learner.core import LearnerSettings, TabularLearner
    from services.sim_actor.actor import Actor
    from services.sim_actor.config import ActorConfig

    learner = TabularLearner(LearnerSettings())
    actor = Actor(ActorConfig(), "scale-recording")
    connect(learner, actor)
    publish, rows = actor.publish, []

    def recording_publish(payload: bytes) -> None:
        batch = decode(payload)
        publish(payload)
        resolve = lambda refs: [r if r >= 0 else learner.codebook.classify(batch.new_acchs[-r - 1])[0]  # noqa: E731
                                for r in refs.tolist()]
        for s, a, r, s2, done, cut in zip(resolve(batch.state), batch.action.tolist(), batch.reward.tolist(),
                                          resolve(batch.next_state), batch.terminated.tolist(),
                                          batch.truncated.tolist()):
            rows.append((s, a, r, s2, done, cut))
    actor.publish = recording_publish
    episode, rng = 0, np.random.default_rng(0)
    while len(rows) < steps:
        actor.episode(episode, float(rng.integers(360)), lambda: None)
        episode += 1
    cols = list(zip(*rows))
    state = np.array(cols[0], np.int32)
    first_row = np.full(learner.n_states, len(rows), np.int64)
    for i, (s, s2) in enumerate(zip(state.tolist(), cols[3])):
        first_row[s], first_row[s2] = min(first_row[s], i), min(first_row[s2], i)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, state=state, action=np.array(cols[1], np.int8), reward=np.array(cols[2], np.float32),
             next_state=np.array(cols[3], np.int32), terminated=np.array(cols[4], bool),
             truncated=np.array(cols[5], bool), acchs=learner.codebook.acchs.copy(), first_row=first_row,
             palette=actor.env.view_digest, step_cost=actor.env.rewards.step_cost)
    actor.env.close()


def preload_checkpoint(recording, out: Path) -> int:
    """A learner checkpoint holding the states the recording made in its first 80 %."""
    from services.learner import checkpoint
    from services.learner.core import LearnerSettings, TabularLearner

    late = recording["first_row"] >= PRELOAD * len(recording["state"])
    preloaded = int(np.argmax(late)) if late.any() else len(late)   # ids < this all came early
    learner = TabularLearner(LearnerSettings())
    arrays, meta = learner.state_dict()
    arrays.update(codebook=recording["acchs"][:preloaded], q=np.zeros((preloaded, 5)),
                  visits=np.zeros((preloaded, 5), np.int64))
    meta.update(run_id="scale", version=0, saved_at=time.time(), config={})
    out.mkdir(parents=True, exist_ok=True)
    checkpoint.save(out / checkpoint.CHECKPOINT_NAME, arrays, meta)
    return preloaded


# -- one synthetic actor (a process of its own) -----------------------------------------------
def synthetic_actor(endpoint: str, run: str, actor_id: str, offset: int, rate: float, seconds: float,
                    known: int, recording_path: Path, secrets_dir: str = "-") -> None:
    import zenoh

    from protocol.signing import Signer
    from services import secrets
    signer = None if secrets_dir == "-" else Signer.load(Path(secrets_dir) / f"actor.{actor_id}.key")

    rec = dict(np.load(recording_path))
    n_rows, per_batch = len(rec["state"]), max(1, int(round(rate * FLUSH_S)))
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if signer is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(secrets.credentials(secrets_dir, signer.name)))
    version, received, latencies, going = [0], [0], [], [0.0]

    def on_q(sample):
        payload = sample.payload.to_bytes()
        received[0] += len(payload)
        message = decode(payload, QTableSnapshot)
        if going[0]:
            latencies.append((time.time() - going[0], time.time() - message.wall_time))
        version[0] = max(version[0], message.version)

    def on_codebook(sample):
        received[0] += len(sample.payload.to_bytes())

    with zenoh.open(conf) as session:
        subs = [session.declare_subscriber(keys.qtable(run), on_q),
                session.declare_subscriber(keys.codebook(run), on_codebook)]
        pub = session.declare_publisher(keys.transitions(run, actor_id),
                                        congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        print("ready", flush=True)
        sys.stdin.readline()                    # "go"
        going[0], received[0] = time.time(), 0
        seq, row, sent = 0, offset % n_rows, 0
        start = time.perf_counter()
        next_flush = start
        while time.perf_counter() - start < seconds:
            index = (row + np.arange(per_batch)) % n_rows
            row = (row + per_batch) % n_rows
            acchs, refs = [], {}

            def ref(state: int) -> int:
                if state < known:
                    return state
                if state not in refs:
                    acchs.append(rec["acchs"][state])
                    refs[state] = -len(acchs)
                return refs[state]
            state = np.array([ref(s) for s in rec["state"][index].tolist()], np.int32)
            next_state = np.array([ref(s) for s in rec["next_state"][index].tolist()], np.int32)
            payload = encode(TransitionBatch(
                run_id=run, actor_id=actor_id, incarnation="scale", palette=str(rec["palette"]),
                step_cost=float(rec["step_cost"]), first_seq=seq,
                episode_id=np.zeros(per_batch, np.int64), step=np.arange(per_batch, dtype=np.int32),
                state=state, action=rec["action"][index], reward=rec["reward"][index], next_state=next_state,
                terminated=rec["terminated"][index], truncated=rec["truncated"][index],
                policy_version=np.full(per_batch, version[0], np.int64),
                new_acchs=np.array(acchs, np.float32).reshape(len(acchs), rec["acchs"].shape[1])))
            pub.put(payload, attachment=signer.attachment(keys.transitions(run, actor_id), payload) if signer else None)
            seq += per_batch
            sent += per_batch
            next_flush += FLUSH_S
            time.sleep(max(0.0, next_flush - time.perf_counter()))
        elapsed = time.perf_counter() - start
        for sub in subs:
            sub.undeclare()
        pub.undeclare()
    print(json.dumps({"sent": sent, "elapsed": elapsed, "bytes": received[0],
                      "latencies_ms": [[t, 1e3 * lag] for t, lag in latencies]}), flush=True)


# -- the bench --------------------------------------------------------------------------------
def machine_busy() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine so far, from /proc/stat."""
    fields = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = fields[3] + fields[4]
    return (sum(fields) - idle) / os.sysconf("SC_CLK_TCK"), sum(fields) / os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measure(n_actors: int, rate: float, seconds: float, tmp: Path, signed: bool = False) -> dict:
    recording = dict(np.load(RECORDING))
    known = preload_checkpoint(recording, tmp / f"learner-{n_actors}")
    endpoint = f"tcp/127.0.0.1:{processes.free_port()}"
    run = f"scale-{n_actors}"
    statuses: list[LearnerStatus] = []
    secrets_dir, login, secured = "-", None, []
    if signed:       # as train runs: logins at the router, every batch signed, the learner checks each
        from services import secrets
        secrets_dir = str(secrets.make(tmp / f"secrets-{n_actors}", run, [f"s{k}" for k in range(n_actors)]))
        login, secured = secrets.credentials(secrets_dir, secrets.VIEWER), ["--secrets", secrets_dir]
    with processes.running(["router", "-l", endpoint, *secured], tmp / f"router-{n_actors}.log") as router, \
            processes.running(["learner", "--out", tmp / f"learner-{n_actors}", "--resume", "-e", endpoint,
                               "--run-id", run, *secured], tmp / f"learner-{n_actors}.log") as learner:
        processes.wait_for(lambda: processes.port_open(endpoint), 15, message="the router")
        session = processes.zenoh_client(endpoint, login=login)
        sub = session.declare_subscriber(keys.learner_status(run), lambda s: statuses.append(
            decode(s.payload.to_bytes(), LearnerStatus)))
        try:
            processes.wait_for(lambda: statuses, 60, message="the learner's first status")
        except TimeoutError:
            raise SystemExit(f"scale: {n_actors} actors: the learner sent no status within 60 s; see "
                             f"{tmp / f'learner-{n_actors}.log'}") from None
        n_rows = len(recording["state"])
        actors = [subprocess.Popen([sys.executable, __file__, "actor", endpoint, run, f"s{k}",
                                    str(k * n_rows // n_actors), str(rate), str(seconds), str(known), secrets_dir],
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                  for k in range(n_actors)]
        try:
            for proc in actors:
                assert proc.stdout.readline().strip() == "ready"
            before = statuses[-1]
            cpu0 = (cpu_seconds(router.pid), cpu_seconds(learner.pid), time.perf_counter(),
                    sum(cpu_seconds(p.pid) for p in actors), machine_busy())
            for proc in actors:
                proc.stdin.write("go\n")
                proc.stdin.flush()
            go = time.time()
            reports = [json.loads(proc.stdout.readline()) for proc in actors]
            cpu1 = (cpu_seconds(router.pid), cpu_seconds(learner.pid), time.perf_counter(),
                    sum(cpu_seconds(p.pid) for p in actors), machine_busy())
            window = [st for st in statuses if go + 1.0 <= st.wall_time <= go + seconds]
            sent = sum(r["sent"] for r in reports)
            try:
                processes.wait_for(lambda: statuses[-1].transitions_applied - before.transitions_applied >= sent,
                                   120, interval=0.05, message="every transition applied")
            except TimeoutError:
                pass      # the line says so ("NOT all applied") and names what could not keep up
            after = statuses[-1]
        finally:
            for proc in actors:
                proc.wait(30)
            sub.undeclare()
            session.close()
    wall = cpu1[2] - cpu0[2]
    samples = np.concatenate([np.array(r["latencies_ms"]).reshape(-1, 2) for r in reports])
    lat, settled = samples[:, 1], samples[samples[:, 0] >= SETTLE_S, 1]
    offered = sent / np.mean([r["elapsed"] for r in reports])
    # the learner's rate inside the window, from its own statuses (stamped when sent)
    applied_during = ((window[-1].transitions_applied - window[0].transitions_applied)
                      / (window[-1].wall_time - window[0].wall_time)) if len(window) >= 2 else float("nan")
    result = {"actors": n_actors, "offered": offered, "applied": applied_during,
              "all_applied": after.transitions_applied - before.transitions_applied == sent,
              "rejected": sum(after.rejected.values()) - sum(before.rejected.values()),
              "lag_p50": after.policy_lag.get("p50", float("nan")), "lag_p99": after.policy_lag.get("p99", float("nan")),
              "latency_p50": float(np.percentile(lat, 50)), "latency_p99": float(np.percentile(lat, 99)),
              "settled_p99": float(np.percentile(settled, 99)) if len(settled) else float("nan"),
              "bytes_per_actor": float(np.mean([r["bytes"] / r["elapsed"] for r in reports])),
              "router_cpu": (cpu1[0] - cpu0[0]) / wall, "learner_cpu": (cpu1[1] - cpu0[1]) / wall,
              "actors_cpu": (cpu1[3] - cpu0[3]) / wall,
              "machine_busy": (cpu1[4][0] - cpu0[4][0]) / max(1e-9, cpu1[4][1] - cpu0[4][1]),
              "verify_share": (after.verify_seconds - before.verify_seconds) / max(1e-12, (
                  after.verify_seconds - before.verify_seconds + after.apply_seconds - before.apply_seconds))}
    short = []
    if not result["all_applied"]:
        short.append(f"{after.transitions_applied - before.transitions_applied:,} of {sent:,} sent applied 120 s "
                     "after the window")
    if applied_during < 0.95 * offered:
        short.append("applied < offered")
    if result["settled_p99"] > 50:
        short.append("Q latency p99 > 50 ms")
    if result["lag_p50"] > 2:
        short.append("policy lag p50 > 2")
    result["bottleneck"] = "" if not short else f"{', '.join(short)}: " + (
        "the learner (a core of its own)" if result["learner_cpu"] > 0.85 else
        "the router (a core of its own)" if result["router_cpu"] > 0.85 else
        f"the machine, {result['machine_busy']:.0%} busy: the actors' own processes take "
        f"{result['actors_cpu']:.2f} of its 2 cores")
    return result


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "actor":
        endpoint, run, actor_id, offset, rate, seconds, known, secrets_dir = sys.argv[2:10]
        synthetic_actor(endpoint, run, actor_id, int(offset), float(rate), float(seconds), int(known), RECORDING,
                        secrets_dir)
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--actors", default="1,2,4,8,16,32", help="actor counts, comma-separated")
    parser.add_argument("--rate", type=float, default=300.0, help="transitions/s each actor offers")
    parser.add_argument("--seconds", type=float, default=10.0, help="measuring window per actor count")
    parser.add_argument("--record-steps", type=int, default=3000, help="env steps of the recording")
    parser.add_argument("--secrets", action="store_true",
                        help="every batch signed and checked (as train runs); adds the share of ingest time the checks take")
    args = parser.parse_args()
    if not RECORDING.is_file():
        print(f"scale: recording {args.record_steps} env steps of a real run into {RECORDING}", flush=True)
        record(args.record_steps, RECORDING)
    with tempfile.TemporaryDirectory() as tmp_name:
        for n in (int(x) for x in args.actors.split(",")):
            r = measure(n, args.rate, args.seconds, Path(tmp_name), args.secrets)
            print(f"scale: {r['actors']:2d} actors x {args.rate:.0f} steps/s: offered {r['offered']:7,.0f}/s, "
                  f"applied {r['applied']:7,.0f}/s{'' if r['all_applied'] else ' (NOT all applied)'}"
                  f"{'' if not r['rejected'] else ', ' + str(r['rejected']) + ' rejected'}; "
                  f"policy lag p50 {r['lag_p50']:.0f} p99 {r['lag_p99']:.0f} versions; "
                  f"Q latency p50 {r['latency_p50']:.1f} p99 {r['latency_p99']:.1f} ms "
                  f"(p99 {r['settled_p99']:.1f} after the first {SETTLE_S:g} s); "
                  f"{r['bytes_per_actor'] / 1e3:,.1f} kB/s to each actor; CPU router {r['router_cpu']:.2f} "
                  f"learner {r['learner_cpu']:.2f} ({1e6 * r['learner_cpu'] / max(1.0, r['applied']):.1f} ms per "
                  f"1,000 transitions applied) actors {r['actors_cpu']:.2f} cores, machine "
                  f"{r['machine_busy']:.0%} busy"
                  + (f"; signatures checked: {r['verify_share']:.1%} of the learner's ingest time" if args.secrets else "")
                  + (f"; bottleneck: {r['bottleneck']}" if r["bottleneck"] else ""), flush=True)


if __name__ == "__main__":
    main()
