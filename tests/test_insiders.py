"""Inside a secured run: an insider holding one actor's login and key, and a compromised router
replaying what it carried, each with real processes through a router that lets everything pass
(the checks must hold without its help). Every message naming an actor is taken only from that
actor's key; nothing stamped ahead of the receiver's clock locks a genuine sender out; and no
reader (watch, sub, get, a monitor joining late) takes a replayed status or table for news."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ROOT, service, wait_for
from protocol import keys
from protocol.messages import EpisodeSummary, LearnerStatus, MonitorStatus, decode, encode, new_incarnation
from protocol.qtable import table_messages
from protocol.signing import Signer
from services import secrets
from test_actor_learner import recorded_stream
from test_security import client, permissive_router, restamped


def summary(run: str, actor: str, episode: int, wall_time: float) -> EpisodeSummary:
    return EpisodeSummary(run_id=run, actor_id=actor, episode_id=episode, object_roll_deg=10.0, final_roll_deg=10.0,
                          roll_error_deg=0.5, roll_error_360_deg=0.5, outcome="goal", steps=20, episode_return=0.4,
                          policy_version=1, epsilon=0.1, transitions_sent=20 * (episode + 1), env_steps_per_s=100.0,
                          wall_time=wall_time)


def signed_put(session, signer: Signer, key: str, message) -> None:
    """One signed message, sent as the services send theirs (reliable, blocking: never dropped)."""
    import zenoh
    payload = encode(message)
    session.put(key, payload, attachment=signer.attachment(key, payload),
                congestion_control=zenoh.CongestionControl.BLOCK)


def monitor_status(run: str, episodes: int, wall_time: float, q_version: int = 0) -> MonitorStatus:
    return MonitorStatus(run_id=run, episodes=episodes, success_rate=None, mean_roll_error_deg=None, window=100,
                         n_states=2, q_version=q_version, max_abs_dq=None, env_steps_per_s=0.0, episodes_per_s=0.0,
                         actors_alive=[], per_actor={}, policy_lag={}, converged=False, transitions_applied=0,
                         wall_time=wall_time)


def last_status(path) -> dict:
    lines = path.read_text().splitlines() if path.is_file() else []
    return json.loads(lines[-1]) if lines else {}


@pytest.mark.timeout(300)
def test_a_summary_or_batch_counts_only_for_the_actor_whose_key_it_came_on(tmp_path, endpoint):
    """Actor 1's valid signature on its own key: a summary naming actor 0 is refused
    (``wrong_actor``), one of its own stamped an hour ahead is refused (``future``) and does not
    lock its genuine summaries out; a batch whose incarnation starts an hour ahead is refused
    (``future``) and the actor's genuine batches are applied after it."""
    import zenoh
    run = "t-ins-a"
    folder = secrets.make(tmp_path / "s", run, ["0", "1"])
    actor0, actor1 = Signer.load(folder / "actor.0.key"), Signer.load(folder / "actor.1.key")
    flags = ["-e", endpoint, "--run-id", run, "--secrets", folder]
    statuses = []
    routing, up = permissive_router(endpoint, tmp_path, folder)
    with routing as rt, service("learner", "--out", tmp_path / "l", *flags), \
            service("monitor", "--out", tmp_path / "m", *flags, log_path=tmp_path / "monitor.log"):
        up(rt)
        session = client(endpoint, folder, "actor.1")           # a compromised actor host
        sub = session.declare_subscriber(keys.learner_status(run), lambda s: statuses.append(
            decode(s.payload.to_bytes(), LearnerStatus)))
        try:
            wait_for(lambda: statuses and last_status(tmp_path / "m" / "status.jsonl"), 60, message="learner, monitor")
            now = time.time()
            signed_put(session, actor1, keys.episodes(run, "1"), summary(run, "0", 0, now + 3600))   # names actor 0
            signed_put(session, actor1, keys.episodes(run, "1"), summary(run, "1", 0, now + 3600))   # from the future
            signed_put(session, actor0, keys.episodes(run, "0"), summary(run, "0", 0, now))          # genuine
            signed_put(session, actor1, keys.episodes(run, "1"), summary(run, "1", 1, now + 0.5))    # genuine
            wait_for(lambda: last_status(tmp_path / "m" / "status.jsonl").get("episodes") == 2, 30,
                     message="the two genuine summaries")
            future = f"{int((time.time() + 3600) * 1e9):016x}beef"          # an incarnation an hour ahead
            stream = recorded_stream(2)
            key = keys.transitions(run, "1")
            publisher = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            for payload in restamped(stream[:1], run, "1", future) + restamped(stream, run, "1", new_incarnation()):
                publisher.put(payload, attachment=actor1.attachment(key, payload))
            applied = sum(len(decode(p)) for p in stream)
            wait_for(lambda: statuses[-1].transitions_applied == applied, 30, message="the genuine batches")
            wait_for(lambda: last_status(tmp_path / "m" / "status.jsonl").get("rejected", {}).get("future"), 30,
                     message="the monitor's count")
        finally:
            sub.undeclare()
            session.close()
    monitor = last_status(tmp_path / "m" / "status.jsonl")
    assert monitor["rejected"] == {"wrong_actor": 1, "future": 1}, monitor["rejected"]
    assert sorted(monitor["per_actor"]) == ["0", "1"] and monitor["episodes"] == 2
    assert statuses[-1].rejected == {"future": 1} and statuses[-1].applied_per_actor == {"1": applied}


