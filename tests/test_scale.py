"""Bounded transfers: chunked codebooks, Q-table deltas that keep every replica bit-equal,
latest-wins broadcasts, and a late joiner syncing with a full-budget learner (real processes)."""

import re
import time

import numpy as np
import pytest

from conftest import router, service, wait_for, zenoh_client
from protocol import keys
from protocol.messages import MAX_MESSAGE_BYTES, CodebookUpdate, LearnerStatus, QTableSnapshot, decode, encode
from protocol.qtable import QTableReplica, table_messages
from services.learner import checkpoint
from services.learner.core import LearnerSettings, TabularLearner
from services.learner.service import LearnerConfig, LearnerService
from services.session import query_payloads
from services.sim_actor.replica import Replica
from test_actor_learner import recorded_stream


class Sink:
    def __init__(self):
        self.payloads = []

    def put(self, payload, **options):
        assert len(payload) <= MAX_MESSAGE_BYTES and str(options["encoding"]).startswith("application/msgpack")
        self.payloads.append(payload)


def test_replicas_stay_bit_equal_through_lost_repeated_and_reordered_deltas(tmp_path):
    """After any sequence of deltas, losses, repeats, reorders and joins, every replica's table
    at every version it holds is bit-equal to the learner's table at that version."""
    service = LearnerService(LearnerConfig(out=tmp_path, learning=LearnerSettings(algo="dyna", seed=2)), "r")
    rng = np.random.default_rng(0)
    stream = [decode(p) for p in recorded_stream(40, seed=4)]
    history = {0: service.broadcast_q.copy()}
    replicas = [QTableReplica() for _ in range(3)]

    def full_snapshot():      # what the queryable answers: the table as broadcast at this version
        return service.qtable_messages()

    joined = 1
    for k, batch in enumerate(stream):
        service.learner.apply(batch)
        service.learner.plan()
        sink_q, sink_codebook = Sink(), Sink()
        service._broadcast(sink_q, sink_codebook)
        history[service.version] = service.broadcast_q.copy()
        messages = [decode(p) for p in sink_q.payloads]
        if k % 7 == 3:     # some deltas in several parts
            messages = [m for m in table_messages("r", service.incarnation, service.version, service.broadcast_q,
                                                  np.concatenate([x.rows for x in messages]),
                                                  messages[0].base_version, time.time(), 3)]
        if k == 20:
            joined = 3     # two more replicas join late
        for replica in replicas[:joined]:
            delivered = [m for m in messages if rng.random() > 0.2]             # lost
            delivered += [m for m in delivered if rng.random() < 0.2]           # repeated
            rng.shuffle(delivered)                                               # reordered
            for message in delivered:
                replica.offer(message)
            if replica.behind or replica.incarnation is None:
                for message in full_snapshot():
                    replica.offer(message)
            table = history[replica.version]
            assert replica.q.shape == table.shape
            assert np.array_equal(replica.q.view(np.uint32), table.view(np.uint32)), (k, replica.version)
    for replica in replicas:       # the learner repeats its latest delta while idle: nobody stays behind
        for message in messages:
            replica.offer(message)
        if replica.behind:
            for message in full_snapshot():
                replica.offer(message)
        assert replica.version == service.version
        assert np.array_equal(replica.q.view(np.uint32), service.broadcast_q.view(np.uint32))


def test_codebook_chunks_out_of_order_repeated_missing_or_of_another_learner_never_mix():
    rng = np.random.default_rng(1)
    acchs = rng.dirichlet(np.ones(2100) * 0.05, 30).astype(np.float32)

    def chunks(incarnation, rows, step=7):
        return [encode(CodebookUpdate(run_id="r", learner_incarnation=incarnation, first_id=i,
                                      acchs=rows[i:i + step], total=len(rows), metric="cross_l1_rot_fine",
                                      threshold=0.4, budget=8192)) for i in range(0, len(rows), step)]
    a = chunks("A", acchs)
    replica = Replica("r", 2100)
    for payload in [a[0], a[2], a[2], a[1], a[4]]:      # out of order, repeated, one missing (a[3])
        replica.on_codebook(payload)
    assert replica.codebook.size == 21 and replica.needs_codebook      # waits for a[3], asks
    other = chunks("B", acchs[::-1].copy())
    replica.on_codebook(other[2])                          # another learner's middle chunk: ignored
    assert replica.codebook.size == 21 and replica.learner_incarnation == "A"
    replica.on_codebook(a[3])
    assert replica.codebook.size == 30 and not replica.needs_codebook
    np.testing.assert_array_equal(replica.codebook.acchs, acchs)
    for payload in other:                                  # a new learner from its first chunk on: whole
        replica.on_codebook(payload)
    assert replica.learner_incarnation == "B"
    np.testing.assert_array_equal(replica.codebook.acchs, acchs[::-1])


