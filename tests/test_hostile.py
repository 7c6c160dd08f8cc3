"""Hostile input: crafted messages, as an attacker or a buggy client would send them, are refused
with a counted reason, change nothing, cannot speak for another actor or for the learner, and
an error a service cannot handle stops it in one sentence with its checkpoint written."""

import signal
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest

from conftest import ROOT, router, service, wait_for, zenoh_client
from protocol import keys
from protocol.messages import (MAX_INT, REASONS, CodebookUpdate, LearnerStatus, ProtocolError, QTableSnapshot,
                               TransitionBatch, decode, encode)
from protocol.qtable import table_messages
from services.learner.core import LearnerSettings, TabularLearner
from services.learner.service import LearnerConfig, LearnerService
from services.session import Item
from services.sim_actor.replica import Replica
from test_actor_learner import recorded_stream

RUN = "t-stream"


def raw_batch(k=0):
    return msgpack.unpackb(recorded_stream(2)[k])


def array(values, dtype):
    values = np.asarray(values, dtype=dtype)
    return {"dtype": values.dtype.str, "shape": list(values.shape), "data": values.tobytes()}


def crafted():
    """(name, payload): small, well-formed msgpack that lies in one field each."""
    good = raw_batch()
    n = len(good["step"]["data"]) // 4
    rows = len(good["new_acchs"]["data"]) // (4 * 2100)
    snapshot = msgpack.unpackb(encode(QTableSnapshot(run_id=RUN, learner_incarnation="L", version=3, n_states=2,
                                                     rows=np.arange(2, dtype=np.int32),
                                                     q=np.zeros((2, 5), np.float32), wall_time=time.time())))
    cases = {
        "kind is a list": {**good, "kind": ["transitions"]},
        "kind is a map": {**good, "kind": {"a": 1}},
        "dtype is a list": {**good, "reward": {**good["reward"], "dtype": ["<f4"]}},
        "dtype is a map": {**good, "reward": {**good["reward"], "dtype": {"x": 1}}},
        "shape with true": {**good, "reward": {**good["reward"], "shape": [True] * 1}},
        "shape of five dims": {**good, "reward": {**good["reward"], "shape": [n, 1, 1, 1, 1]}},
        "reward 1e308 as <f8": {**good, "reward": array(np.full(n, 1e308), "<f8")},
        "reward 1e30": {**good, "reward": array(np.full(n, 1e30), "<f4")},
        "ACCH rows of 1e300 as <f8": {**good, "new_acchs": array(np.full((rows, 2100), 1e300), "<f8")},
        "ACCH rows with negative mass": {**good, "new_acchs": array(np.tile(np.r_[-1.0, 2.0, np.zeros(2098)],
                                                                            (rows, 1)), "<f4")},
        "ACCH rows summing to 2": {**good, "new_acchs": array(np.full((rows, 2100), 2 / 2100), "<f4")},
        "first_seq near 2**63": {**good, "first_seq": 2**63 - 1},
        "first_seq 2**64 - 1": {**good, "first_seq": 2**64 - 1},
        "policy version 2**63 as <u8": {**good, "policy_version": array(np.full(n, 2**63, np.uint64), "<u8")},
        "episode id 2**64 - 1 as <u8": {**good, "episode_id": array(np.full(n, 2**64 - 1, np.uint64), "<u8")},
        "state id 2**31 - 1": {**good, "state": array(np.full(n, 2**31 - 1), "<i4")},
        "terminated = 7": {**good, "terminated": array(np.full(n, 7), "|u1")},
        "actor id with *": {**good, "actor_id": "a*"},
        "actor id with /": {**good, "actor_id": "a/b"},
        "actor id with $": {**good, "actor_id": "$a"},
        "actor id of 100 kB": {**good, "actor_id": "a" * 100_000},
        "incarnation of 100 kB": {**good, "incarnation": "x" * 100_000},
        "palette not hex": {**good, "palette": "../../etc"},
        "snapshot version 2**64": {**snapshot, "version": 2**64 - 1},
        "snapshot version 2**62 + 1": {**snapshot, "version": MAX_INT + 1},
        "snapshot q of 1e300 as <f8": {**snapshot, "q": array(np.full((2, 5), 1e300), "<f8")},
        "snapshot rows out of range": {**snapshot, "rows": array([0, 5], "<i4")},
    }
    return [(name, msgpack.packb(value, use_bin_type=True)) for name, value in cases.items()]