def test_train_counts_a_summary_only_for_the_actor_whose_key_it_came_on():
    """train's supervisor (what stops and heals the run) reads summaries by the same rule."""
    from services.session import Item
    from services.train.supervise import Supervisor

    class Procs:
        logs = None
    supervisor = Supervisor("t-ins-t", [], Procs(), [])
    now = time.time()
    for key, message in ((keys.episodes("t-ins-t", "1"), summary("t-ins-t", "0", 0, now)),      # names actor 0
                         (keys.episodes("t-ins-t", "1"), summary("t-ins-t", "1", 0, now + 3600)),  # the future
                         (keys.episodes("t-ins-t", "1"), summary("t-ins-t", "1", 1, now)),
                         (keys.episodes("t-ins-t", "1"), summary("t-ins-t", "1", 1, now))):       # replayed
        supervisor.handlers["episode"](Item("episode", "put", key, encode(message)))
    assert supervisor.episodes == {"1": 1} and supervisor.rejected == {"wrong_actor": 1, "future": 1, "replayed": 1}
    old = monitor_status("t-ins-t", 5, now - 90)
    fresh = old.model_copy(update={"episodes": 7, "wall_time": now})
    for message in (fresh, old, old.model_copy(update={"wall_time": now - 1})):
        supervisor.handlers["monitor"](Item("monitor", "put", keys.monitor_status("t-ins-t"), encode(message)))
    assert supervisor.latest["monitor"].episodes == 7 and supervisor.rejected["replayed"] == 3


