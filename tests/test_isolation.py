"""Isolation and access: two runs on one router never meet; over TLS with user/password
authentication, a session without the credentials cannot get a transition applied."""

import shutil
import signal
import subprocess
import sys

import msgpack
import pytest

from conftest import ROOT, router, service, wait_for, zenoh_client
from protocol import keys
from protocol.messages import LearnerStatus, ProtocolError, decode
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
            msgpack.unpackb(s.payload.to_bytes()).get("run_id"))))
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


def _make_certificates(folder):
    """A throw-away CA and a server certificate for localhost / 127.0.0.1, made by openssl."""
    def ssl(*argv):
        subprocess.run(["openssl", *argv], cwd=folder, check=True, capture_output=True)
    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=acch-servo test CA")
    ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "key.pem", "-out", "server.csr", "-subj", "/CN=localhost")
    (folder / "san.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    ssl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
        "-out", "cert.pem", "-days", "2", "-extfile", "san.cnf")


def _client_config(folder, endpoint, user=None, password=None):
    auth = f', auth: {{ usrpwd: {{ user: "{user}", password: "{password}" }} }}' if user else ""
    return (f'{{ mode: "client", connect: {{ endpoints: ["{endpoint}"], timeout_ms: 3000 }},'
            f' scouting: {{ multicast: {{ enabled: false }} }},'
            f' transport: {{ link: {{ tls: {{ root_ca_certificate: "{folder}/ca.pem" }} }}{auth} }} }}')


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed (.ci/run installs it)")
def test_tls_with_passwords_keeps_intruders_out(tmp_path):
    import zenoh
    certs = tmp_path / "certs"
    certs.mkdir()
    _make_certificates(certs)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    (certs / "users.txt").write_text("learner:learner-secret\nactor:actor-secret\n")
    (tmp_path / "router.json5").write_text(
        f'{{ mode: "router", listen: {{ endpoints: ["{endpoint}"] }}, scouting: {{ multicast: {{ enabled: false }} }},'
        f' transport: {{ link: {{ tls: {{ listen_private_key: "{certs}/key.pem", listen_certificate: "{certs}/cert.pem" }} }},'
        f' auth: {{ usrpwd: {{ user: "router", password: "router-secret", dictionary_file: "{certs}/users.txt" }} }} }} }}')
    (tmp_path / "learner.json5").write_text(_client_config(certs, endpoint, "learner", "learner-secret"))
    (tmp_path / "actor.json5").write_text(_client_config(certs, endpoint, "actor", "actor-secret"))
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
