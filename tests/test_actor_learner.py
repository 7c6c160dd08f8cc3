"""Actor-learner over Zenoh: real router, learner, actor and monitor processes on loopback."""

import json
import re
import signal
import shlex
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest

from conftest import ROOT, router, service, wait_for, zenoh_client
from protocol import keys
from protocol.messages import CodebookUpdate, LearnerStatus, ProtocolError, TransitionBatch, decode, encode
from services.learner import checkpoint
from services.learner.core import LearnerSettings, TabularLearner
from services.monitor.jsonl import read_lines


def test_short_train_with_two_actors(short_run):
    out = short_run
    arrays, meta = checkpoint.load(out / "checkpoint.msgpack")
    episodes = read_lines(out / "episodes.jsonl")
    assert len(episodes) == 8
    by_actor = {}
    for e in episodes:
        by_actor.setdefault(e["actor_id"], []).append(e)
    assert set(by_actor) == {"0", "1"}
    # the Q version grew, and both actors acted with versions >= 1
    assert meta["version"] > 1
    assert all(max(e["policy_version"] for e in eps) >= 1 for eps in by_actor.values())
    # every transition an actor reports sending was applied
    applied = meta["counters"]["applied_per_actor"]
    for actor, eps in by_actor.items():
        assert applied[actor] == max(e["transitions_sent"] for e in eps)
    # nothing lost; rows received twice only where an actor sent them again (a learner that did not
    # move on for RESEND_AFTER_S, as a loaded machine can stall it), and those skipped (applied == sent)
    resent = sum(int(n) for log in (out / "logs").glob("actor-*.log")
                 for n in re.findall(r"sent (\d+) transitions again", log.read_text()))
    assert meta["counters"]["gaps"] == 0 and meta["counters"]["duplicates"] <= resent
    # a row per state and commanded elevation (the default's states know it: services/acch/codebook.py)
    assert arrays["q"].shape == (arrays["codebook"].shape[0] * 19, 5) and arrays["codebook"].shape[1] == 2100
    # actors cover different rolls: actor k takes roll mod 2 == k
    for actor, eps in by_actor.items():
        assert all(int(e["object_roll_deg"]) % 2 == int(actor) for e in eps)


def recorded_stream(n_batches=12, seed=0):
    """A transition stream as an actor would send it: new states by ACCH, then by id."""
    rng = np.random.default_rng(seed)
    protos = rng.random((20, 2100)).astype(np.float32)
    protos /= protos.sum(1, keepdims=True)
    batches, seq = [], 0
    for b in range(n_batches):
        n = 16
        states = rng.integers(0, 20, n + 1)
        # refer to every state by its ACCH (the learner matches or adds), deterministic order
        ref_of, rows = {}, []
        for s in states.tolist():
            if s not in ref_of:
                rows.append(protos[s])
                ref_of[s] = -len(rows)
        ids = np.array([ref_of[s] for s in states.tolist()], np.int32)
        batches.append(TransitionBatch(
            run_id="t-stream", actor_id="a", incarnation="x", first_seq=seq,
            episode_id=np.full(n, b, np.int64), step=np.arange(n, dtype=np.int32), state=ids[:-1],
            action=rng.integers(0, 5, n).astype(np.int8), reward=rng.normal(0, 1, n).astype(np.float32),
            next_state=ids[1:], terminated=np.r_[np.zeros(n - 1, bool), [True]],
            truncated=np.zeros(n, bool), policy_version=np.zeros(n, np.int64),
            new_acchs=np.array(rows, np.float32)))
        seq += n
    return [encode(b) for b in batches]


def test_same_stream_in_process_and_through_zenoh(tmp_path, endpoint):
    stream = recorded_stream()
    local = TabularLearner(LearnerSettings(algo="q", seed=3))   # dyna plans on a clock: not replayable
    for payload in stream:
        local.apply(decode(payload))
    out = tmp_path / "learner"
    with router(endpoint, tmp_path):
        with service("learner", "--out", out, "--algo", "q", "--seed", 3, "-e", endpoint, "--run-id", "t-stream",
                     log_path=tmp_path / "learner.log") as learner:
            session = zenoh_client(endpoint)
            try:
                import zenoh
                statuses = []
                sub = session.declare_subscriber(keys.learner_status("t-stream"),
                                                 lambda s: statuses.append(s.payload.to_bytes()))
                wait_for(lambda: statuses, 20, message="learner status")
                pub = session.declare_publisher(keys.transitions("t-stream", "a"),
                                                congestion_control=zenoh.CongestionControl.BLOCK)
                for payload in stream:
                    pub.put(payload)
                total = sum(len(decode(p)) for p in stream)
                wait_for(lambda: decode(statuses[-1], LearnerStatus).transitions_applied == total, 20,
                         message="all transitions applied")
                sub.undeclare()
            finally:
                session.close()
            learner.send_signal(signal.SIGTERM)
            learner.wait(30)
    arrays, meta = checkpoint.load(out / "checkpoint.msgpack")
    np.testing.assert_array_equal(arrays["q"], local.q)
    np.testing.assert_array_equal(arrays["codebook"], local.codebook.acchs)


