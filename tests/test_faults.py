"""Faults with real processes on loopback: kill -9 an actor or the learner, restart the router,
damage a checkpoint. Each test prints the figures it measured (README, "Reliability")."""

import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict

import numpy as np
import pytest

from conftest import router, service, wait_for, zenoh_client
from protocol import keys
from protocol.messages import LearnerStatus, MonitorStatus, QTableSnapshot, TransitionBatch, decode, encode
from services import processes
from services.learner import checkpoint
from test_actor_learner import recorded_stream


class Observer:
    """A zenoh client that watches a run: every transition batch, the learner's and the
    monitor's status, the Q broadcasts and the actors' liveliness, with arrival times."""

    def __init__(self, endpoint: str, run: str):
        self.session = zenoh_client(endpoint)
        self.lock = threading.Lock()
        self.batches = defaultdict(list)   # actor -> [(time, incarnation, first_seq, n, last terminated, version)]
        self.learner: LearnerStatus | None = None
        self.monitor: MonitorStatus | None = None
        self.q_versions: list[tuple[float, str, int]] = []
        self.alive_events: list[tuple[float, str, str]] = []
        s = self.session
        self.entities = [
            s.declare_subscriber(keys.all_transitions(run), self._on_batch),
            s.declare_subscriber(keys.learner_status(run), self._on("learner", LearnerStatus)),
            s.declare_subscriber(keys.monitor_status(run), self._on("monitor", MonitorStatus)),
            s.declare_subscriber(keys.qtable(run), self._on_q),
            s.liveliness().declare_subscriber(keys.alive_role(run, "actor"), self._on_alive),
        ]

    def _on_batch(self, sample):
        b = decode(sample.payload.to_bytes(), TransitionBatch)
        with self.lock:
            self.batches[b.actor_id].append((time.time(), b.incarnation, b.first_seq, len(b),
                                             bool(b.terminated[-1] or b.truncated[-1]), int(b.policy_version[0])))

    def _on(self, attr, cls):
        def callback(sample):
            setattr(self, attr, decode(sample.payload.to_bytes(), cls))
        return callback

    def _on_q(self, sample):
        snap = decode(sample.payload.to_bytes(), QTableSnapshot)
        self.q_versions.append((time.time(), snap.learner_incarnation, snap.version))

    def _on_alive(self, sample):
        self.alive_events.append((time.time(), str(sample.key_expr).rsplit("/", 1)[1], str(sample.kind)))

    def sent(self, actor: str, incarnation: str | None = None) -> int:
        """Rows the actor has published (of one incarnation; default its latest)."""
        with self.lock:
            rows = self.batches[actor]
            inc = incarnation or (rows[-1][1] if rows else None)
            return max((b[2] + b[3] for b in rows if b[1] == inc), default=0)

    def applied(self, actor: str) -> int:
        return self.learner.applied_per_actor.get(actor, 0) if self.learner else 0

    def close(self):
        for e in self.entities:
            e.undeclare()
        self.session.close()


@pytest.fixture
def observe():
    made = []

    def make(endpoint, run):
        made.append(Observer(endpoint, run))
        return made[-1]
    yield make
    for o in made:
        o.close()