@pytest.mark.parametrize("name,payload", crafted(), ids=[c[0] for c in crafted()])
def test_crafted_messages_are_refused_with_a_reason(name, payload):
    with pytest.raises(ProtocolError) as info:     # and no other exception type escapes
        decode(payload, run_id=RUN)
    assert info.value.reason in REASONS


def test_statuses_bound_every_field():
    base = dict(run_id=RUN, algo="q", version=1, n_states=1, updates_per_s=0, wall_time=time.time())
    for change in ({"applied_per_actor": {"a" * 65: 1}}, {"rejected": {f"r{i}": 1 for i in range(100)}},
                   {"gaps": 2**63}, {"version": -1}, {"algo": "x" * 41}, {"wall_time": float("inf")}):
        with pytest.raises(ProtocolError):
            decode(msgpack.packb({**LearnerStatus(**base).model_dump(by_alias=True), **change}, use_bin_type=True))


def _service(tmp_path, algo="q"):
    return LearnerService(LearnerConfig(out=tmp_path, learning=LearnerSettings(algo=algo)), RUN)


def _item(payload, actor="a"):
    return Item("transitions", "put", keys.transitions(RUN, actor), payload)


def _state(service):
    learner = service.learner
    counters = learner.counters.model_dump()
    counters.pop("rejected")
    counters.pop("apply_seconds")
    return (learner.q.copy(), learner.codebook.acchs.copy(), counters, dict(learner.expected_seq),
            learner.palette, learner.step_cost)


def _same(a, b):
    return (np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2:] == b[2:])


def test_every_way_a_batch_is_refused_changes_nothing_but_the_count(tmp_path):
    service = _service(tmp_path)
    stream = recorded_stream(4)
    service.handle_transitions(_item(stream[0]))
    assert service.learner.counters.transitions_applied > 0
    good = msgpack.unpackb(stream[1])
    n = len(good["step"]["data"]) // 4
    refusals = {
        "wrong_actor": (_item(stream[1], actor="y")),
        "seq_jump": _item(msgpack.packb({**good, "first_seq": 10**12}, use_bin_type=True)),
        "palette_mismatch": _item(msgpack.packb({**good, "palette": "ab"}, use_bin_type=True)),
        "task_mismatch": _item(msgpack.packb({**good, "step_cost": 0.5}, use_bin_type=True)),
        "state_out_of_range": _item(msgpack.packb({**good, "state": array(np.full(n, 5000), "<i4")},
                                                  use_bin_type=True)),
        "bins": _item(msgpack.packb({**good, "new_acchs": array(np.full((1, 10), 0.1), "<f4"),
                                     "state": array(np.full(n, -1), "<i4"), "next_state": array(np.full(n, -1), "<i4")},
                                    use_bin_type=True)),
        "not_a_histogram": _item(msgpack.packb({**good, "new_acchs": array(np.zeros((1, 2100)), "<f4"),
                                                "state": array(np.full(n, -1), "<i4"),
                                                "next_state": array(np.full(n, -1), "<i4")}, use_bin_type=True)),
        "wrong_run": _item(msgpack.packb({**good, "run_id": "other"}, use_bin_type=True)),
    }
    for reason, item in refusals.items():
        before = _state(service)
        count = service.learner.counters.rejected.get(reason, 0)
        service.handle_transitions(item)
        assert service.learner.counters.rejected.get(reason, 0) == count + 1, reason
        assert _same(_state(service), before), reason
    service.handle_transitions(_item(stream[1]))          # the real next batch still applies
    assert service.learner.counters.duplicates == 0 and service.learner.counters.gaps == 0