def test_plain_zenoh_session_decodes_qtable_with_msgpack_alone(tmp_path, endpoint):
    import zenoh
    with router(endpoint, tmp_path):
        with service("learner", "--out", tmp_path / "l", "-e", endpoint, "--run-id", "t-plain"):
            session = zenoh_client(endpoint)
            try:
                # a late joiner asks the queryable; an empty table is a valid snapshot
                replies = wait_for(lambda: [r for r in session.get("acchservo/t-plain/qtable", timeout=2.0)
                                            if r.ok is not None], 20, message="snapshot reply")
                msg = msgpack.unpackb(replies[0].ok.payload.to_bytes())
                q = np.frombuffer(msg["q"]["data"], dtype=msg["q"]["dtype"]).reshape(msg["q"]["shape"])
                assert msg["schema"] == 2 and msg["run_id"] == "t-plain" and q.shape == (msg["n_states"], 5)
                assert msg["base_version"] == -1 and msg["parts"] == 1
                # and the broadcast, once transitions arrive
                received = []
                sub = session.declare_subscriber("acchservo/t-plain/qtable",
                                                 lambda s: received.append(s.payload.to_bytes()))
                time.sleep(0.5)
                pub = session.declare_publisher("acchservo/t-plain/transitions/a",
                                                congestion_control=zenoh.CongestionControl.BLOCK)
                stream = recorded_stream(2)
                for payload in stream:
                    raw = msgpack.unpackb(payload)
                    raw["run_id"] = "t-plain"
                    pub.put(msgpack.packb(raw, use_bin_type=True))
                wait_for(lambda: received, 20, message="a Q broadcast")
                msg = msgpack.unpackb(received[-1])
                q = np.frombuffer(msg["q"]["data"], dtype=msg["q"]["dtype"]).reshape(msg["q"]["shape"])
                rows = np.frombuffer(msg["rows"]["data"], dtype=msg["rows"]["dtype"])
                assert msg["version"] >= 1 and msg["n_states"] > 0 and np.isfinite(q).all()
                assert q.shape == (len(rows), 5) and msg["base_version"] == msg["version"] - 1   # a delta
                sub.undeclare()
            finally:
                session.close()


def test_learner_counts_gaps_duplicates_and_bad_batches():
    learner = TabularLearner(LearnerSettings())
    stream = [decode(p) for p in recorded_stream(3)]
    learner.apply(stream[0])
    assert learner.apply(stream[0]) == 0 and learner.counters.duplicates == len(stream[0])
    with pytest.raises(ProtocolError) as info:       # rows ahead of the expected: the actor sends them again
        learner.apply(stream[2])
    assert info.value.reason == "ahead" and learner.counters.transitions_applied == len(stream[0])
    # the actor no longer keeps stream[1] (its outbox's oldest row is stream[2]'s first): lost, counted
    learner.apply(stream[2].model_copy(update={"oldest_kept": stream[2].first_seq}))
    assert learner.counters.gaps == len(stream[1])
    bad = stream[1].model_copy(update={"state": np.full(len(stream[1]), 999, np.int32),
                                       "first_seq": 10_000, "oldest_kept": 10_000})
    with pytest.raises(ProtocolError) as info:
        learner.apply(bad)
    assert info.value.reason == "state_out_of_range"