def test_kill_actor_mid_episode(tmp_path, endpoint, observe):
    run = "t-kill-actor"
    flags = ["-e", endpoint, "--run-id", run]
    with router(endpoint, tmp_path), service("learner", "--out", tmp_path / "l", "--algo", "mc", *flags), \
            service("monitor", *flags):
        obs = observe(endpoint, run)
        with service("actor", "--actor-id", "a", *flags) as a, service("actor", "--actor-id", "b", *flags):
            wait_for(lambda: obs.sent("a") > 300 and obs.monitor and "a" in obs.monitor.actors_alive, 90,
                     message="actor a under way")
            dropped_before = obs.learner.episodes_dropped

            def mid_episode():   # a's last batch did not end its episode
                rows = obs.batches["a"]
                return rows and not rows[-1][4]
            wait_for(mid_episode, 60, interval=0.0005, message="actor a mid-episode")
            a.kill()
            killed = time.time()
            wait_for(lambda: "a" not in obs.monitor.actors_alive, 60, interval=0.01, message="monitor drops a")
            detected = time.time() - killed
            sent_a = obs.sent("a")    # now, not at the kill: a batch may still have been on its way
            # what a sent stays applied; its unfinished Monte-Carlo episode is dropped (unless the
            # episode ended between the check above and the kill: then its last batch says so)
            wait_for(lambda: obs.applied("a") == sent_a, 60, message="a's transitions applied")
            if not obs.batches["a"][-1][4]:
                wait_for(lambda: obs.learner.episodes_dropped > dropped_before, 60, message="a's episode dropped")
            # the other actor and the learner keep going
            b_before = obs.applied("b")
            wait_for(lambda: obs.applied("b") > b_before + 100, 60, message="b goes on")
            assert obs.applied("a") == sent_a
            # a restarted actor with the same id holds the current Q version at once
            with service("actor", "--actor-id", "a", *flags):
                up = wait_for(lambda: next((t for t, who, kind in obs.alive_events
                                            if who == "a" and t > killed and kind.endswith("PUT")), None), 90,
                              message="a back")
                current = max(v for t, inc, v in obs.q_versions if t <= up)
                first = wait_for(lambda: next((b for b in obs.batches["a"] if b[0] > up), None), 30,
                                 message="a's first batch")
                held_after = first[0] - up
                assert first[5] >= current, (first, current)
                wait_for(lambda: obs.applied("a") > sent_a, 60, message="restarted a applied")
    # events, not times: the times are printed for the record (README's fault table)
    print(f"\nkill -9 actor: monitor reported it gone in {detected * 1000:.0f} ms; {sent_a} sent = applied; "
          f"restarted actor's first batch at Q v{first[5]} (current v{current}) {held_after * 1000:.0f} ms "
          f"after its session was up")


def test_kill_learner_and_resume(tmp_path, endpoint, observe):
    run = "t-kill-learner"
    flags = ["-e", endpoint, "--run-id", run]
    out = tmp_path / "l"
    ckpt = out / checkpoint.CHECKPOINT_NAME
    learner_argv = ["learner", "--out", out, "--checkpoint-every", "2", *flags]
    with router(endpoint, tmp_path), service("monitor", *flags):
        obs = observe(endpoint, run)
        learner = processes.start(learner_argv, tmp_path / "learner1.log")
        try:
            with service("actor", "--actor-id", "a", *flags, log_path=tmp_path / "actor.log") as actor:
                wait_for(lambda: ckpt.is_file() and obs.applied("a") > 300, 90, message="training under way")
                saved = ckpt.stat().st_mtime
                wait_for(lambda: ckpt.stat().st_mtime > saved, 10, message="a fresh checkpoint")
                time.sleep(1.0)                       # some transitions after it
                learner.kill()
                learner.wait()
                killed = time.time()
                _, meta = checkpoint.load(ckpt)
                v_kill = max(v for t, inc, v in obs.q_versions)
                sent_at_kill = obs.sent("a")
                time.sleep(2.0)                       # the outage: the actor keeps running
                assert actor.poll() is None and obs.sent("a") > sent_at_kill
                learner = processes.start([*learner_argv, "--resume"], tmp_path / "learner2.log")
                restarted = time.time()
                incarnations = {inc for t, inc, v in obs.q_versions if t < killed}
                new_q = wait_for(lambda: next(((t, inc, v) for t, inc, v in obs.q_versions
                                               if t > restarted and inc not in incarnations), None), 60,
                                 message="the resumed learner's broadcast")
                # versions and counters continue from the checkpoint
                assert new_q[2] > meta["version"]
                wait_for(lambda: obs.learner.version > meta["version"] and
                         obs.learner.transitions_applied > meta["counters"]["transitions_applied"], 30,
                         message="resumed learner applying")
                back = wait_for(lambda: next((b for b in obs.batches["a"] if b[0] > new_q[0] and
                                              meta["version"] < b[5] <= obs.learner.version), None), 30,
                                message="actor acting on the new broadcasts")
                recovered = back[0] - restarted
                applied_then = obs.applied("a")
                wait_for(lambda: obs.applied("a") > applied_then + 200, 30, message="training goes on")
                # SIGTERM loses nothing: all that was published before the signal is in the checkpoint
                sent_at_term = obs.sent("a")
                learner.send_signal(signal.SIGTERM)
                assert learner.wait(60) == 0
                _, final = checkpoint.load(ckpt)
        finally:
            processes.stop(learner)
    counters = final["counters"]
    assert final["expected_seq"]["a"][1] >= sent_at_term
    # every row the actor sent is applied, once: what the killed learner had not checkpointed and
    # what was sent during the outage came again from the actor's outbox
    end = final["expected_seq"]["a"][1]
    assert counters["gaps"] == 0 and counters["applied_per_actor"]["a"] == end
    unsaved = sent_at_kill - meta["counters"]["applied_per_actor"]["a"]
    again = (tmp_path / "actor.log").read_text().count("again from row")
    print(f"\nkill -9 learner: resumed at v{meta['version']} (it had reached v{v_kill}); 0 transitions lost "
          f"({unsaved} applied after the last checkpoint and those sent during the {restarted - killed:.1f} s "
          f"outage were sent again, {again} time(s)); actor on the new broadcasts {recovered:.2f} s after the restart")
    assert unsaved > 0 and again >= 1


