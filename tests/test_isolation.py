"""Isolation and access: two runs on one router never meet; over TLS with user/password
authentication, a session without the credentials cannot get a transition applied."""

import shutil
import signal
import subprocess
import sys

import msgpack
import numpy as np
import pytest

from conftest import ROOT, router, service, wait_for, zenoh_client
from protocol import keys
from protocol.messages import CodebookUpdate, LearnerStatus, ProtocolError, decode, encode
from protocol.qtable import table_messages
from services.learner import checkpoint
from services.processes import free_port, port_open
from test_actor_learner import recorded_stream


def for_run(payloads, run):
    out = []
    for payload in payloads:
        raw = msgpack.unpackb(payload)
        raw["run_id"] = run
        out.append(msgpack.packb(raw, use_bin_type=True))
    return out


def test_two_runs_on_one_router_do_not_see_each_other(tmp_path, endpoint):
    import zenoh
    stream = recorded_stream(6)
    total = sum(len(decode(p)) for p in stream)
    with router(endpoint, tmp_path), \
            service("learner", "--out", tmp_path / "a", "-e", endpoint, "--run-id", "iso-a"), \
            service("learner", "--out", tmp_path / "b", "-e", endpoint, "--run-id", "iso-b"):
        session = zenoh_client(endpoint)
        status, seen_in_b = {}, []

        def on_status(sample):
            try:
                s = decode(sample.payload.to_bytes(), LearnerStatus)
                status[s.run_id] = s
            except ProtocolError:
                pass
        subs = [session.declare_subscriber(keys.learner_status(r), on_status) for r in ("iso-a", "iso-b")]
        subs.append(session.declare_subscriber(f"{keys.run_prefix('iso-b')}/**", lambda s: seen_in_b.append(
            decode(s.payload.to_bytes()).run_id)))
        try:
            wait_for(lambda: len(status) == 2, 30, message="both learners")
            pub = session.declare_publisher(keys.transitions("iso-a", "a"), congestion_control=zenoh.CongestionControl.BLOCK)
            for payload in for_run(stream, "iso-a"):
                pub.put(payload)
            for payload in for_run(stream, "iso-b"):      # run b's batches on run a's key
                pub.put(payload)
            wait_for(lambda: status["iso-a"].transitions_applied == total
                     and status["iso-a"].rejected.get("wrong_run", 0) == len(stream), 30, message="run a applied")
            b = status["iso-b"]
        finally:
            for sub in subs:
                sub.undeclare()
            session.close()
    assert b.transitions_applied == 0 and b.n_states == 0 and not b.rejected
    assert seen_in_b and set(seen_in_b) == {"iso-b"}


def _make_certificates(folder, ips=("127.0.0.1",)):
    """A throw-away CA and a server certificate for localhost and ``ips``, made by openssl."""
    def ssl(*argv):
        subprocess.run(["openssl", *argv], cwd=folder, check=True, capture_output=True)
    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=acch-servo test CA")
    ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "key.pem", "-out", "server.csr", "-subj", "/CN=localhost")
    (folder / "san.cnf").write_text("subjectAltName=DNS:localhost," + ",".join(f"IP:{ip}" for ip in ips) + "\n")
    ssl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
        "-out", "cert.pem", "-days", "2", "-extfile", "san.cnf")


def tls_setup(folder, endpoint, users, ips=("127.0.0.1",)):
    """Certificates, users.txt (``user:user-secret`` for each of ``users``), router.json5 and a
    client config ``<user>.json5`` for each user, in ``folder``; returns the certificates' folder."""
    certs = folder / "certs"
    certs.mkdir()
    _make_certificates(certs, ips)
    (certs / "users.txt").write_text("".join(f"{user}:{user}-secret\n" for user in users))
    (folder / "router.json5").write_text(
        f'{{ mode: "router", listen: {{ endpoints: ["{endpoint}"] }}, scouting: {{ multicast: {{ enabled: false }} }},'
        f' transport: {{ link: {{ tls: {{ listen_private_key: "{certs}/key.pem", listen_certificate: "{certs}/cert.pem" }} }},'
        f' auth: {{ usrpwd: {{ user: "router", password: "router-secret", dictionary_file: "{certs}/users.txt" }} }} }} }}')
    for user in users:
        (folder / f"{user}.json5").write_text(_client_config(certs, endpoint, user, f"{user}-secret"))
    return certs