@pytest.mark.timeout(300)
def test_no_reader_takes_a_replayed_status_or_table_for_news(tmp_path, endpoint):
    """A compromised router replays genuine signed messages: a monitor status of two minutes
    before, and the learner's full table of 500 versions before while a monitor starts. watch
    shows only the fresh status; sub marks the old one ``refused: stale``; get marks the old
    table ``refused: replayed``; the late monitor asks the learner's queryable first and never
    takes the old table (``replayed``)."""
    run = "t-ins-r"
    folder = secrets.make(tmp_path / "s", run, ["0"])
    learner, monitor_key = Signer.load(folder / "learner.key"), Signer.load(folder / "monitor.key")
    incarnation = new_incarnation()
    table = np.arange(10, dtype=np.float32).reshape(2, 5)

    def full(version):
        return table_messages(run, incarnation, version, table + version, np.arange(2), -1, time.time(), 100)[0]
    current, old = full(600), full(100)
    routing, up = permissive_router(endpoint, tmp_path, folder)
    with routing as rt:
        up(rt)
        host = client(endpoint, folder, "learner")       # the learner's genuine messages ...
        router = client(endpoint, folder, "viewer")      # ... and a router that repeats old ones
        token = host.liveliness().declare_token(keys.alive(run, "learner", incarnation))
        queryable = host.declare_queryable(keys.qtable(run), lambda q: q.reply(
            keys.qtable(run), encode(current), attachment=learner.attachment(keys.qtable(run), encode(current))))
        replayer = router.declare_queryable(keys.qtable(run), lambda q: q.reply(
            keys.qtable(run), encode(old), attachment=learner.attachment(keys.qtable(run), encode(old))))
        late = subprocess.Popen([sys.executable, "-m", "services.cli", "monitor", "--out", str(tmp_path / "m"),
                                 "-e", endpoint, "--run-id", run, "--secrets", str(folder)], cwd=ROOT,
                                stdout=open(tmp_path / "monitor.log", "w"), stderr=subprocess.STDOUT)
        watch = subprocess.Popen([sys.executable, "-m", "services.cli", "watch", "--once", "-e", endpoint,
                                  "--run-id", run, "--secrets", str(folder)], cwd=ROOT,
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        sub = subprocess.Popen([sys.executable, "-m", "services.cli", "sub", keys.monitor_status(run), "--count", "2",
                                "-e", endpoint, "--secrets", str(folder)], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        get = subprocess.Popen([sys.executable, "-m", "services.cli", "get", keys.qtable(run), "-e", endpoint,
                                "--secrets", str(folder), "--timeout", "3"], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        stale = monitor_status(run, 111, time.time() - 120, q_version=100)
        try:
            deadline = time.time() + 120
            while (watch.poll() is None or sub.poll() is None or get.poll() is None or not last_status(
                    tmp_path / "m" / "status.jsonl").get("rejected", {}).get("replayed")) and time.time() < deadline:
                status = LearnerStatus(run_id=run, algo="hindsight", version=600, n_states=2, updates_per_s=1.0,
                                       wall_time=time.time(), learner_incarnation=incarnation)
                signed_put(host, learner, keys.learner_status(run), status)
                for message in old, current:
                    signed_put(router, learner, keys.qtable(run), message)          # the old table, again
                signed_put(router, monitor_key, keys.monitor_status(run), stale)   # a status of 2 minutes before
                if sub.poll() is None or watch.poll() is None:
                    signed_put(router, monitor_key, keys.monitor_status(run),
                               stale.model_copy(update={"episodes": 222, "wall_time": time.time()}))
                time.sleep(0.2)
            watched, subbed, got = (proc.communicate(timeout=30)[0] for proc in (watch, sub, get))
        finally:
            for proc in (late, watch, sub, get):
                if proc.poll() is None:
                    proc.terminate()
                    proc.wait(30)
            for entity in (token, queryable, replayer):
                entity.undeclare()
            host.close()
            router.close()
    # a fresh status, never the replayed one: the fresh copy (222) or, where it comes first beside
    # load, the late monitor's own first status (0 episodes)
    assert "episodes 111" not in watched and ("episodes 222" in watched or "episodes 0 " in watched), watched
    lines = [json.loads(line) for line in subbed.splitlines() if line.startswith("{")]
    assert {line.get("refused") for line in lines if line["message"]["episodes"] == 111} <= {"stale", "replayed"}
    # a fresh status taken (the fresh copy, or beside load the late monitor's own first): never the replayed
    assert any(line.get("signed_by") == "monitor" and not line.get("refused") and line["message"]["episodes"] in (222, 0)
               for line in lines), lines
    replies = [json.loads(line) for line in got.splitlines() if line.startswith("{")]
    by_version = {r["message"]["version"]: r for r in replies}
    assert by_version[600].get("signed_by") == "learner" and by_version[100].get("refused") == "replayed", replies
    statuses = [json.loads(line) for line in (tmp_path / "m" / "status.jsonl").read_text().splitlines()]
    assert {s["q_version"] for s in statuses} <= {0, 600}, {s["q_version"] for s in statuses}
    assert statuses[-1]["rejected"].get("replayed", 0) > 0