def test_router_restart_reconnects_everyone(tmp_path, endpoint, observe):
    run = "t-router"
    flags = ["-e", endpoint, "--run-id", run]
    router_proc = processes.start(["router", "-l", endpoint], tmp_path / "router1.log")
    try:
        wait_for(lambda: processes.port_open(endpoint), 15, message="router")
        with service("learner", "--out", tmp_path / "l", *flags, log_path=tmp_path / "learner.log"), \
                service("monitor", *flags), service("actor", "--actor-id", "a", *flags):
            obs = observe(endpoint, run)
            wait_for(lambda: obs.applied("a") > 200, 90, message="training under way")
            router_proc.kill()
            router_proc.wait()
            down = time.time()
            time.sleep(1.0)
            router_proc = processes.start(["router", "-l", endpoint], tmp_path / "router2.log")
            wait_for(lambda: processes.port_open(endpoint), 15, message="router back")
            restarted = time.time()
            # a new observer (ours is a test client, not a service): the services came back by themselves
            obs2 = observe(endpoint, run)
            first = wait_for(lambda: obs2.learner, 30, message="learner status again")
            wait_for(lambda: obs2.learner.transitions_applied > first.transitions_applied, 30,
                     message="transitions applied again")
            resumed = time.time()
            wait_for(lambda: obs2.monitor and obs2.monitor.actors_alive == ["a"], 30, message="monitor sees a")
    finally:
        processes.stop(router_proc)
    print(f"\nrouter restart: down {restarted - down:.1f} s; training resumed {resumed - restarted:.2f} s "
          f"after the router was back")
    assert resumed - restarted < 15


