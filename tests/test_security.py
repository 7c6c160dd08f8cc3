"""Secure by default: every message says who sent it, and the run's services check it.

The attacks of a hostile local process, each with real processes through a router that lets
everything pass (the signatures are end to end), each refused with a named reason and nothing
changed; the router's logins and access rules that ``acch-servo train`` makes per run; and one
sentence for every missing, loose or malformed secret."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ROOT, service, wait_for, zenoh_client
from protocol import keys
from protocol.messages import (CodebookUpdate, EpisodeSummary, LearnerStatus, MonitorStatus, ProtocolError,
                               decode, encode, new_incarnation, newer_incarnation)
from protocol.qtable import QTableReplica, table_messages
from protocol.signing import Signer, Verifier, speaker
from services import secrets
from test_actor_learner import recorded_stream


def run_cli(*argv, timeout=120):
    return subprocess.run([sys.executable, "-m", "services.cli", *map(str, argv)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def client(endpoint, folder=None, user=None):
    """A zenoh client session, logged in as ``user`` of the run's secrets in ``folder``."""
    return zenoh_client(endpoint, login=secrets.credentials(folder, user) if user else None)


def permissive_router(endpoint, tmp_path, folder):
    """The run's logins, and rules that let every logged-in client publish anything: the
    signatures must hold on their own (a router misconfigured, or compromised)."""
    from services.processes import port_open
    (tmp_path / "allow-all.json5").write_text('{"enabled": false}')
    proc = service("router", "-l", endpoint, "--secrets", folder, "--access-control", tmp_path / "allow-all.json5",
                   log_path=tmp_path / "router.log")
    return proc, lambda p: wait_for(lambda: port_open(endpoint) or p.poll() is not None, 15, message="the router")


def restamped(stream, run, actor, incarnation):
    """The recorded stream as actor ``actor`` of ``run`` with this incarnation would send it (its
    rows numbered from 0, as an actor's incarnation numbers them)."""
    out, start = [], decode(stream[0]).first_seq
    for payload in stream:
        batch = decode(payload)
        out.append(encode(batch.model_copy(update={"run_id": run, "actor_id": actor, "incarnation": incarnation,
                                                   "first_seq": batch.first_seq - start})))
    return out


# -- signatures ---------------------------------------------------------------------------
def test_a_signature_vouches_for_one_payload_on_one_key_by_the_one_party_that_may_send_it():
    learner, actor, stranger = Signer.generate("learner"), Signer.generate("actor.a"), Signer.generate("learner")
    public = {"learner": bytes.fromhex(learner.public_hex), "actor.a": bytes.fromhex(actor.public_hex)}
    verifier = Verifier(public, {"actor.a": actor.mac})          # the learner's: it checks batches' MACs
    q, batch, episodes = keys.qtable("r"), keys.transitions("r", "a"), keys.episodes("r", "a")
    assert verifier.signer(q, b"table", learner.attachment(q, b"table")) == "learner"
    assert verifier.signer(batch, b"rows", actor.attachment(batch, b"rows")) == "actor.a"
    assert verifier.signer(episodes, b"ep", actor.attachment(episodes, b"ep")) == "actor.a"   # signed
    assert actor.attachment(batch, b"rows")[:1] == b"G" and learner.attachment(q, b"t")[:1] == b"S"
    impostor = Signer("actor.a", os.urandom(32), os.urandom(32))     # a's name, not a's keys
    mac_cases = [(Verifier(public), b"rows", actor.attachment(batch, b"rows"), "unsigned"),   # a monitor cannot check
                 (verifier, b"rows", impostor.attachment(batch, b"rows"), "bad_signature"),
                 (verifier, b"rows!", actor.attachment(batch, b"rows"), "bad_signature")]    # payload changed
    for who, payload, attachment, reason in mac_cases:
        with pytest.raises(ProtocolError) as info:
            who.signer(batch, payload, attachment)
        assert info.value.reason == reason
    cases = {"unsigned": (q, b"table", None),
             "unsigned ": (q, b"table", b"\x93garbage"),
             "unsigned  ": (q, b"table", b"S" + b"\0" * 64),                               # no name
             "bad_signature": (q, b"table!", learner.attachment(q, b"table")),            # payload changed
             "bad_signature ": (q, b"table", stranger.attachment(q, b"table")),           # another key, same name
             "wrong_signer": (q, b"table", actor.attachment(q, b"table")),                # an actor as the learner
             "wrong_signer ": (keys.transitions("r", "b"), b"rows", actor.attachment(keys.transitions("r", "b"), b"rows")),
             "unknown_signer": (batch, b"rows", Signer.generate("actor.z").attachment(batch, b"rows"))}
    for reason, (key, payload, attachment) in cases.items():
        with pytest.raises(ProtocolError) as info:
            verifier.signer(key, payload, attachment)
        assert info.value.reason == reason.strip(), reason
    # moved to another run's key: the signature binds the key
    with pytest.raises(ProtocolError):
        verifier.signer(keys.qtable("other"), b"table", learner.attachment(q, b"table"))
    assert speaker(keys.episodes("r", "a")) == "actor.a" and speaker(keys.monitor_status("r")) == "monitor"
    assert speaker("acchservo/r/alive/learner/x") is None and speaker("elsewhere/qtable") is None