def test_q_learning_update_matches_the_paper():
    learner = TabularLearner(LearnerSettings(algo="q", alpha=0.5, gamma=0.9, q_init_scale=0.0))
    a, b = np.zeros(2100, np.float32), np.zeros(2100, np.float32)
    a[10], b[20] = 1, 1   # two different colour pairs (cross-colour bins)
    def batch(seq, state, action, reward, nxt, terminated, truncated, rows):
        return TransitionBatch(run_id="r", actor_id="x", first_seq=seq, episode_id=np.zeros(1, np.int64),
                               step=np.zeros(1, np.int32), state=np.array([state], np.int32),
                               action=np.array([action], np.int8), reward=np.array([reward], np.float32),
                               next_state=np.array([nxt], np.int32), terminated=np.array([terminated]),
                               truncated=np.array([truncated]), policy_version=np.zeros(1, np.int64),
                               new_acchs=np.array(rows, np.float32).reshape(len(rows), 2100))
    learner.apply(batch(0, -1, 2, 1.0, -2, True, False, [a, b]))      # terminal: no bootstrap
    assert learner.q[0, 2] == pytest.approx(0.5)
    learner.q[1] = [0, 0, 2.0, 0, 0]
    learner.apply(batch(1, 0, 2, 0.0, 1, False, True, []))           # truncated: bootstrap
    assert learner.q[0, 2] == pytest.approx(0.5 + 0.5 * (0.9 * 2.0 - 0.5))


def test_monte_carlo_is_every_visit_from_complete_episodes():
    learner = TabularLearner(LearnerSettings(algo="mc", gamma=0.5, q_init_scale=0.0, mc_alpha=0.0))
    s = np.zeros((1, 2100), np.float32)
    s[0, 10] = 1
    rows = dict(run_id="r", actor_id="x", incarnation="", episode_id=np.zeros(3, np.int64),
                step=np.arange(3, dtype=np.int32), state=np.array([-1, -1, -1], np.int32),
                action=np.array([1, 1, 1], np.int8), reward=np.array([0, 0, 1], np.float32),
                next_state=np.array([-1, -1, -1], np.int32), truncated=np.zeros(3, bool),
                policy_version=np.zeros(3, np.int64), new_acchs=s)
    learner.apply(TransitionBatch(first_seq=0, terminated=np.array([False, False, False]),
                                  **{**rows, "reward": np.zeros(3, np.float32)}))
    assert learner.q[0, 1] == 0.0          # the episode has not ended yet
    learner.apply(TransitionBatch(first_seq=3, terminated=np.array([False, False, True]),
                                  **{**rows, "state": np.array([0, 0, 0], np.int32),
                                     "next_state": np.array([0, 0, 0], np.int32),
                                     "new_acchs": np.zeros((0, 2100), np.float32)}))
    # six visits of (s, 1), one reward at the end: every visit's return, averaged
    returns = [0.5 ** (5 - t) for t in range(6)]
    assert learner.q[0, 1] == pytest.approx(np.mean(returns))
    assert learner.visits[0, 1] == 6


def test_dyna_planning_solves_the_learned_model():
    """Two states: from 0, action 2 reaches 1 (then 1's action 2 ends with +1), action 0 ends
    with -1 half the time and stays otherwise. Planning must give the model's exact values."""
    learner = TabularLearner(LearnerSettings(algo="dyna", gamma=0.9, q_init_scale=0.0,
                                             plan_sweeps=500, plan_tol=1e-12))
    a, b = np.zeros(2100, np.float32), np.zeros(2100, np.float32)
    a[10], b[20] = 1, 1
    rows = [(0, 2, 0.0, 1, False), (1, 2, 1.0, 1, True), (0, 0, -1.0, 0, True), (0, 0, 0.0, 0, False)]
    state, action, reward, nxt, term = (np.array(c) for c in zip(*rows))
    n = len(rows)
    learner.apply(TransitionBatch(
        run_id="r", actor_id="x", first_seq=0, episode_id=np.zeros(n, np.int64), step=np.arange(n, dtype=np.int32),
        state=np.where(state == 0, -1, -2).astype(np.int32), action=action.astype(np.int8),
        reward=reward.astype(np.float32), next_state=np.where(nxt == 0, -1, -2).astype(np.int32),
        terminated=term.astype(bool), truncated=np.zeros(n, bool), policy_version=np.zeros(n, np.int64),
        new_acchs=np.array([a, b])))
    assert learner.plan() > 1
    q0_2 = 0.9 * 1.0
    assert learner.q[1, 2] == pytest.approx(1.0)
    assert learner.q[0, 2] == pytest.approx(q0_2)
    assert learner.q[0, 0] == pytest.approx(0.5 * -1.0 + 0.5 * 0.9 * q0_2)   # expected backup
    assert learner.q[0, 1] == 0.0                                          # never tried: untouched