@pytest.mark.timeout(300)
def test_a_learner_that_stops_reading_for_longer_than_zenohs_5_s_loses_nothing(tmp_path, endpoint, observe):
    """A learner stalled (here SIGSTOP; on a loaded machine, starved) while transitions keep
    coming: the queues toward it fill and the publisher blocks. zenoh's default closes such a
    link after 5 s, and what its queues held is lost; the services wait a minute."""
    run = "t-stall"
    stream = []
    for payload in recorded_stream(1000, seed=5):    # ~100 MB: more than loopback's buffers hold (32 MB a side here)
        raw = decode(payload)
        stream.append(encode(raw.model_copy(update={"run_id": run})))
    total = sum(len(decode(p)) for p in stream)
    flags = ["-e", endpoint, "--run-id", run]
    with router(endpoint, tmp_path), \
            service("learner", "--out", tmp_path / "l", *flags, log_path=tmp_path / "learner.log") as learner:
        obs = observe(endpoint, run)
        wait_for(lambda: obs.learner, 30, message="learner up")
        publisher = zenoh_client(endpoint)
        import zenoh
        pub = publisher.declare_publisher(keys.transitions(run, "a"), congestion_control=zenoh.CongestionControl.BLOCK,
                                          reliability=zenoh.Reliability.RELIABLE)
        put = [0]

        def send():
            for payload in stream:
                pub.put(payload)
                put[0] += 1
        learner.send_signal(signal.SIGSTOP)
        try:
            sender = threading.Thread(target=send, daemon=True)
            sender.start()
            # wait until the publisher is blocked: no put returned for a second, the stream unsent
            last, since = -1, time.monotonic()
            while time.monotonic() - since < 1.0:
                if put[0] != last:
                    last, since = put[0], time.monotonic()
                time.sleep(0.05)
            blocked_at = put[0]
            assert blocked_at < len(stream), "the stream fit in the buffers: the test would prove nothing"
            time.sleep(6.0)                          # past zenoh's default of 5 s
        finally:
            learner.send_signal(signal.SIGCONT)
        sender.join(120)
        assert not sender.is_alive(), "the publisher is still blocked a minute after the learner woke"
        wait_for(lambda: obs.learner.transitions_applied >= total, 120,
                 message=f"all {total} transitions applied ({obs.learner.transitions_applied})")
        assert obs.learner.transitions_applied == total and obs.learner.gaps == 0
        pub.undeclare()
        publisher.close()
    print(f"\nstalled learner: the publisher blocked after {blocked_at} of {len(stream)} batches for 7 s; "
          f"all {total} transitions applied, 0 gaps")


def _learner_once(tmp_path, endpoint, run, out, *extra):
    """Start a learner, let it broadcast, SIGTERM it: one more checkpoint in ``out``."""
    with service("learner", "--out", out, *extra, "-e", endpoint, "--run-id", run) as proc:
        obs = Observer(endpoint, run)
        try:
            wait_for(lambda: obs.learner, 30, message="learner up")
        finally:
            obs.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0