def test_too_many_actors_are_refused_without_a_trace(monkeypatch):
    import services.learner.core as core
    monkeypatch.setattr(core, "MAX_ACTORS", 2)
    learner = TabularLearner(LearnerSettings(algo="q"))
    batch = decode(recorded_stream(1)[0])
    for actor in ("a", "b"):
        learner.apply(batch.model_copy(update={"actor_id": actor}))
    with pytest.raises(ProtocolError) as info:
        learner.apply(batch.model_copy(update={"actor_id": "c"}))
    assert info.value.reason == "too_many_actors" and "c" not in learner.expected_seq


def test_one_client_cannot_make_the_learner_drop_another_clients_data(tmp_path):
    """A batch on x's key that claims to be y, or y's key with an absurd sequence number, is
    refused; y's real data is applied, none counted as a duplicate."""
    service = _service(tmp_path)
    stream = recorded_stream(4)
    forged = msgpack.packb({**msgpack.unpackb(stream[0]), "actor_id": "y", "first_seq": 10**9}, use_bin_type=True)
    service.handle_transitions(_item(forged, actor="x"))                     # claims y on x's key
    jump = msgpack.packb({**msgpack.unpackb(stream[0]), "actor_id": "y", "first_seq": 10**9}, use_bin_type=True)
    service.handle_transitions(_item(jump, actor="y"))                       # y's key, absurd jump
    for payload in stream:
        service.handle_transitions(_item(msgpack.packb({**msgpack.unpackb(payload), "actor_id": "y"},
                                                       use_bin_type=True), actor="y"))
    counters = service.learner.counters
    assert counters.applied_per_actor == {"y": sum(len(decode(p)) for p in stream)}
    assert counters.duplicates == 0 and counters.rejected == {"wrong_actor": 1, "seq_jump": 1}


def test_replicas_take_tables_and_codebooks_only_from_the_learner_they_follow():
    replica = Replica(RUN, 2100)
    replica.live_learners = {"L"}
    rows = np.random.default_rng(0).dirichlet(np.ones(2100), 3).astype(np.float32)

    def codebook(incarnation):
        return encode(CodebookUpdate(run_id=RUN, learner_incarnation=incarnation, first_id=0, acchs=rows, total=3,
                                     metric="cross_l1_rot_fine", threshold=0.4, budget=8192))

    def table(incarnation, version, value=0.0):
        return [encode(m) for m in table_messages(RUN, incarnation, version, np.full((3, 5), value, np.float32),
                                                  np.arange(3), -1, time.time(), 10)]
    replica.on_codebook(codebook("forger"))                 # no liveliness token: refused
    assert replica.codebook.size == 0 and replica.rejected["not_the_learner"] == 1
    replica.on_codebook(codebook("L"))
    for payload in table("L", 1):
        replica.on_qtable(payload)
    assert replica.codebook.size == 3 and replica.version == 1
    for payload in table("forger", 2, 9.0):                 # still no token
        replica.on_qtable(payload)
    replica.live_learners.add("forger2")                    # a second token while L lives: not followed
    for payload in table("forger2", 2, 9.0):
        replica.on_qtable(payload)
    for payload in table("L", 10**9, 9.0):                  # L's incarnation, a version no learner reaches
        replica.on_qtable(payload)
    assert replica.version == 1 and float(replica.q.max()) == 0.0
    assert replica.rejected["not_the_learner"] == 3 and replica.rejected["out_of_range"] == 1


@pytest.mark.timeout(300)
def test_forged_tables_from_another_client_are_not_adopted(tmp_path, endpoint):
    """Real processes: a client publishes Q-tables and codebooks under an incarnation with no
    learner token; the actor counts them as not_the_learner and acts on the learner's."""
    import zenoh
    run = "t-forge"
    flags = ["-e", endpoint, "--run-id", run]
    with router(endpoint, tmp_path), service("learner", "--out", tmp_path / "l", *flags), \
            service("monitor", "--out", tmp_path / "m", *flags):
        session = zenoh_client(endpoint)
        summaries = []
        sub = session.declare_subscriber(keys.all_episodes(run), lambda s: summaries.append(
            decode(s.payload.to_bytes())))
        pub_q = session.declare_publisher(keys.qtable(run), congestion_control=zenoh.CongestionControl.BLOCK)
        try:
            with service("actor", "--actor-id", "a", "--episodes", "6", *flags, log_path=tmp_path / "actor.log") as a:
                wait_for(lambda: summaries, 120, message="a first episode")
                for version in range(1, 40):
                    for message in table_messages(run, "forger", 10**6 + version, np.full((1, 5), 5.0, np.float32),
                                                  np.arange(1), -1, time.time(), 10):
                        pub_q.put(encode(message))
                assert a.wait(180) == 0
        finally:
            sub.undeclare()
            session.close()
    last = summaries[-1]
    assert last.rejected.get("not_the_learner", 0) > 0
    assert all(s.policy_version < 10**6 for s in summaries)