def test_incarnations_order_by_start_and_a_second_different_part_of_a_version_is_refused():
    first = new_incarnation()
    time.sleep(0.001)
    second = new_incarnation()
    assert newer_incarnation(second, first) and not newer_incarnation(first, second)
    table = QTableReplica()
    real = table_messages("r", "L", 1, np.zeros((3, 5), np.float32), np.arange(3), -1, 1.0, 10)
    other = table_messages("r", "L", 1, np.ones((3, 5), np.float32), np.arange(3), -1, 1.0, 10)
    assert table.offer(real[0]) is True
    assert table.offer(real[0]) is False                  # the same again: old news
    assert table.offer(other[0]) is None and table.refusal == "conflicting_version"
    assert float(table.q.max()) == 0.0


def test_secrets_are_made_private_and_every_bad_one_is_one_sentence(tmp_path):
    folder = secrets.make(tmp_path / "s", "r", ["0", "1"])
    assert oct(folder.stat().st_mode & 0o777) == "0o700"
    private = [p for p in folder.iterdir() if p.suffix in (".key", ".cred") or p.name == secrets.USERS]
    assert len(private) == 4 + 6 + 1 and all(p.stat().st_mode & 0o077 == 0 for p in private)
    rules = json.loads((folder / secrets.ACCESS_CONTROL).read_text())
    assert rules["default_permission"] == "deny"                  # each login allowed its own part, no more
    publishes = {r["id"]: r["key_exprs"] for r in rules["rules"] if r["id"].endswith("_publishes")}
    assert publishes["actor_1_publishes"] == [keys.transitions("r", "1"), keys.episodes("r", "1")]
    identity = secrets.Identity.load(folder, "actor.1", signs=True)
    assert identity.signer.name == "actor.1" and identity.usrpwd["user"] == "actor.1"
    assert secrets.Identity.load(folder, "viewer", signs=False).signer is None

    other = secrets.make(tmp_path / "other", "r", ["0", "1"])
    (folder / "actor.1.key").write_bytes((other / "actor.1.key").read_bytes())   # another run's key
    os.chmod(folder / "actor.0.key", 0o644)
    (folder / "broken").mkdir()
    for name in ("learner.key", "trust.json", "learner.cred"):
        (folder / "broken" / name).write_text("not json")
        os.chmod(folder / "broken" / name, 0o600)
    cases = [(["learner", "--out", tmp_path / "l", "--secrets", tmp_path / "none"], "does not exist"),
             (["actor", "--actor-index", "0", "--actors", "2", "--secrets", folder], "chmod 600"),
             (["actor", "--actor-id", "zz", "--secrets", folder], "holds no key for actor.zz"),
             (["actor", "--actor-index", "1", "--actors", "2", "--secrets", folder], "of different runs' secrets"),
             (["learner", "--out", tmp_path / "l2", "--secrets", folder / "broken"], "is not JSON"),
             (["monitor", "--secrets", folder / "actor.1.key"], "does not exist"),
             (["router", "--secrets", tmp_path / "none"], "does not exist"),
             (["secrets", "--out", folder, "--actors", "2"], "already holds a run's secrets"),
             (["secrets", "--out", tmp_path / "x"], "name the actors")]
    for argv, words in cases:
        proc = run_cli(*argv)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2, (argv, proc.stderr)
        assert len(lines) == 1 and words in lines[0] and "Traceback" not in proc.stderr, (argv, proc.stderr)
    assert not (tmp_path / "l").exists() and not (tmp_path / "l2" / "checkpoint.msgpack").exists()