def test_each_rule_gets_its_defaults_and_the_checkpoint_says_them():
    """Unset settings take the rule's ALGO_DEFAULTS; set ones stay; settings are in the checkpoint."""
    assert LearnerSettings(algo="q").gamma == 0.9 and LearnerSettings(algo="dyna").gamma == 0.98
    assert LearnerSettings(algo="mc").mc_alpha == 0.1 and LearnerSettings(algo="mc", mc_alpha=0).mc_alpha == 0
    assert LearnerSettings(algo="q", gamma=0.98, inherit_q=False).model_dump()["gamma"] == 0.98
    assert all(LearnerSettings(algo=a).inherit_q for a in ("dyna", "q", "mc"))
    _, meta = TabularLearner(LearnerSettings(algo="q")).state_dict()
    assert meta["settings"]["gamma"] == 0.9 and meta["settings"]["q_order"] == "online"


def test_step_cost_defaults_keep_the_papers_rewards_for_the_baselines():
    from services.task import DEFAULT_STEP_COST, PAPER_REWARDS, Rewards, default_step_cost
    assert default_step_cost("dyna") == DEFAULT_STEP_COST == Rewards().step_cost == 0.03
    assert default_step_cost("q") == default_step_cost("mc") == PAPER_REWARDS.step_cost == 0.0


def test_the_learner_learns_from_the_rewards_as_sent():
    """No offset of its own: a reward of r in the batch is the r of the update."""
    learner = TabularLearner(LearnerSettings(algo="q", alpha=1.0, q_init_scale=0.0))
    batch = decode(recorded_stream(1)[0])
    learner.apply(batch)
    last = len(batch) - 1      # terminal row: Q(s, a) = r exactly with alpha 1
    s, a = learner.codebook.classify(batch.new_acchs[-batch.state[last] - 1])[0], batch.action[last]
    assert learner.q[s, a] == pytest.approx(float(batch.reward[last]))


def test_codebook_budget_bounds_states_and_replicas_follow_it():
    from services.acch import Codebook
    from services.sim_actor.replica import Replica

    rng = np.random.default_rng(0)
    rows = rng.dirichlet(np.ones(2100) * 0.05, 12).astype(np.float32)
    book = Codebook(2100, threshold=1e-6, budget=5)
    ids = [book.lookup_or_add(r)[0] for r in rows]
    assert len(book) == 5 and ids[:5] == [0, 1, 2, 3, 4]
    assert all(0 <= i < 5 for i in ids[5:])            # full: the nearest state, however far
    replica = Replica("r", 2100)
    replica.on_codebook(encode(CodebookUpdate(run_id="r", first_id=0, acchs=book.acchs, total=5,
                                              metric=book.metric, threshold=1e-6, budget=5)))
    assert not replica.needs_codebook
    assert replica.codebook.budget == 5 and replica.codebook.threshold == 1e-6
    assert [replica.state_id(r)[0] for r in rows] == [book.classify(r)[0] for r in rows]


def test_eval_writes_report_and_figures(short_run, tmp_path):
    import cv2
    out = tmp_path / "eval"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--checkpoint",
                           str(short_run / "checkpoint.msgpack"), "--out", str(out), "--rolls", "0:360:45",
                           "--workers", "2"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads((out / "eval.json").read_text())
    for field in ("mean_error_deg", "median_error_deg", "p95_error_deg", "max_error_deg", "mean_error_360_deg",
                  "success_rate", "reached_top_rate", "mean_steps", "config", "checkpoint", "per_roll"):
        assert field in report
    assert [r["object_roll_deg"] for r in report["per_roll"]] == [0, 45, 90, 135, 180, 225, 270, 315]
    for r in report["per_roll"]:
        assert set(r) == {"object_roll_deg", "final_roll_deg", "error_deg", "error_360_deg", "outcome", "steps",
                          "position_error_mm", "placement_offset_mm", "fine_steps"}
        assert 0 <= r["error_deg"] <= 90 and 0 <= r["error_360_deg"] <= 180 and r["position_error_mm"] >= 0
        assert r["outcome"] in ("goal", "crash", "timeout") and r["steps"] >= 1
    assert report["mean_error_deg"] == pytest.approx(np.mean([r["error_deg"] for r in report["per_roll"]]))
    assert cv2.imread(str(out / "roll_errors.png")).shape == (360, 800, 3)
    assert cv2.imread(str(out / "grasp_errors.png")) is not None
    assert cv2.imread(str(out / "q_values_action3.png")).shape == (460, 560, 3)
    assert cv2.imread(str(short_run / "learning_curve.png")).shape == (550, 800, 3)