def _full_budget_checkpoint(out, n_states=8192, seed=0):
    rng = np.random.default_rng(seed)
    learner = TabularLearner(LearnerSettings(algo="dyna"))
    arrays, meta = learner.state_dict()
    acchs = rng.dirichlet(np.ones(2100) * 0.05, n_states).astype(np.float32)
    arrays.update(codebook=acchs, q=rng.normal(0, 0.1, (n_states, 5)), visits=np.ones((n_states, 5), np.int64))
    meta.update(run_id="t-budget", version=7, saved_at=time.time(), config={})
    out.mkdir(parents=True, exist_ok=True)
    checkpoint.save(out / checkpoint.CHECKPOINT_NAME, arrays, meta)
    return arrays


@pytest.mark.timeout(600)
def test_fresh_actor_syncs_with_a_full_budget_learner(tmp_path, endpoint):
    """A learner resumed with 8,192 states answers in chunks no larger than the bound, and a fresh
    actor holds the whole codebook and table before it acts (events, not times: how long the
    actor took is printed; the 2 s target is bench/scale.py's)."""
    run = "t-budget"
    _full_budget_checkpoint(tmp_path / "learner")
    flags = ["-e", endpoint, "--run-id", run]
    with router(endpoint, tmp_path), \
            service("learner", "--out", tmp_path / "learner", "--resume", "--algo", "dyna", *flags,
                    log_path=tmp_path / "learner.log"):
        session = zenoh_client(endpoint)
        try:
            statuses = []
            sub = session.declare_subscriber(keys.learner_status(run), lambda s: statuses.append(1))
            wait_for(lambda: statuses, 240, message="learner up")
            sub.undeclare()
            sizes, rows = [], 0
            for payload in query_payloads(session, keys.codebook(run), 60.0):
                sizes.append(len(payload))
                rows += decode(payload, CodebookUpdate).acchs.shape[0]
            q_parts = [decode(p, QTableSnapshot) for p in query_payloads(session, keys.qtable(run), 60.0)]
        finally:
            session.close()
        assert rows == 8192 and max(sizes) <= MAX_MESSAGE_BYTES and len(sizes) > 1
        assert sum(len(p.rows) for p in q_parts) == 8192
        with service("actor", "--actor-id", "late", "--episodes", "1", *flags, log_path=tmp_path / "actor.log") as actor:
            actor.wait(300)
    log = (tmp_path / "actor.log").read_text()
    found = re.search(r"in step with the learner: (\d+) states, Q version (\d+), in ([\d.]+) s", log)
    assert found, log
    states, version, seconds = int(found[1]), int(found[2]), float(found[3])
    assert states >= 8192 and version >= 7
    print(f"\nlate joiner at 8192 states: {len(sizes)} codebook chunks of at most {max(sizes) / 2**20:.2f} MiB, "
          f"{len(q_parts)} Q part(s); actor in step in {seconds:.2f} s")


def synthetic_stream(run, n_batches, n_states=2000, rows=64, seed=0, first_seq=0, new_states=True):
    """Batches as actors send them: the first ``n_states`` states as new ACCHs (two a batch) when
    ``new_states``, then known states by id."""
    from protocol.messages import TransitionBatch
    rng = np.random.default_rng(seed)
    protos = np.random.default_rng(12345).dirichlet(np.ones(2100) * 0.05, n_states).astype(np.float32)
    known, payloads = (0 if new_states else n_states), []
    for b in range(n_batches):
        new = min(2, n_states - known)
        refs = rng.integers(0, known, rows + 1).astype(np.int32) if known else np.full(rows + 1, -1, np.int32)
        if new:
            refs[rng.choice(rows + 1, new, replace=False)] = -np.arange(1, new + 1)
        payloads.append(encode(TransitionBatch(
            run_id=run, actor_id="a", incarnation="i", first_seq=first_seq + b * rows,
            episode_id=np.full(rows, b, np.int64), step=np.arange(rows, dtype=np.int32), state=refs[:-1],
            action=rng.integers(0, 5, rows).astype(np.int8), reward=rng.normal(0, 0.1, rows).astype(np.float32),
            next_state=refs[1:], terminated=np.zeros(rows, bool), truncated=np.zeros(rows, bool),
            policy_version=np.zeros(rows, np.int64), new_acchs=protos[known:known + new])))
        known += new
    return payloads