# -- the attacks, with real processes -----------------------------------------------------
@pytest.mark.timeout(300)
def test_a_forger_cannot_speak_for_an_actor_nor_replay_its_batches(tmp_path, endpoint):
    """Through an open router, to a learner with the run's keys: batches on actor a's key that a
    signed as b, unsigned, or signed by a key that is not a's are refused by name; a's own batch
    replayed is a duplicate, not applied twice; a batch of a's earlier incarnation, replayed
    after a restarted, is stale. Only a's real batches are applied."""
    import zenoh
    run = "t-sec-l"
    folder = secrets.make(tmp_path / "s", run, ["a", "b"])
    a, b = Signer.load(folder / "actor.a.key"), Signer.load(folder / "actor.b.key")
    key = keys.transitions(run, "a")
    stream = recorded_stream(4)
    old_incarnation = new_incarnation()
    time.sleep(0.001)
    new = new_incarnation()
    first, second = restamped(stream[:2], run, "a", old_incarnation), restamped(stream[2:], run, "a", new)
    forged = restamped(stream[:1], run, "a", "fresh")[0]
    statuses = []
    routing, up = permissive_router(endpoint, tmp_path, folder)
    with routing as rt, service("learner", "--out", tmp_path / "l", "-e", endpoint, "--run-id", run,
                                "--secrets", folder, log_path=tmp_path / "learner.log"):
        up(rt)
        session = client(endpoint, folder, "actor.b")      # a compromised actor
        sub = session.declare_subscriber(keys.learner_status(run), lambda s: statuses.append(
            decode(s.payload.to_bytes(), LearnerStatus)))
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        try:
            wait_for(lambda: statuses, 60, message="the learner")
            for payload in first:
                pub.put(payload, attachment=a.attachment(key, payload))
            applied = sum(len(decode(p)) for p in first)
            wait_for(lambda: statuses[-1].transitions_applied == applied, 30, message="a's first batches")
            pub.put(forged, attachment=b.attachment(key, forged))                     # b speaking for a
            pub.put(forged)                                                           # unsigned
            pub.put(forged, attachment=Signer.generate("actor.a").attachment(key, forged))   # not a's key
            pub.put(first[0], attachment=a.attachment(key, first[0]))                 # a replay: a duplicate
            for payload in second:                                                    # a restarted
                pub.put(payload, attachment=a.attachment(key, payload))
            applied += sum(len(decode(p)) for p in second)
            wait_for(lambda: statuses[-1].transitions_applied == applied, 30, message="a's restarted batches")
            pub.put(first[1], attachment=a.attachment(key, first[1]))                 # the old incarnation's
            wait_for(lambda: sum(statuses[-1].rejected.values()) == 4, 30, message="four refusals")
            time.sleep(0.5)
            last = statuses[-1]
        finally:
            sub.undeclare()
            session.close()
    assert last.rejected == {"wrong_signer": 1, "unsigned": 1, "bad_signature": 1, "stale_incarnation": 1}
    assert last.transitions_applied == applied and last.applied_per_actor == {"a": applied}
    assert last.duplicates == len(decode(first[0]))
    assert last.verify_seconds > 0


