"""Malformed messages on every key the services subscribe to, through a real router.

10,000 per key (plus one oversized): random bytes, cut msgpack, wrong schema version, wrong
kind, wrong types, wrong shapes, NaN and infinite values, ids and values out of range, an
unknown run. The services stay up, count every rejection by reason in their published
counters, and the learner's Q-table ends identical to a replay of the same stream without
the garbage.
"""

import math
import time
from collections import Counter

import msgpack
import numpy as np
import pytest

from conftest import router, service, wait_for, zenoh_client
from protocol import keys
from protocol.messages import (MAX_MESSAGE_BYTES, ProtocolError, CodebookUpdate, EpisodeSummary, LearnerStatus, MonitorStatus,
                               QTableSnapshot, decode, encode)
from services.learner import checkpoint
from services.learner.core import LearnerSettings, TabularLearner
from test_actor_learner import recorded_stream

PER_KEY = 10_000
RUN = "t-fuzz"


def stream_for_run(n_batches: int) -> list[bytes]:
    out = []
    for payload in recorded_stream(n_batches):
        raw = msgpack.unpackb(payload)
        raw["run_id"] = RUN
        out.append(msgpack.packb(raw, use_bin_type=True))
    return out


def templates(stream_payload: bytes) -> dict[str, dict]:
    """A valid message of each kind (as a raw msgpack map), the base of every mutant."""
    q = np.zeros((3, 5), np.float32)
    acchs = np.full((3, 2100), 1 / 2100, np.float32)
    valid = {
        "transitions": msgpack.unpackb(stream_payload),
        "episodes": EpisodeSummary(run_id=RUN, actor_id="a", episode_id=0, object_roll_deg=10, final_roll_deg=10,
                                   roll_error_deg=1, roll_error_360_deg=1, outcome="goal", steps=20,
                                   episode_return=1, policy_version=1, epsilon=0.1, transitions_sent=20,
                                   env_steps_per_s=100, wall_time=time.time()),
        "qtable": QTableSnapshot(run_id=RUN, learner_incarnation="x", version=1, n_states=3,
                                 rows=np.arange(3, dtype=np.int32), q=q, wall_time=time.time()),
        "codebook": CodebookUpdate(run_id=RUN, learner_incarnation="x", first_id=0, acchs=acchs, total=3,
                                   metric="cross_l1_rot", threshold=0.4, budget=8192),
        "learner_status": LearnerStatus(run_id=RUN, algo="q", version=1, n_states=3, transitions_applied=1,
                                        updates_per_s=1, applied_per_actor={}, gaps=0, duplicates=0, rejected={},
                                        wall_time=time.time()),
    }
    return {k: (v if isinstance(v, dict) else v.model_dump(by_alias=True)) for k, v in valid.items()}


def _array(value: np.ndarray) -> dict:
    return {"dtype": value.dtype.str, "shape": list(value.shape), "data": value.tobytes()}


def _bad_values(kind: str, t: dict, i: int) -> tuple[dict, dict]:
    """(non-finite mutant, out-of-range mutant) of one template."""
    if kind == "transitions":
        reward = np.frombuffer(t["reward"]["data"], "<f4").copy()
        reward[i % len(reward)] = [np.nan, np.inf, -np.inf][i % 3]
        column = ("action", "<i1", 7) if i % 2 else ("state", "<i4", 10 ** 6)   # bad action, unknown state
        values = np.frombuffer(t[column[0]]["data"], column[1]).copy()
        values[i % len(values)] = column[2]
        return {**t, "reward": _array(reward)}, {**t, column[0]: _array(values), "actor_id": f"x{i % 7}"}
    if kind == "episodes":
        return {**t, "episode_return": math.nan}, {**t, "roll_error_deg": 500.0}
    if kind == "qtable":
        return {**t, "q": _array(np.full((3, 5), np.inf, np.float32))}, {**t, "version": -1}
    if kind == "codebook":
        acchs = np.full((3, 2100), np.nan, np.float32)
        return {**t, "acchs": _array(acchs)}, {**t, "first_id": -3}
    return {**t, "updates_per_s": math.inf}, {**t, "gaps": -1}