def _client_config(folder, endpoint, user=None, password=None):
    auth = f', auth: {{ usrpwd: {{ user: "{user}", password: "{password}" }} }}' if user else ""
    return (f'{{ mode: "client", connect: {{ endpoints: ["{endpoint}"], timeout_ms: 3000 }},'
            f' scouting: {{ multicast: {{ enabled: false }} }},'
            f' transport: {{ link: {{ tls: {{ root_ca_certificate: "{folder}/ca.pem" }} }}{auth} }} }}')


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed (.ci/run installs it)")
def test_tls_with_passwords_keeps_intruders_out(tmp_path):
    import zenoh
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    certs = tls_setup(tmp_path, endpoint, ("learner", "actor"))
    run, out = "t-tls", tmp_path / "l"
    intruders = {"no credentials": _client_config(certs, endpoint),
                 "wrong password": _client_config(certs, endpoint, "actor", "guess"),
                 "no TLS": None}
    with service("router", "-c", tmp_path / "router.json5", log_path=tmp_path / "router.log") as rt:
        wait_for(lambda: port_open(f"tcp/127.0.0.1:{port}") or rt.poll() is not None, 15, message="TLS router")
        with service("learner", "--out", out, "-c", tmp_path / "learner.json5", "--run-id", run,
                     log_path=tmp_path / "learner.log") as learner:
            proc = subprocess.run([sys.executable, "-m", "services.cli", "actor", "--actor-id", "a", "--episodes", "3",
                                   "-c", str(tmp_path / "actor.json5"), "--run-id", run],
                                  cwd=ROOT, capture_output=True, text=True, timeout=180)
            assert proc.returncode == 0, proc.stdout + proc.stderr
            refused = {}
            for name, conf in intruders.items():
                try:
                    if conf is None:
                        session = zenoh_client(f"tcp/127.0.0.1:{port}")
                    else:
                        path = tmp_path / "intruder.json5"
                        path.write_text(conf)
                        session = zenoh.open(zenoh.Config.from_file(str(path)))
                except zenoh.ZError:
                    refused[name] = True
                    continue
                refused[name] = False     # it got in: whatever it sends must still not be applied
                pub = session.declare_publisher(keys.transitions(run, "intruder"))
                for payload in for_run(recorded_stream(3), run):
                    pub.put(payload)
                session.close()
            learner.send_signal(signal.SIGTERM)
            assert learner.wait(60) == 0
    _, meta = checkpoint.load(out / "checkpoint.msgpack")
    applied = meta["counters"]["applied_per_actor"]
    assert applied.get("a", 0) > 0 and "intruder" not in applied, applied
    assert all(refused.values()), refused


@pytest.mark.parametrize("mode", ["router", "peer"])
def test_default_listen_endpoints_stay_on_loopback(mode):
    import argparse
    import json
    from services.session import add_session_arguments, session_config
    parser = argparse.ArgumentParser()
    add_session_arguments(parser, default_mode=mode)
    conf = json.loads(session_config(parser.parse_args([])).get_json("listen/endpoints"))
    endpoints = conf if isinstance(conf, list) else conf.get(mode, [])
    assert endpoints and all(e.startswith("tcp/127.0.0.1:") for e in endpoints), endpoints
    scouting = json.loads(session_config(parser.parse_args([])).get_json("scouting/multicast/enabled"))
    assert scouting is False


