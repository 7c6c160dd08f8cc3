"""Several hosts, for real: two network namespaces joined by a veth pair (addresses from
192.0.2.0/24, TEST-NET-1, reserved for documentation: nothing outside the test is reachable
from them). Router, learner and monitor run in one, two actors in the other, over TLS with
user/password. Needs root and iproute2 (``.ci/run`` has both and sets ``ACCH_REQUIRE_NETNS=1``,
which turns a skip into a failure)."""

import os
import re
import shutil
import signal
import subprocess
import sys
from contextlib import contextmanager

import pytest

from conftest import ROOT, wait_for
from services.learner import checkpoint
from test_isolation import _client_config, tls_setup

HOST_A, HOST_B = "192.0.2.1", "192.0.2.2"


def _can_make_namespaces() -> str | None:
    if shutil.which("ip") is None:
        return "iproute2 (ip) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("openssl") is None:
        return "openssl is not installed"
    return None


def _skip_or_fail():
    why = _can_make_namespaces()
    if why is not None:
        if os.environ.get("ACCH_REQUIRE_NETNS") == "1":
            pytest.fail(f"ACCH_REQUIRE_NETNS=1 but {why}")
        pytest.skip(why)


def _ip(*argv):
    subprocess.run(["ip", *argv], check=True, capture_output=True, text=True)


@contextmanager
def two_hosts():
    """Namespaces A (192.0.2.1) and B (192.0.2.2) joined by a veth pair; removed on every exit."""
    tag = f"{os.getpid() % 100000}"
    a, b = f"acch-a{tag}", f"acch-b{tag}"
    made = []
    try:
        for ns in (a, b):
            _ip("netns", "add", ns)
            made.append(ns)
        _ip("link", "add", f"va{tag}", "type", "veth", "peer", "name", f"vb{tag}")
        _ip("link", "set", f"va{tag}", "netns", a)
        _ip("link", "set", f"vb{tag}", "netns", b)
        for ns, dev, address in ((a, f"va{tag}", HOST_A), (b, f"vb{tag}", HOST_B)):
            _ip("-n", ns, "addr", "add", f"{address}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield a, b
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


@contextmanager
def in_namespace(ns, argv, log_path):
    """``acch-servo ARGV`` inside namespace ``ns``; SIGTERM (then kill) at the end."""
    with open(log_path, "w") as log:
        proc = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "services.cli", *map(str, argv)],
                                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


INTRUDER = """
import sys, zenoh
try:
    session = zenoh.open(zenoh.Config.from_file(sys.argv[1]))
except zenoh.ZError as exc:
    print("refused", exc)
    sys.exit(3)
print("connected")
session.close()
"""


@pytest.mark.timeout(600)
def test_router_and_learner_on_one_host_actors_on_another(tmp_path):
    _skip_or_fail()
    endpoint = f"tls/{HOST_A}:7447"
    certs = tls_setup(tmp_path, endpoint, ("learner", "actor", "monitor"), ips=(HOST_A,))
    (tmp_path / "no-credentials.json5").write_text(_client_config(certs, endpoint))
    run, out, episodes = "t-hosts", tmp_path / "learner", 12
    with two_hosts() as (host_a, host_b):
        with in_namespace(host_a, ["router", "-c", tmp_path / "router.json5"], tmp_path / "router.log") as router, \
                in_namespace(host_a, ["learner", "--out", out, "-c", tmp_path / "learner.json5", "--run-id", run],
                             tmp_path / "learner.log") as learner, \
                in_namespace(host_a, ["monitor", "--out", tmp_path / "monitor", "-c", tmp_path / "monitor.json5",
                                      "--run-id", run], tmp_path / "monitor.log"):
            wait_for(lambda: "learner: run" in (tmp_path / "learner.log").read_text() or learner.poll() is not None,
                     60, message="the learner's session")
            assert router.poll() is None and learner.poll() is None, (tmp_path / "learner.log").read_text()
            actors = [in_namespace(host_b, ["actor", "--actor-index", k, "--actors", 2, "--episodes", episodes,
                                            "-c", tmp_path / "actor.json5", "--run-id", run],
                                   tmp_path / f"actor{k}.log") for k in range(2)]
            with actors[0] as a0, actors[1] as a1:
                assert a0.wait(300) == 0 and a1.wait(300) == 0
            intruder = subprocess.run(["ip", "netns", "exec", host_b, sys.executable, "-c", INTRUDER,
                                       str(tmp_path / "no-credentials.json5")], capture_output=True, text=True,
                                      timeout=60)
            learner.send_signal(signal.SIGTERM)
            assert learner.wait(60) == 0
    sent = {}
    for k in range(2):
        log = (tmp_path / f"actor{k}.log").read_text()
        found = re.search(r"stopped after (\d+) episodes, (\d+) transitions sent", log)
        assert found and int(found[1]) == episodes, log
        sent[str(k)] = int(found[2])
    _, meta = checkpoint.load(out / checkpoint.CHECKPOINT_NAME)
    assert meta["counters"]["applied_per_actor"] == sent, (meta["counters"], sent)
    assert intruder.returncode == 3 and "refused" in intruder.stdout, intruder.stdout + intruder.stderr
    print(f"\ntwo hosts: {2 * episodes} episodes from host B over TLS, {sum(sent.values())} transitions, all applied; "
          f"a session from host B without credentials refused")