@pytest.mark.parametrize("argv,message", [
    (["--rolls", "10:5:1"], "STOP > START"),
    (["--rolls", "a:b"], "START:STOP:STEP"),
    (["--workers", "0"], "--workers"),
])
def test_eval_bad_flags_are_one_sentence(tmp_path, argv, message):
    proc = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--checkpoint", str(tmp_path / "none"),
                           "--out", str(tmp_path / "o"), *argv], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr


def test_eval_missing_checkpoint_is_one_sentence(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--checkpoint", str(tmp_path / "none"),
                           "--out", str(tmp_path / "o")], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 2 and "does not exist" in proc.stderr and "Traceback" not in proc.stderr


def test_monitor_tracks_actors_leaving_and_joining(tmp_path, endpoint):
    from protocol.messages import MonitorStatus
    run = "t-alive"
    flags = ["-e", endpoint, "--run-id", run]
    with router(endpoint, tmp_path), service("learner", "--out", tmp_path / "l", *flags), \
            service("monitor", "--out", tmp_path / "m", *flags, log_path=tmp_path / "monitor.log"):
        session = zenoh_client(endpoint)
        statuses = []
        sub = session.declare_subscriber(keys.monitor_status(run), lambda s: statuses.append(
            decode(s.payload.to_bytes(), MonitorStatus)))
        try:
            alive = lambda: statuses[-1].actors_alive if statuses else None  # noqa: E731
            with service("actor", "--actor-id", "a", *flags) as actor:
                wait_for(lambda: alive() == ["a"], 60, message="actor a alive")
                actor.send_signal(signal.SIGTERM)
                actor.wait(30)
            wait_for(lambda: alive() == [], 10, message="actor a gone")
            with service("actor", "--actor-id", "b", *flags):
                wait_for(lambda: alive() == ["b"], 60, message="actor b alive")
                watch = subprocess.run([sys.executable, "-m", "services.cli", "watch", "--once", *flags],
                                       cwd=ROOT, capture_output=True, text=True, timeout=60)
                assert watch.returncode == 0 and f"run {run}" in watch.stdout and "actors alive: b" in watch.stdout
        finally:
            sub.undeclare()
            session.close()


def test_the_monitor_logs_rotate_and_stay_bounded(tmp_path):
    from services.monitor.jsonl import RotatingJsonl
    log = RotatingJsonl(tmp_path / "status.jsonl", max_bytes=1000, keep=2)
    for k in range(200):
        log.write(json.dumps({"k": k, "pad": "x" * 80}))
    log.close()
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["status.jsonl", "status.jsonl.1", "status.jsonl.2"]
    assert all(p.stat().st_size <= 1000 for p in tmp_path.iterdir())
    ks = [r["k"] for r in read_lines(tmp_path / "status.jsonl")]
    assert ks == list(range(ks[0], 200)) and ks[0] > 150          # the newest, in order, none twice
    again = RotatingJsonl(tmp_path / "status.jsonl", max_bytes=1000, keep=2)   # a restarted monitor appends
    again.write(json.dumps({"k": 200}))
    again.close()
    assert read_lines(tmp_path / "status.jsonl")[-1] == {"k": 200}


def test_auto_actors_share_the_rolls_among_themselves(tmp_path, endpoint):
    """Replicas started alike (compose --scale) split the rolls by their live peers."""
    run = "t-auto"
    flags = ["-e", endpoint, "--run-id", run]
    actor = ["actor", "--actor-index", "auto", "--episodes", "20", *flags]
    with router(endpoint, tmp_path), service("learner", "--out", tmp_path / "l", *flags), \
            service("monitor", "--out", tmp_path / "m", "--log-mb", "0.02", *flags):   # logs rotate at 20 kB
        # the monitor's first status line comes after its subscribers: from then on no summary is missed
        wait_for(lambda: (tmp_path / "m" / "status.jsonl").is_file() and (tmp_path / "m" / "status.jsonl").stat().st_size,
                 120, message="the monitor up")
        with service(*actor, log_path=tmp_path / "a1.log") as a1, service(*actor, log_path=tmp_path / "a2.log") as a2:
            assert a1.wait(180) == 0 and a2.wait(180) == 0
        wait_for(lambda: len(read_lines(tmp_path / "m" / "episodes.jsonl")) >= 40, 20, message="40 episodes")
    assert (tmp_path / "m" / "episodes.jsonl.1").is_file()
    by_actor = {}
    for e in read_lines(tmp_path / "m" / "episodes.jsonl"):      # the rotated files too, oldest first
        by_actor.setdefault(e["actor_id"], []).append(e)
    assert len(by_actor) == 2 and all(len(r) == 20 for r in by_actor.values())
    # every episode's roll is in the share its actor held then (events, not times: the summary
    # says which), and once both were up, actor k of 2 took the rolls r with r mod 2 == k
    for episodes in by_actor.values():
        assert all(int(e["object_roll_deg"]) % e["shard_count"] == e["shard_index"] for e in episodes)
    halves = [{e["shard_index"] for e in episodes if e["shard_count"] == 2} for episodes in by_actor.values()]
    assert all(len(h) == 1 for h in halves) and halves[0] != halves[1], by_actor
    assert "now actor" in (tmp_path / "a1.log").read_text()