def mutants(kind: str, t: dict, n: int, rng: np.random.Generator):
    """n malformed payloads built from template t, cycling through every kind of damage."""
    good = msgpack.packb(t, use_bin_type=True)
    array_fields = [k for k, v in t.items() if isinstance(v, dict) and set(v) == {"dtype", "shape", "data"}]
    plain = [k for k in t if k not in ("schema", "kind", "run_id")]
    for i in range(n):
        damage = i % 9
        if damage == 0:
            yield bytes(rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8))
            continue
        if damage == 1:
            yield good[: int(rng.integers(1, len(good) - 1))]
            continue
        if damage == 2:
            m = {**t, "schema": [3, 0, None][i % 3]}
        elif damage == 3:
            m = {**t, "kind": ["nope", "transitions" if kind != "transitions" else "qtable", 7][i % 3]}
        elif damage == 4:
            m = {**t, plain[i % len(plain)]: [[1, "x"], {"a": {}}, b"\x00"][i % 3]}
        elif damage == 5 and array_fields:
            f = array_fields[i % len(array_fields)]
            shape = list(t[f]["shape"])
            m = {**t, f: {**t[f], "shape": [shape[0] + 1, *shape[1:]] if shape else [3]}}
        elif damage == 5:
            m = {**t, "surprise": i}                       # an unknown field
        elif damage == 6:
            m = _bad_values(kind, t, i)[0]
        elif damage == 7:
            m = _bad_values(kind, t, i)[1]
        else:
            m = {**t, "run_id": f"someone-else-{i % 5}"}
        yield msgpack.packb(m, use_bin_type=True)


def publish_garbage(session, key: str, payloads, oversized: bool = True) -> int:
    import zenoh
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                    reliability=zenoh.Reliability.RELIABLE)
    n = 0
    for payload in payloads:
        pub.put(payload)
        n += 1
    if oversized:
        pub.put(b"\x00" * (MAX_MESSAGE_BYTES + 1))      # one oversized payload
        n += 1
    pub.undeclare()
    return n