@pytest.mark.timeout(400)
def test_forged_tables_codebooks_and_statuses_are_refused_by_every_replica(tmp_path, endpoint):
    """Through an open router: a forger repeats a full Q-table 500 versions ahead under the
    learner's own incarnation (unsigned), the next version's delta and codebook rows signed by an
    actor's key, and a learner status; the actor and the monitor (one started while the forger
    repeats) refuse each by name and act on the learner's tables only."""
    import zenoh
    run = "t-sec-r"
    folder = secrets.make(tmp_path / "s", run, ["0"])
    actor_key = Signer.load(folder / "actor.0.key")
    flags = ["-e", endpoint, "--run-id", run, "--secrets", folder]
    verifier = Verifier.load(folder / "trust.json")
    seen = {"qtable": [], "episodes": [], "monitor": []}

    def collect(kind, cls):
        def on_sample(sample):
            payload = sample.payload.to_bytes()
            attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
            try:
                verifier.signer(str(sample.key_expr), payload, attachment)
            except ProtocolError:
                return          # the forger's own: what the services do with them is the question
            seen[kind].append(decode(payload, cls))
        return on_sample
    routing, up = permissive_router(endpoint, tmp_path, folder)
    with routing as rt, service("learner", "--out", tmp_path / "l", *flags), \
            service("monitor", "--out", tmp_path / "m", *flags, log_path=tmp_path / "monitor.log"):
        up(rt)
        session = client(endpoint, folder, "viewer")       # any logged-in client
        from protocol.messages import QTableSnapshot
        subs = [session.declare_subscriber(keys.qtable(run), collect("qtable", QTableSnapshot)),
                session.declare_subscriber(keys.all_episodes(run), collect("episodes", EpisodeSummary)),
                session.declare_subscriber(keys.monitor_status(run), collect("monitor", MonitorStatus))]
        try:
            with service("actor", "--actor-index", "0", "--actors", "1", "--episodes", "4", *flags,
                         log_path=tmp_path / "actor.log") as actor:
                wait_for(lambda: seen["qtable"] and seen["episodes"], 180, message="the learner's table")
                real = seen["qtable"][-1]
                ahead = [encode(m) for m in table_messages(run, real.learner_incarnation, real.version + 500,
                                                           np.full((real.n_states, 5), 7.0, np.float32),
                                                           np.arange(real.n_states), -1, time.time(), 10_000)]
                delta = [encode(m) for m in table_messages(run, real.learner_incarnation, real.version + 1,
                                                           np.full((real.n_states, 5), 9.0, np.float32),
                                                           np.arange(real.n_states), real.version, time.time(), 10_000)]
                rows = np.full((1, 2100), 1 / 2100, np.float32)
                codebook = encode(CodebookUpdate(run_id=run, learner_incarnation=real.learner_incarnation,
                                                 first_id=real.n_states, acchs=rows, total=real.n_states + 1,
                                                 metric="cross_l1_rot_fine", threshold=0.4, budget=8192))
                status = encode(LearnerStatus(run_id=run, algo="q", version=10**6, n_states=1, updates_per_s=0.0,
                                              wall_time=time.time() + 3600))
                late_monitor, late_status = None, tmp_path / "m2" / "status.jsonl"
                late_seen_at = None     # the forger goes on until the late monitor has run 10 rounds beside it
                for k in range(3000):
                    if late_seen_at is None and late_monitor is not None and late_status.is_file() \
                            and late_status.read_text().strip():
                        late_seen_at = k
                    if k >= 30 and late_seen_at is not None and k >= late_seen_at + 10:
                        break
                    for payload in ahead:
                        session.put(keys.qtable(run), payload)
                    for payload in delta:
                        session.put(keys.qtable(run), payload,
                                    attachment=actor_key.attachment(keys.qtable(run), payload))
                    session.put(keys.codebook(run), codebook,
                                attachment=actor_key.attachment(keys.codebook(run), codebook))
                    session.put(keys.learner_status(run), status)
                    if k == 5:
                        late_monitor = subprocess.Popen(
                            [sys.executable, "-m", "services.cli", "monitor", "--out", str(tmp_path / "m2"),
                             "-e", endpoint, "--run-id", run, "--secrets", str(folder)], cwd=ROOT,
                            stdout=open(tmp_path / "monitor2.log", "w"), stderr=subprocess.STDOUT)
                    time.sleep(0.1)
                assert actor.wait(240) == 0
            wait_for(lambda: (tmp_path / "m2" / "status.jsonl").is_file()
                     and (tmp_path / "m2" / "status.jsonl").read_text().strip(), 60, message="the late monitor")
            late_monitor.terminate()
            late_monitor.wait(30)
        finally:
            for sub in subs:
                sub.undeclare()
            session.close()
    learner_versions = {m.version for m in seen["qtable"]}
    summaries = seen["episodes"]
    assert len(summaries) == 4 and max(s.policy_version for s in summaries) <= max(learner_versions)
    refused = summaries[-1].rejected
    assert refused.get("unsigned", 0) > 0 and refused.get("wrong_signer", 0) > 0, refused
    monitor = seen["monitor"][-1]
    assert monitor.rejected.get("unsigned", 0) > 0 and monitor.rejected.get("wrong_signer", 0) > 0, monitor.rejected
    assert monitor.q_version < 10**6 and monitor.n_states < 10**6
    late = [json.loads(line) for line in (tmp_path / "m2" / "status.jsonl").read_text().splitlines()]
    assert all(s["q_version"] < real.version + 500 for s in late)
    assert "unsigned" in late[-1]["rejected"]