def test_learner_resume_continues_versions_and_counters(tmp_path, endpoint):
    import zenoh
    run, out = "t-resume", tmp_path / "learner"
    stream = recorded_stream(6)
    first, second = stream[:3], stream[3:]

    def feed(payloads, expect_applied):
        session = zenoh_client(endpoint)
        try:
            statuses = []
            sub = session.declare_subscriber(keys.learner_status(run), lambda s: statuses.append(
                decode(s.payload.to_bytes(), LearnerStatus)))
            wait_for(lambda: statuses, 20, message="learner status")
            pub = session.declare_publisher(keys.transitions(run, "a"), congestion_control=zenoh.CongestionControl.BLOCK)
            for payload in payloads:
                raw = msgpack.unpackb(payload)
                raw["run_id"] = run
                pub.put(msgpack.packb(raw, use_bin_type=True))
            wait_for(lambda: statuses[-1].transitions_applied == expect_applied, 20, message="applied")
            sub.undeclare()
            return statuses[-1]
        finally:
            session.close()
    n_first = sum(len(decode(p)) for p in first)
    n_all = sum(len(decode(p)) for p in stream)
    with router(endpoint, tmp_path):
        with service("learner", "--out", out, "-e", endpoint, "--run-id", run) as learner:
            before = feed(first, n_first)
            learner.send_signal(signal.SIGTERM)
            learner.wait(30)
        _, meta = checkpoint.load(out / "checkpoint.msgpack")
        assert meta["counters"]["transitions_applied"] == n_first
        with service("learner", "--out", out, "--resume", "-e", endpoint, "--run-id", run):
            after = feed(second, n_all)
    assert after.version > before.version and after.version > meta["version"]
    assert after.gaps == 0 and after.duplicates == 0