@pytest.mark.timeout(300)
def test_a_learner_that_cannot_go_on_says_why_saves_and_exits_non_zero(tmp_path, endpoint):
    """Its checkpoint folder turns into a file mid-run: the learner's next checkpoint fails; it
    logs one sentence, says so in its last status, and exits 1 (no traceback)."""
    run, out = "t-fatal", tmp_path / "l"
    flags = ["-e", endpoint, "--run-id", run]
    with router(endpoint, tmp_path):
        session = zenoh_client(endpoint)
        statuses = []
        sub = session.declare_subscriber(keys.learner_status(run), lambda s: statuses.append(
            decode(s.payload.to_bytes(), LearnerStatus)))
        try:
            with service("learner", "--out", out, "--checkpoint-every", "1", *flags,
                         log_path=tmp_path / "learner.log") as learner:
                wait_for(lambda: statuses, 60, message="learner up")
                out.rename(tmp_path / "moved")
                out.write_text("not a folder")
                code = learner.wait(60)
            wait_for(lambda: statuses[-1].error is not None, 10, message="the last status")
        finally:
            sub.undeclare()
            session.close()
    log = (tmp_path / "learner.log").read_text()
    assert code == 1 and "Traceback" not in log
    assert "learner: stopping on an error it cannot handle" in log and "acch-servo learner: stopped:" in log
    assert "could not be written" in log and statuses[-1].error.startswith(("FileExistsError", "NotADirectoryError"))


DTYPES = sorted(__import__("protocol.messages", fromlist=["_DTYPES"])._DTYPES)


@pytest.mark.parametrize("dtype", DTYPES)
def test_every_numeric_field_is_checked_in_the_type_it_is_used_in(dtype):
    """For every dtype the decoder accepts: rewards, Q-values and ACCH rows only as floats (an
    int64 reward of -2**63 passed abs() as negative, a boolean reward was applied as 1.0); the
    integer columns only as integers, their ranges checked on Python ints."""
    good = raw_batch()
    n = len(good["step"]["data"]) // 4
    kind = np.dtype(dtype).kind
    extreme = {"f": -1e30, "i": np.iinfo(dtype).min if kind == "i" else 0, "u": np.iinfo(dtype).max if kind == "u" else 0,
               "b": True}[kind]
    for value in {extreme, 0} if kind != "b" else {True, False}:
        payload = msgpack.packb({**good, "reward": array(np.full(n, value), dtype)})
        if kind == "f" and value == 0:
            assert decode(payload).reward.dtype == np.dtype(dtype)
            continue
        with pytest.raises(ProtocolError) as info:
            decode(payload)
        assert info.value.reason == ("out_of_range" if kind == "f" else "type")
    snapshot = dict(rows=np.arange(2, dtype=np.int32), q=np.zeros((2, 5), dtype), run_id=RUN, learner_incarnation="L",
                    version=3, n_states=2, wall_time=time.time())
    if kind == "f":
        QTableSnapshot(**snapshot)
    else:
        with pytest.raises(Exception):
            QTableSnapshot(**snapshot)
    column = {**good, "state": array(np.zeros(n), dtype)}
    if kind in "iu":
        assert decode(msgpack.packb(column)) is not None
    else:
        with pytest.raises(ProtocolError) as info:
            decode(msgpack.packb(column))
        assert info.value.reason == "type"