@pytest.mark.parametrize("damage", ["cut", "flip"])
def test_damaged_checkpoint_is_refused_and_the_previous_kept(tmp_path, endpoint, damage):
    run, out = "t-damage", tmp_path / "l"
    ckpt = out / checkpoint.CHECKPOINT_NAME
    with router(endpoint, tmp_path):
        _learner_once(tmp_path, endpoint, run, out)
        _learner_once(tmp_path, endpoint, run, out, "--resume")     # now there is a previous one too
        previous = checkpoint.previous_path(ckpt)
        good_prev = previous.read_bytes()
        blob = bytearray(ckpt.read_bytes())
        if damage == "cut":
            blob = blob[: len(blob) // 2]
        else:
            blob[len(blob) // 2] ^= 0xFF
        ckpt.write_bytes(bytes(blob))
        proc = subprocess.run([sys.executable, "-m", "services.cli", "learner", "--out", str(out), "--resume",
                               "-e", endpoint, "--run-id", run], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        assert ("cut short" if damage == "cut" else "checksum") in proc.stderr
        assert str(previous) in proc.stderr and "is good" in proc.stderr
        assert ckpt.read_bytes() == bytes(blob) and previous.read_bytes() == good_prev   # nothing touched
        # the previous one resumes, as the message says
        shutil.copy(previous, ckpt)
        _learner_once(tmp_path, endpoint, run, out, "--resume")


def test_learner_refuses_to_overwrite_a_checkpoint(tmp_path, endpoint):
    run, out = "t-overwrite", tmp_path / "l"
    with router(endpoint, tmp_path):
        _learner_once(tmp_path, endpoint, run, out)
    proc = subprocess.run([sys.executable, "-m", "services.cli", "learner", "--out", str(out), "-e", endpoint],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--resume" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.timeout(600)
def assert_a_replay(arrays, stream, sent, algo="q"):
    """The checkpoint is what one learner that never died makes of the stream (its batches as
    first sent, in order): for q its Q-table and codebook bit for bit; for dyna and hindsight,
    whose planning rounds fall where the clock puts them, everything but Q (the codebook, the
    visit counts, the model's counts and sums, hindsight's labels)."""
    from services.learner.core import LearnerSettings, TabularLearner
    replay = TabularLearner(LearnerSettings(algo=algo, seed=0))
    for key in sorted(stream, key=lambda k: k[1]):
        replay.apply(stream[key])
    for actor in {batch.actor_id for batch in stream.values()}:
        replay.drop_actor_episode(actor)      # it stopped before the learner: its last episode never ends
    assert replay.counters.transitions_applied == sent
    expected, _ = replay.state_dict()
    compared = [name for name in expected if algo == "q" or name != "q"]
    assert len(compared) > (2 if algo == "q" else 3), compared
    assert set(arrays) == set(expected)
    for name in compared:
        assert np.array_equal(arrays[name], expected[name], equal_nan=arrays[name].dtype.kind == "f"), name


def first_sent(stream):
    """A subscriber callback keeping each batch as first sent (a resend converts states)."""
    def on_batch(sample):
        batch = decode(sample.payload.to_bytes(), TransitionBatch)
        stream.setdefault((batch.incarnation, batch.first_seq), batch)
    return on_batch


@pytest.mark.timeout(600)
def test_a_killed_actor_restarted_takes_over_its_outbox_and_loses_nothing(tmp_path, endpoint):
    """kill -9 an actor whose rows no learner checkpoint holds yet (the learner is stuck in a
    checkpoint write, then killed too): the actor restarted with the same id and --outbox-dir
    takes its outbox over (same incarnation, numbering on), the resumed learner gets every row
    the dead one had published, none is lost or applied twice, and Q is a replay of the stream."""
    import os
    run = "t-actor-outbox"
    flags = ["-e", endpoint, "--run-id", run]
    out = tmp_path / "l"
    ckpt = out / checkpoint.CHECKPOINT_NAME
    learner_argv = ["learner", "--out", out, "--algo", "q", "--seed", "0", "--checkpoint-every", "1", *flags]
    actor_argv = ["actor", "--actor-id", "a", "--batch-size", "16", "--outbox-dir", tmp_path / "outbox", *flags]
    stream, statuses = {}, []
    with router(endpoint, tmp_path):
        session = zenoh_client(endpoint)
        subs = [session.declare_subscriber(keys.all_transitions(run), first_sent(stream)),
                session.declare_subscriber(keys.learner_status(run), lambda smp: statuses.append(
                    decode(smp.payload.to_bytes(), LearnerStatus)))]
        log1 = tmp_path / "learner-1.log"
        learner = processes.start(learner_argv, log1, env={**os.environ, "ACCH_FAILPOINT": "checkpoint:2"})
        try:
            actor = processes.start(actor_argv, tmp_path / "actor-1.log")
            wait_for(lambda: "failpoint" in log1.read_text() and ckpt.is_file(), 240, message="learner stuck")
            stuck_at = max((k[1] for k in stream), default=0)
            wait_for(lambda: max(k[1] for k in stream) > stuck_at + 64, 60, message="rows the learner lacks")
            actor.kill()
            actor.wait()
            learner.kill()
            learner.wait()
            published = max(k[1] + len(b) for k, b in stream.items())
            learner = processes.start([*learner_argv, "--resume"], tmp_path / "learner-2.log")
            with service(*actor_argv, log_path=tmp_path / "actor-2.log") as actor:
                wait_for(lambda: statuses and statuses[-1].transitions_applied > published + 100, 240,
                         message="the restarted actor's rows applied")
                actor.send_signal(signal.SIGTERM)
                assert actor.wait(120) == 0
            log2 = (tmp_path / "actor-2.log").read_text()
            sent = int(log2.split(" transitions sent")[0].rsplit(" ", 1)[1])
            wait_for(lambda: statuses and statuses[-1].transitions_applied >= sent, 120, message="every row applied")
            learner.send_signal(signal.SIGTERM)
            assert learner.wait(60) == 0
        finally:
            processes.stop(learner)
            for sub in subs:
                sub.undeclare()
            session.close()
    assert "took over its outbox" in log2, log2
    kept = int(log2.split(" of them not yet in a learner checkpoint")[0].rsplit(" ", 1)[1])
    assert kept > 64, log2      # the rows published while the learner was stuck at least
    assert len({inc for inc, _ in stream}) == 1           # one incarnation across both processes
    arrays, meta = checkpoint.load(ckpt)
    counters = meta["counters"]
    assert counters["transitions_applied"] == sent and counters["gaps"] == 0 and sent > published, counters
    assert_a_replay(arrays, stream, sent)
    print(f"\nkill -9 an actor, then its stuck learner: the restarted actor took over its outbox; "
          f"{published} rows published by the dead one, {sent} in all, every one applied once")


def test_an_outbox_folder_it_cannot_take_over_is_one_sentence(tmp_path):
    from services.sim_actor.outbox import Outbox, OutboxError
    folder = tmp_path / "a"
    box, taken = Outbox.open(folder, "r1", "inc-1")
    assert taken is None
    with pytest.raises(OutboxError, match=r"another process \(pid \d+\) keeps the outbox"):
        Outbox.open(folder, "r1", "inc-2")
    batch = decode(recorded_stream(1)[0]).model_copy(update={"run_id": "r1", "incarnation": "inc-1"})
    box.add(batch, {}, 0, "L", encode(batch))
    box.close()
    again, taken = Outbox.open(folder, "r1", "inc-2")
    assert taken.incarnation == "inc-1" and taken.next_seq == batch.first_seq + len(batch) and taken.rows == len(batch)
    again.close()
    with pytest.raises(OutboxError, match="holds run r1's transitions, not run r2's"):
        Outbox.open(folder, "r2", "inc-3")
    (path,) = folder.glob("*.batch")
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(OutboxError, match=f"{path} is damaged .*; move it away to start without it"):
        Outbox.open(folder, "r1", "inc-3")
    # the actor's command says it in one sentence, before it connects to anything
    proc = subprocess.run([sys.executable, "-m", "services.cli", "actor", "--actor-id", "a", "--run-id", "r1",
                           "--outbox-dir", str(tmp_path), "-e", "tcp/127.0.0.1:9"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert f"--outbox-dir: {path} is damaged" in proc.stderr, proc.stderr


@pytest.mark.timeout(600)
@pytest.mark.parametrize("algo", ["q", "dyna", "hindsight"])
def test_a_learner_killed_three_times_loses_no_transition(tmp_path, endpoint, algo):
    """kill -9 the learner three times in one run, each at a failpoint (services/failpoints.py):
    mid-batch, mid-checkpoint-write and in a planning round; restarted with --resume each time.
    At the end every transition the actor generated is applied once (no gaps), and the
    checkpoint is a replay of the actor's stream in one learner that never died: bit for bit for
    q, everything but the planned Q for dyna and hindsight (assert_a_replay)."""
    import os
    run = f"t-exactly-once-{algo}"
    flags = ["-e", endpoint, "--run-id", run]
    out = tmp_path / "l"
    ckpt = out / checkpoint.CHECKPOINT_NAME
    learner_argv = ["learner", "--out", out, "--algo", algo, "--seed", "0", "--checkpoint-every", "1", *flags]
    stream = {}     # (incarnation, first_seq) -> the batch as first sent

    def start(failpoint, name):
        env = {**os.environ, "ACCH_FAILPOINT": failpoint}
        log = tmp_path / f"{name}.log"
        return processes.start([*learner_argv, *([] if name == "learner-1" else ["--resume"])], log, env=env), log
    kills = []
    with router(endpoint, tmp_path):
        session = zenoh_client(endpoint)
        sub = session.declare_subscriber(keys.all_transitions(run), first_sent(stream))
        statuses = []
        s2 = session.declare_subscriber(keys.learner_status(run), lambda smp: statuses.append(
            decode(smp.payload.to_bytes(), LearnerStatus)))
        learner, log = start("apply:40", "learner-1")
        try:
            # the actor runs until stopped, so every learner dies while it sends
            with service("actor", "--actor-id", "a", "--batch-size", "16", *flags,
                         log_path=tmp_path / "actor.log") as actor:
                for k, point in enumerate(("checkpoint:2", "plan:1", "")):
                    wait_for(lambda: "failpoint" in log.read_text() and ckpt.is_file(), 240,
                             message=f"learner {k + 1} at its failpoint")
                    kills.append(log.read_text().split("failpoint ")[1].split(":")[0])
                    learner.kill()
                    learner.wait()
                    learner, log = start(point, f"learner-{k + 2}")
                at_restart = max(stream, key=lambda key: key[1])[1] if stream else 0
                wait_for(lambda: statuses and statuses[-1].transitions_applied > at_restart + 100, 240,
                         message="the last learner caught up and going on")
                actor.send_signal(signal.SIGTERM)
                assert actor.wait(120) == 0
            sent = int((tmp_path / "actor.log").read_text().split(" transitions sent")[0].rsplit(" ", 1)[1])
            wait_for(lambda: statuses and statuses[-1].transitions_applied >= sent, 120, message="every row applied")
            s2.undeclare()
            learner.send_signal(signal.SIGTERM)
            assert learner.wait(60) == 0
        finally:
            processes.stop(learner)
            sub.undeclare()
            session.close()
    assert kills == ["apply", "checkpoint", "plan"]
    arrays, meta = checkpoint.load(ckpt)
    counters = meta["counters"]
    assert counters["transitions_applied"] == sent and counters["gaps"] == 0, counters
    assert counters["applied_per_actor"] == {"a": sent}
    assert_a_replay(arrays, stream, sent, algo)
    again = (tmp_path / "actor.log").read_text().count("again from row")
    print(f"\nkill -9 the {algo} learner 3 times ({', '.join(kills)}): {sent} transitions generated, {sent} applied, "
          f"0 lost, none twice; the actor sent from its outbox again {again} times; "
          f"{'Q' if algo == 'q' else 'the model and counts'} bit-equal to a replay")


@pytest.mark.timeout(500)
def test_train_heals_a_killed_learner_actor_and_router(tmp_path):
    """kill -9 the learner, then an actor, then the router of a running ``acch-servo train``:
    each is started again (the learner from its checkpoint, the actor for the rest of its share),
    one sentence each; train still ends with its checkpoint, and the learner applied every row
    the surviving actor sent."""
    import json
    import os
    out = tmp_path / "run"
    endpoint = f"tcp/127.0.0.1:{processes.free_port()}"
    train = subprocess.Popen([sys.executable, "-m", "services.cli", "train", "--steps", "1200", "--actors", "2",
                              "--no-eval", "--out", str(out), "-l", endpoint, "--run-id", "t-heal",
                              "--learner-arg=--checkpoint-every=1"], cwd=processes.ROOT,
                             stdout=open(tmp_path / "train.log", "w"), stderr=subprocess.STDOUT)
    try:
        applied = lambda: json.loads((out / "status.jsonl").read_text().splitlines()[-1])["transitions_applied"] \
            if (out / "status.jsonl").is_file() and (out / "status.jsonl").read_text().strip() else 0  # noqa: E731
        wait_for(lambda: applied() > 80 and (out / checkpoint.CHECKPOINT_NAME).is_file(), 240,
                 message="training under way, a checkpoint written")
        # the three kills one after the other, each as soon as train has restarted the one
        # before: actors do not wait for a learner, and on a fast day they finish their shares
        # in seconds, so waiting for more progress between kills could outlast the budget
        for k, role in enumerate(("learner", "actor", "router")):
            pids = wait_for(lambda: processes.children_by_role(train.pid).get(role), 30,
                            message=f"a {role} to kill (train: {(tmp_path / 'train.log').read_text()[-500:]})")
            os.kill(sorted(pids)[0], signal.SIGKILL)
            wait_for(lambda: role in (tmp_path / "train.log").read_text().split("exited unexpectedly")[-2]
                     if (tmp_path / "train.log").read_text().count("exited unexpectedly") > k else False, 60,
                     message=f"train restarting the {role}")
        assert train.wait(400) == 0, (tmp_path / "train.log").read_text()[-3000:]
    finally:
        if train.poll() is None:
            train.kill()
    log = (tmp_path / "train.log").read_text()
    assert "learner exited unexpectedly (code -9); restarted from its checkpoint (1 of at most 5 within 60 s" in log, log
    assert "actor-0 exited unexpectedly (code -9); restarted for the rest of its share" in log, log
    assert "router exited unexpectedly (code -9); restarted as it was" in log, log
    _, meta = checkpoint.load(out / checkpoint.CHECKPOINT_NAME)
    assert "train: done" in log and meta["counters"]["gaps"] == 0
    print(f"\ntrain healed: learner, actor and router each killed once and restarted; "
          f"{meta['counters']['transitions_applied']} transitions applied, 0 gaps")


def test_the_outbox_keeps_rows_until_a_checkpoint_and_sends_states_a_new_learner_lacks_as_acchs():
    from services.sim_actor.outbox import Outbox
    stream = [decode(p) for p in recorded_stream(3)]
    acchs = np.random.default_rng(0).dirichlet(np.ones(2100), 40).astype(np.float32)
    box = Outbox(max_bytes=10**9)
    for batch in stream:      # as sent to learner "A", whose checkpoint held 5 states
        batch = batch.model_copy(update={"state": np.arange(len(batch), dtype=np.int32) % 20,
                                         "next_state": (np.arange(len(batch), dtype=np.int32) + 1) % 20})
        box.add(batch, acchs, 5, "A", b"x" * 1000)
    assert box.oldest == 0 and len(box.pending(0)) == 3 and len(box.pending(stream[1].first_seq)) == 2
    same = Outbox.for_learner(box.kept[1], "A")[0]
    assert same is box.kept[1].batch                      # to the same learner: as sent
    other = Outbox.for_learner(box.kept[1], "B")          # to a restarted one: ids >= 5 as their ACCHs
    rows = np.concatenate([b.state for b in other] + [b.next_state for b in other])
    assert rows.max() < 5 and sum(len(b) for b in other) == len(box.kept[1].batch)
    for part in other:
        for ref, original in zip(part.state.tolist(), np.arange(len(part)) % 20):
            if original >= 5:
                assert np.array_equal(part.new_acchs[-ref - 1], acchs[original])
            else:
                assert ref == original
    box.ack(stream[1].first_seq + 1)                      # a checkpoint holding the first batch only
    assert box.oldest == stream[1].first_seq and box.bytes < 3000 + 3 * 20 * 8400
    box.ack(10**6)
    assert box.oldest is None and box.bytes == 0 and not box.full


@pytest.mark.timeout(300)
def test_a_full_outbox_pauses_the_actor_until_a_checkpoint_makes_room(tmp_path, endpoint, observe):
    """An outbox of 0.1 MB fills in a second; the actor says so, pauses (counted in its
    summaries), goes on after each learner checkpoint, and every row it sent is applied."""
    run = "t-outbox"
    flags = ["-e", endpoint, "--run-id", run]
    with router(endpoint, tmp_path), service("learner", "--out", tmp_path / "l", "--checkpoint-every", "1", *flags):
        obs = observe(endpoint, run)
        summaries = []
        sub = obs.session.declare_subscriber(keys.all_episodes(run), lambda s: summaries.append(
            decode(s.payload.to_bytes())))
        try:
            with service("actor", "--actor-id", "a", "--episodes", "1", "--outbox-mb", "0.1", *flags,
                         log_path=tmp_path / "actor.log") as actor:
                assert actor.wait(240) == 0
            wait_for(lambda: obs.learner and obs.applied("a") >= summaries[-1].transitions_sent, 30,
                     message="every row applied")
        finally:
            sub.undeclare()
    log = (tmp_path / "actor.log").read_text()
    assert "outbox full" in log and summaries[-1].outbox_waits >= 1, log
    assert obs.learner.gaps == 0 and obs.applied("a") == summaries[-1].transitions_sent
    print(f"\nfull outbox: the actor paused {summaries[-1].outbox_waits} times, every one of its "
          f"{summaries[-1].transitions_sent} rows applied")