def test_router_on_a_port_in_use_is_one_sentence(tmp_path):
    import socket
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = subprocess.run([sys.executable, "-m", "services.cli", "router", "-l", f"tcp/127.0.0.1:{port}"],
                              cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "the port is in use" in proc.stderr and "Traceback" not in proc.stderr


def test_learner_resume_without_checkpoint_is_one_sentence(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "services.cli", "learner", "--out", str(tmp_path), "--resume"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "no checkpoint" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("module", ["services.router", "services.learner", "services.sim_actor", "services.monitor"])
def test_each_service_runs_as_a_module(module):
    proc = subprocess.run([sys.executable, "-m", module, "--help"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0 and "--run-id" in proc.stdout and "--connect" in proc.stdout


# the command line  =>  what its one sentence says
BAD_FLAGS = """
actor --actor-index 3 --actors 2  =>  below the actor count
actor --actor-index first  =>  integer or 'auto'
actor -e tcp/127.0.0.1:99999  =>  port in 0..65535
actor --episodes -1  =>  --episodes
actor --noise-deg -1  =>  --noise-deg
actor -e nonsense  =>  is not a zenoh locator
actor --run-id a/b  =>  run id 'a/b'
actor -c missing.json5  =>  does not exist
actor --light-randomize 2:1:1 --run-id x  =>  --light-randomize
actor --camera-randomize always --run-id x  =>  --camera-randomize
learner --out x --alpha 2  =>  alpha
learner --out x --state-budget -1  =>  --state-budget: Input should be greater than or equal to 1
learner --out x --checkpoint-every 0  =>  --checkpoint-every
learner --out x --inherit-q maybe  =>  must be on or off
learner --out x --state-metric l2  =>  --state-metric: invalid choice
learner --out x --q-order sideways  =>  --q-order: invalid choice
learner --out x --gamma 1.5  =>  --gamma
learner --out x --mc-alpha -0.1  =>  --mc-alpha
train --episodes 0  =>  --episodes
train --minutes -5  =>  --minutes must be > 0
train --eval-rolls 0:360  =>  --eval-rolls '0:360' must be START:STOP:STEP
train --step-cost 2  =>  --step-cost must lie in 0..1
train --steps 0  =>  --steps must be >= 1
train --light-randomize 0.35:1.6  =>  --light-randomize: the light range must be LOW:HIGH:RATIO
train --light-randomize 0.01:1:1.5  =>  --light-randomize: the light range needs
train --steps 100 --episodes 5  =>  not allowed with argument
train --light-randomize sometimes  =>  --light-randomize: the light range must be LOW:HIGH:RATIO
monitor --window 0  =>  --window: Input should be greater than or equal to 1
"""


@pytest.mark.parametrize("argv,message", [(shlex.split(argv), message) for argv, message in
                                          (line.split("  =>  ") for line in BAD_FLAGS.strip().splitlines())])
def test_bad_flags_are_one_sentence(argv, message, tmp_path):
    """Every flag is checked at start-up: one sentence, exit status 2, no traceback."""
    proc = subprocess.run([sys.executable, "-m", "services.cli", *argv], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and "Traceback" not in proc.stderr


def test_state_dict_round_trip_continues_exactly():
    """A learner restored from state_dict() applies the rest of a stream as the original does."""
    stream = [decode(p) for p in recorded_stream(6)]
    for algo in ("dyna", "q", "mc"):
        original = TabularLearner(LearnerSettings(algo=algo, seed=1))
        for batch in stream[:3]:
            original.apply(batch)
        arrays, meta = original.state_dict()
        restored = TabularLearner(LearnerSettings(algo=algo, seed=1))
        restored.load_state_dict(arrays, {**meta, "version": 0})
        assert restored.counters == original.counters and restored.palette == original.palette
        for batch in stream[3:]:
            original.apply(batch)
            restored.apply(batch)
        np.testing.assert_array_equal(restored.q, original.q)
        np.testing.assert_array_equal(restored.codebook.acchs, original.codebook.acchs)
        assert restored.counters == original.counters
        with pytest.raises(ValueError, match="--algo"):
            TabularLearner(LearnerSettings(algo="q" if algo != "q" else "mc")).load_state_dict(arrays, meta)


def test_learner_refuses_batches_of_another_palette_or_step_cost_and_changes_nothing():
    learner = TabularLearner(LearnerSettings(algo="q"))
    stream = [decode(p) for p in recorded_stream(3)]
    learner.apply(stream[0].model_copy(update={"palette": "aaaa", "step_cost": 0.03}))
    before = (learner.q.copy(), learner.codebook.size, learner.counters.model_copy(deep=True))
    for update, reason in (({"palette": "bbbb", "step_cost": 0.03}, "palette_mismatch"),
                           ({"palette": "aaaa", "step_cost": 0.0}, "task_mismatch")):
        with pytest.raises(ProtocolError) as info:
            learner.apply(stream[1].model_copy(update=update))
        assert info.value.reason == reason
    np.testing.assert_array_equal(learner.q, before[0])
    assert learner.codebook.size == before[1] and learner.counters == before[2]
    assert learner.state_dict()[1]["palette"] == "aaaa" and learner.state_dict()[1]["step_cost"] == 0.03


def test_a_refused_batch_adds_no_state():
    """Ids in [size, size + new rows) are refused before a new ACCH joins the codebook."""
    learner = TabularLearner(LearnerSettings(algo="q"))
    batch = decode(recorded_stream(1)[0])
    n_new = batch.new_acchs.shape[0]
    bad = batch.model_copy(update={"next_state": np.full(len(batch), n_new - 1, np.int32)})
    with pytest.raises(ProtocolError) as info:
        learner.apply(bad)
    assert info.value.reason == "state_out_of_range"
    assert learner.codebook.size == 0 and learner.counters.transitions_applied == 0


def test_rejection_reasons_are_raised_by_name():
    """Every way decode refuses names one of REASONS, whatever the error's wording."""
    from protocol.messages import REASONS
    good = msgpack.unpackb(recorded_stream(1)[0])
    cases = {"non_finite": {"reward": {**good["reward"], "data": np.full(len(good["reward"]["data"]) // 4, np.nan,
                                                                       np.float32).tobytes()}},
             "out_of_range": {"first_seq": -1},
             "type": {"episode_id": {"dtype": [1], "shape": [1], "data": b""}},
             "shape": {"step": {**good["step"], "shape": [1]}}}
    for reason, change in cases.items():
        with pytest.raises(ProtocolError) as info:
            decode(msgpack.packb({**good, **change}, use_bin_type=True))
        assert info.value.reason == reason and reason in REASONS
    with pytest.raises(ProtocolError) as info:
        decode(msgpack.packb({**good, "kind": {"a": 1}}, use_bin_type=True))
    assert info.value.reason == "wrong_kind"


def test_eval_refuses_a_checkpoint_of_another_palette(tmp_path):
    rng = np.random.default_rng(0)
    acchs = rng.dirichlet(np.ones(2100), 2).astype(np.float32)
    path = tmp_path / "checkpoint.msgpack"
    checkpoint.save(path, {"codebook": acchs, "q": np.zeros((2, 5), np.float32), "visits": np.zeros((2, 5), np.int64)},
                    {"settings": LearnerSettings().model_dump(), "version": 1, "palette": "0123456789abcdef"})
    proc = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--checkpoint", str(path),
                           "--out", str(tmp_path / "o"), "--rolls", "0:10:5"], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2 and "palette 0123456789abcdef" in proc.stderr and "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1


def test_constant_alpha_monte_carlo_forgets_old_returns():
    """--mc-alpha: Q moves a fixed fraction toward each return instead of averaging them all."""
    learner = TabularLearner(LearnerSettings(algo="mc", gamma=1.0, q_init_scale=0.0, mc_alpha=0.5))
    s = np.zeros((1, 2100), np.float32)
    s[0, 10] = 1
    for k, reward in enumerate((1.0, -1.0)):
        learner.apply(TransitionBatch(
            run_id="r", actor_id="x", first_seq=k, episode_id=np.array([k], np.int64), step=np.zeros(1, np.int32),
            state=np.array([-1 if k == 0 else 0], np.int32), action=np.array([2], np.int8),
            reward=np.array([reward], np.float32), next_state=np.array([-1 if k == 0 else 0], np.int32),
            terminated=np.array([True]), truncated=np.zeros(1, bool), policy_version=np.zeros(1, np.int64),
            new_acchs=s if k == 0 else np.zeros((0, 2100), np.float32)))
    assert learner.q[0, 2] == pytest.approx(0.5 * (0.5 * 1.0) + 0.5 * -1.0)   # 1/N would give 0.0


def test_backward_q_learning_carries_the_final_reward_to_the_start_in_one_episode():
    """--q-order backward: the paper's update, once per transition, last step first, when the
    episode ends; online order moves the start's value only one step a visit."""
    def episode_batch(first_seq):
        chain = np.zeros((4, 2100), np.float32)
        chain[np.arange(4), 10 + np.arange(4) * 30] = 1    # four colour pairs: states 0 -> 1 -> 2 -> 3
        new = first_seq == 0
        return TransitionBatch(
            run_id="r", actor_id="x", first_seq=first_seq, episode_id=np.full(3, first_seq, np.int64),
            step=np.arange(3, dtype=np.int32), state=np.array([-1, -2, -3] if new else [0, 1, 2], np.int32),
            action=np.full(3, 2, np.int8), reward=np.array([0, 0, 1], np.float32),
            next_state=np.array([-2, -3, -4] if new else [1, 2, 3], np.int32),
            terminated=np.array([False, False, True]), truncated=np.zeros(3, bool),
            policy_version=np.zeros(3, np.int64), new_acchs=chain if new else np.zeros((0, 2100), np.float32))
    learners = {order: TabularLearner(LearnerSettings(algo="q", alpha=0.5, gamma=0.9, q_init_scale=0.0,
                                                      q_order=order)) for order in ("online", "backward")}
    for learner in learners.values():
        learner.apply(episode_batch(0))
    assert learners["online"].q[0, 2] == 0.0                       # the reward is two steps away
    assert learners["backward"].q[:3, 2] == pytest.approx([0.5 * 0.9 * 0.5 * 0.9 * 0.5, 0.5 * 0.9 * 0.5, 0.5])
    unfinished = TabularLearner(LearnerSettings(algo="q", alpha=0.5, gamma=0.9, q_init_scale=0.0, q_order="backward"))
    unfinished.apply(episode_batch(0).model_copy(update={"terminated": np.zeros(3, bool)}))
    assert not unfinished.q.any()                                  # nothing until the episode ends