# what each login may do, by kind, on which of the run's keys (the viewer: anything of the run)
ACL_RUN = "t-acl"
ACL_KEYS = {  # name -> key of run t-acl (actors 0 and 1), exact and wildcard, and two outside it
    "qtable": keys.qtable(ACL_RUN), "codebook": keys.codebook(ACL_RUN), "learner status": keys.learner_status(ACL_RUN),
    "monitor status": keys.monitor_status(ACL_RUN), "transitions 0": keys.transitions(ACL_RUN, "0"),
    "transitions 1": keys.transitions(ACL_RUN, "1"), "episodes 0": keys.episodes(ACL_RUN, "0"),
    "episodes 1": keys.episodes(ACL_RUN, "1"), "learner token": keys.alive(ACL_RUN, "learner", "L"),
    "monitor token": keys.alive(ACL_RUN, "monitor", "0"), "actor 0 token": keys.alive(ACL_RUN, "actor", "0"),
    "actor 1 token": keys.alive(ACL_RUN, "actor", "1"), "ghost token": keys.alive(ACL_RUN, "actor", "ghost"),
    "transitions *": keys.all_transitions(ACL_RUN), "episodes *": keys.all_episodes(ACL_RUN),
    "learner *": f"{keys.run_prefix(ACL_RUN)}/learner/*", "actor tokens *": keys.alive_role(ACL_RUN, "actor"),
    "learner tokens *": keys.alive_role(ACL_RUN, "learner"), "tokens **": keys.all_alive(ACL_RUN),
    "run **": f"{keys.run_prefix(ACL_RUN)}/**", "**": "**", "another run": keys.qtable("t-acl-other"),
}
# each login's part: the key expressions it may use for each kind (a key they include, too)
ACL_ALLOWED = {
    "learner": {"put": {"qtable", "codebook", "learner status"}, "token": {"learner tokens *"},
                "queryable": {"qtable", "codebook"}, "subscribe": {"transitions *"}, "query": set()},
    "monitor": {"put": {"monitor status"}, "token": {"monitor token"}, "queryable": set(),
                "subscribe": {"episodes *", "qtable", "learner status"}, "query": {"qtable"}},
    "actor.0": {"put": {"transitions 0", "episodes 0"}, "token": {"actor 0 token"}, "queryable": set(),
                "subscribe": {"qtable", "codebook", "learner status"}, "query": {"qtable", "codebook"}},
    "viewer": {"put": set(), "token": set(), "queryable": set(), "subscribe": {"run **"}, "query": {"run **"}},
}


def acl_allows(login: str, kind: str, key: str) -> bool:
    """Does ``login``'s part include ``key`` for ``kind`` (zenoh's inclusion of key expressions)?"""
    import zenoh
    return any(zenoh.KeyExpr(ACL_KEYS[name]).includes(zenoh.KeyExpr(key)) for name in ACL_ALLOWED[login][kind])
ACL_LABELS = {"put": "Put", "token": "(Declare/Undeclare )?Liveliness Token", "queryable": "Declare(/Undeclare)? Queryable",
              "subscribe": "Declare(/Undeclare)? Subscriber", "query": "Query"}


def _act(session, kind: str, key: str, held: list) -> None:
    """One login's attempt of ``kind`` on ``key``."""
    if kind == "put":
        session.put(key, b"attempt")
    elif kind == "token":
        held.append(session.liveliness().declare_token(key))
    elif kind == "queryable":
        held.append(session.declare_queryable(key, lambda query: query.reply(query.key_expr, b"answer")))
    elif kind == "subscribe":
        held.append(session.declare_subscriber(key, lambda sample: None))
    else:
        list(session.get(key, timeout=0.3))