SLOW_SUBSCRIBER = """
import sys, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"client"'); conf.insert_json5("connect/endpoints", '["%s"]')
first = []
def sleepy(sample):
    if not first:
        first.append(1)
        print("first sample", flush=True)
    time.sleep(0.5)
with zenoh.open(conf) as session:
    subs = [session.declare_subscriber(k, sleepy) for k in ("acchservo/%s/qtable", "acchservo/%s/codebook")]
    sys.stdin.read()
"""


@pytest.mark.timeout(400)
def test_a_slow_subscriber_does_not_slow_the_learner(tmp_path, endpoint):
    """Latest-wins broadcasts: beside a client that sleeps half a second in every Q and codebook
    callback (it takes two samples a second), the learner still applies every transition of each
    round and broadcasts all along (events, not times: the ingest ratio, alone and beside the
    sleeper, is printed for the record; on a quiet machine 101 %, README "Scaling")."""
    import subprocess
    import sys

    import zenoh
    run = "t-slow"
    flags = ["-e", endpoint, "--run-id", run]
    with router(endpoint, tmp_path), service("learner", "--out", tmp_path / "l", "--algo", "q", "--broadcast-hz", "50",
                                             *flags, log_path=tmp_path / "learner.log"):
        session = zenoh_client(endpoint)
        statuses = []
        sub = session.declare_subscriber(keys.learner_status(run), lambda s: statuses.append(
            decode(s.payload.to_bytes(), LearnerStatus)))
        pub = session.declare_publisher(keys.transitions(run, "a"), congestion_control=zenoh.CongestionControl.BLOCK)
        slow = None
        try:
            wait_for(lambda: statuses, 60, message="learner up")
            rates = {"alone": [], "slow subscriber": []}
            batches = 3000
            for payload in synthetic_stream(run, 1000):        # the codebook's 2,000 states, not timed
                pub.put(payload)
            applied = seq = 1000 * 64
            wait_for(lambda: statuses[-1].transitions_applied >= applied, 120, interval=0.01, message="warm-up")
            for round_, name in enumerate(["alone", "slow subscriber", "slow subscriber", "alone"]):
                if name == "slow subscriber" and slow is None:
                    slow = subprocess.Popen([sys.executable, "-c", SLOW_SUBSCRIBER % (endpoint, run, run)],
                                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                    for payload in synthetic_stream(run, 1, seed=99, first_seq=seq, new_states=False):
                        pub.put(payload)        # a change, so a broadcast reaches the sleeper
                    seq += 64
                    applied += 64
                    assert slow.stdout.readline().strip() == "first sample"
                    # untimed load first: its broadcasts fill every buffer on the way to the sleeper
                    for payload in synthetic_stream(run, 6000, seed=98, first_seq=seq, new_states=False):
                        pub.put(payload)
                    seq += 6000 * 64
                    applied += 6000 * 64
                    wait_for(lambda: statuses[-1].transitions_applied >= applied, 120, interval=0.01,
                             message="load applied")
                if name == "alone" and slow is not None:
                    slow.kill()           # its callbacks' backlog would take minutes to sleep through
                    slow.wait(30)
                    slow = None
                payloads = synthetic_stream(run, batches, seed=round_ + 1, first_seq=seq, new_states=False)
                seq += batches * 64
                version = statuses[-1].version
                started = time.perf_counter()
                for payload in payloads:
                    pub.put(payload)
                applied += batches * 64
                wait_for(lambda: statuses[-1].transitions_applied >= applied, 120, interval=0.01,
                         message="applied")
                rates[name].append(batches * 64 / (time.perf_counter() - started))
                assert statuses[-1].version > version + 5      # it broadcast all along
        finally:
            if slow is not None:
                slow.kill()
            sub.undeclare()
            session.close()
    alone, with_slow = max(rates["alone"]), max(rates["slow subscriber"])   # capacity: the best of two
    print(f"\ningest rounds {rates}; alone {alone:,.0f} transitions/s, beside a sleeping subscriber {with_slow:,.0f} "
          f"({with_slow / alone:.0%})")
    assert len(rates["slow subscriber"]) == 2 and len(rates["alone"]) == 2