ACL = ROOT / "deploy" / "zenoh" / "access-control.json5"


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed (.ci/run installs it)")
@pytest.mark.timeout(300)
def test_access_control_keeps_an_authenticated_actor_from_speaking_for_the_learner(tmp_path):
    """The shipped access control (deploy/zenoh/access-control.json5) on a TLS router with user/password:
    an authenticated actor's Q-table (the learner's own incarnation, the next version), codebook
    and learner token reach nobody, while its episode summaries do; the real actor acts on the
    learner's tables only."""
    import zenoh
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    tls_setup(tmp_path, endpoint, ("learner", "actor", "monitor"))
    run = "t-acl"
    with service("router", "-c", tmp_path / "router.json5", "--access-control", ACL,
                 log_path=tmp_path / "router.log") as rt:
        wait_for(lambda: port_open(f"tcp/127.0.0.1:{port}") or rt.poll() is not None, 15, message="the router")
        assert rt.poll() is None, (tmp_path / "router.log").read_text()
        with service("learner", "--out", tmp_path / "l", "-c", tmp_path / "learner.json5", "--run-id", run):
            watcher = zenoh.open(zenoh.Config.from_file(str(tmp_path / "monitor.json5")))
            forger = zenoh.open(zenoh.Config.from_file(str(tmp_path / "actor.json5")))
            try:
                seen = {"qtable": [], "codebook": [], "episodes": []}
                subs = [watcher.declare_subscriber(keys.qtable(run), lambda s: seen["qtable"].append(
                            decode(s.payload.to_bytes()))),
                        watcher.declare_subscriber(keys.codebook(run), lambda s: seen["codebook"].append(
                            decode(s.payload.to_bytes()))),
                        watcher.declare_subscriber(keys.all_episodes(run), lambda s: seen["episodes"].append(
                            s.payload.to_bytes()))]
                with service("actor", "--actor-id", "a", "--episodes", "8", "-c", tmp_path / "actor.json5",
                             "--run-id", run, log_path=tmp_path / "actor.log") as actor:
                    wait_for(lambda: seen["qtable"] and seen["episodes"], 120, message="the learner's table")
                    real = seen["qtable"][-1]
                    token = forger.liveliness().declare_token(keys.alive(run, "learner", "forged"))
                    forged = [encode(m) for m in table_messages(
                        run, real.learner_incarnation, real.version + 1, np.full((real.n_states, 5), 7.0, np.float32),
                        np.arange(real.n_states), -1, 1.0, 10_000)]
                    rows = np.full((1, 2100), 1 / 2100, np.float32)
                    fake_codebook = encode(CodebookUpdate(run_id=run, learner_incarnation=real.learner_incarnation,
                                                          first_id=0, acchs=rows, total=1, metric="cross_l1",
                                                          threshold=0.4, budget=8192))
                    n_episodes = len(seen["episodes"])
                    for _ in range(20):
                        for payload in forged:
                            forger.put(keys.qtable(run), payload)
                        forger.put(keys.codebook(run), fake_codebook)
                    forger.put(keys.episodes(run, "forger"), seen["episodes"][-1])     # allowed: actors' key
                    assert actor.wait(180) == 0
                    live = [str(r.ok.key_expr) for r in watcher.liveliness().get(keys.alive_role(run, "learner"),
                                                                               timeout=2) if r.ok is not None]
                    token.undeclare()
                for sub in subs:
                    sub.undeclare()
            finally:
                forger.close()
                watcher.close()
    assert not [m for m in seen["qtable"] if m.wall_time == 1.0], "a forged Q-table got through"
    assert not [m for m in seen["codebook"] if m.metric == "cross_l1"], "a forged codebook got through"
    assert len(seen["episodes"]) > n_episodes, "the actor user's allowed puts flow"
    assert live and not any(k.endswith("/forged") for k in live), live
    assert "not_the_learner" not in (tmp_path / "actor.log").read_text()