@pytest.mark.timeout(600)
def test_garbage_on_every_key_changes_nothing(tmp_path, endpoint):
    stream = stream_for_run(12)
    local = TabularLearner(LearnerSettings(algo="q", seed=3))
    for payload in stream:
        local.apply(decode(payload))
    tmpl = templates(stream[0])
    rng = np.random.default_rng(0)
    flags = ["-e", endpoint, "--run-id", RUN]
    out = tmp_path / "learner"
    with router(endpoint, tmp_path), \
            service("learner", "--out", out, "--algo", "q", "--seed", 3, *flags, log_path=tmp_path / "l.log") as learner, \
            service("monitor", *flags, log_path=tmp_path / "m.log") as monitor:
        session = zenoh_client(endpoint)
        statuses: dict[str, object] = {}

        def keep(name, cls):   # our own garbage reaches this subscriber too: keep the valid ones
            def callback(sample):
                try:
                    statuses[name] = decode(sample.payload.to_bytes(), cls, run_id=RUN)
                except ProtocolError:
                    pass
            return callback
        subs = [session.declare_subscriber(keys.learner_status(RUN), keep("learner", LearnerStatus)),
                session.declare_subscriber(keys.monitor_status(RUN), keep("monitor", MonitorStatus))]
        try:
            wait_for(lambda: "learner" in statuses and "monitor" in statuses, 30, message="services up")
            import zenoh
            block = dict(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
            pub = session.declare_publisher(keys.transitions(RUN, "a"), **block)
            targets = {"transitions": keys.transitions(RUN, "x"), "episodes": keys.episodes(RUN, "x"),
                       "qtable": keys.qtable(RUN), "learner_status": keys.learner_status(RUN)}
            garbage = {kind: session.declare_publisher(key, **block) for kind, key in targets.items()}
            sent = Counter()
            # the real stream, each batch followed by a share of the garbage on every key
            for payload, chunk in zip(stream, np.array_split(np.arange(PER_KEY), len(stream))):
                pub.put(payload)
                for kind, publisher in garbage.items():
                    for bad in mutants(kind, tmpl[kind], len(chunk), rng):
                        publisher.put(bad)
                        sent[kind] += 1
            for kind, publisher in garbage.items():
                publisher.put(b"\x00" * (MAX_MESSAGE_BYTES + 1))      # one oversized payload each
                sent[kind] += 1
                publisher.undeclare()
            total = sum(len(decode(p)) for p in stream)
            wait_for(lambda: statuses["learner"].transitions_applied == total
                     and sum(statuses["learner"].rejected.values()) >= sent["transitions"], 120,
                     message=f"stream applied and garbage counted ({statuses['learner']}, sent {sent})")
            to_monitor = sent["episodes"] + sent["qtable"] + sent["learner_status"]
            wait_for(lambda: sum(statuses["monitor"].rejected.values()) >= to_monitor, 120,
                     message="monitor counted the garbage")
            learner_rejected, monitor_rejected = statuses["learner"].rejected, statuses["monitor"].rejected
            pub.undeclare()
        finally:
            for sub in subs:
                sub.undeclare()
            session.close()
        assert learner.poll() is None and monitor.poll() is None, "a service died"
    assert sum(learner_rejected.values()) == sent["transitions"], learner_rejected
    assert sum(monitor_rejected.values()) == to_monitor, monitor_rejected
    for reason in ("msgpack", "schema_version", "wrong_kind", "type", "shape", "non_finite", "out_of_range",
                   "wrong_run", "too_large"):
        assert learner_rejected.get(reason, 0) > 0, (reason, learner_rejected)
    arrays, meta = checkpoint.load(out / "checkpoint.msgpack")
    assert np.isfinite(arrays["q"]).all()
    np.testing.assert_array_equal(arrays["q"], local.q)
    assert meta["counters"]["gaps"] == 0 and meta["counters"]["duplicates"] == 0
    print(f"\nfuzz: {sum(sent.values())} malformed messages; learner rejected {dict(learner_rejected)}; "
          f"monitor rejected {sum(monitor_rejected.values())}; Q identical to the clean replay")


@pytest.mark.timeout(600)
def test_actor_survives_garbage_broadcasts(tmp_path, endpoint):
    """An actor under garbage on its two subscriptions keeps acting and counts what it dropped."""
    rng = np.random.default_rng(1)
    tmpl = templates(stream_for_run(1)[0])
    flags = ["-e", endpoint, "--run-id", RUN]
    with router(endpoint, tmp_path), service("learner", "--out", tmp_path / "l", *flags), \
            service("monitor", *flags), service("actor", "--actor-id", "a", *flags) as actor:
        session = zenoh_client(endpoint)
        summaries = []
        sub = session.declare_subscriber(keys.episodes(RUN, "a"), lambda s: summaries.append(
            decode(s.payload.to_bytes(), EpisodeSummary)))
        try:
            wait_for(lambda: summaries, 90, message="actor under way")
            # in rounds the actor can read: past its inbox's 64 MiB, broadcasts are dropped unread
            # by design (latest wins), and this test is about what it does with what it reads
            sent = 0
            for key, kind in ((keys.codebook(RUN), "codebook"), (keys.qtable(RUN), "qtable")):
                for chunk in np.array_split(np.arange(PER_KEY), 20):
                    sent += publish_garbage(session, key, mutants(kind, tmpl[kind], len(chunk), rng), oversized=False)
                    wait_for(lambda: sum(summaries[-1].rejected.values()) >= sent, 180,
                             message="actor counted the garbage")
                sent += publish_garbage(session, key, [], oversized=True)
            wait_for(lambda: sum(summaries[-1].rejected.values()) >= sent, 180, message="actor counted the garbage")
            episodes_then = len(summaries)
            wait_for(lambda: len(summaries) > episodes_then + 3, 60, message="actor goes on")
        finally:
            sub.undeclare()
            session.close()
        assert actor.poll() is None
    rejected = summaries[-1].rejected
    assert sum(rejected.values()) == sent, rejected
    print(f"\nfuzz actor: {sent} malformed broadcasts rejected by reason {dict(rejected)}")