@pytest.mark.timeout(300)
def test_the_router_denies_each_login_everything_but_its_own_keys(tmp_path, endpoint):
    """Deny by default: every login (the learner, the monitor, an actor, the viewer) tries every
    kind of message (put, liveliness token, queryable, query, subscription) on every key kind of
    the run, exact and wildcard, on ``**`` and on another run's; the router's own decision for
    each (its access log) is "authorized" exactly where that login's part needs it, and a
    subscriber allowed everything of the run receives only the allowed puts and tokens (actor 0's
    token for a ghost actor, a put on ``transitions/*``: refused at the router). A client without
    a login cannot connect."""
    import re

    folder = secrets.make(tmp_path / "s", ACL_RUN, ["0", "1"])
    log = tmp_path / "router.log"
    seen, tokens = [], []
    with service("router", "-l", endpoint, "--secrets", folder, "--log-access", log_path=log) as rt:
        from services.processes import port_open
        wait_for(lambda: port_open(endpoint) or rt.poll() is not None, 15, message="the router")
        with pytest.raises(Exception):
            client(endpoint).close()
        observer = client(endpoint, folder, "viewer")
        sessions = {login: client(endpoint, folder, login) for login in ACL_ALLOWED}
        held = []
        try:
            run = f"{keys.run_prefix(ACL_RUN)}/**"
            held += [observer.declare_subscriber(run, lambda s: seen.append(str(s.key_expr))),
                     observer.liveliness().declare_subscriber(keys.all_alive(ACL_RUN),
                                                              lambda s: tokens.append(str(s.key_expr)))]
            expected = {}
            for login, session in sessions.items():
                for kind in ACL_LABELS:
                    for name, key in ACL_KEYS.items():
                        _act(session, kind, key, held)
                        expected[(str(session.zid()), kind, key)] = acl_allows(login, kind, key)

            def decisions() -> dict:
                text = re.sub(r"\x1b\[[0-9;]*m", "", log.read_text(errors="replace"))
                found = {}
                for (zid, kind, key) in expected:
                    match = re.search(rf"{zid}\b.* is (un)?authorized to {ACL_LABELS[kind]} \(ingress\) on {re.escape(key)}$",
                                      text, re.M)
                    if match:
                        found[(zid, kind, key)] = match.group(1) is None
                return found
            wait_for(lambda: len(decisions()) == len(expected), 60, interval=0.2, message="the router's every decision")
            got = decisions()
            wrong = [f"{login} {kind} on {key}: router {'allowed' if got[(str(s.zid()), kind, key)] else 'refused'}"
                     for login, s in sessions.items() for (zid, kind, key), allowed in expected.items()
                     if zid == str(s.zid()) and got[(zid, kind, key)] != allowed]
            assert not wrong, "\n".join(wrong)
            # what reached a subscriber allowed all of the run: the allowed puts and tokens, no more
            sessions["actor.0"].put(keys.transitions(ACL_RUN, "0"), b"last")       # after everything else
            allowed_puts = {key for login in ACL_ALLOWED for key in ACL_KEYS.values() if acl_allows(login, "put", key)}
            # every put has been decided at the router (above); what is left is delivery, whose order
            # across sessions is free: wait for each allowed one and actor 0's last
            wait_for(lambda: seen.count(keys.transitions(ACL_RUN, "0")) >= 2 and allowed_puts <= set(seen), 15,
                     message="every allowed put and actor 0's last")
            assert set(seen) == allowed_puts, set(seen) ^ allowed_puts
            assert keys.alive(ACL_RUN, "actor", "ghost") not in tokens
            assert set(tokens) <= {key for login in ACL_ALLOWED for key in ACL_KEYS.values() if acl_allows(login, "token", key)}
        finally:
            for entity in held:
                entity.undeclare()
            for s in (*sessions.values(), observer):
                s.close()


def test_train_makes_its_runs_secrets(short_run):
    """The README's first command runs secured: the run's keys and logins, private, in RUN/secrets."""
    folder = short_run / "secrets"
    config = json.loads((short_run / "train.json").read_text())
    assert config["secrets"] == str(folder) and oct(folder.stat().st_mode & 0o777) == "0o700"
    assert {p.name for p in folder.glob("*.key")} == {"learner.key", "monitor.key", "actor.0.key", "actor.1.key"}
    assert all(p.stat().st_mode & 0o077 == 0 for p in folder.glob("*.key"))
    logs = (short_run / "logs" / "learner.log").read_text()
    assert "no --secrets" not in logs
    status = json.loads((short_run / "status.jsonl").read_text().splitlines()[-1])
    assert not status["rejected"], status["rejected"]
