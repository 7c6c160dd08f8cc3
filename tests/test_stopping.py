"""Stopping stops everything: SIGTERM to train (what timeout, docker stop, systemd and CI
runners send) does what Ctrl-C does (the actors stop, the learner checkpoints, the rest stop,
train exits non-zero), and if train itself is killed with SIGKILL no service outlives it."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import ROOT, free_port, wait_for


def _children(pid: int) -> list[int]:
    """The services train started (their own sessions, so found by their parent pid)."""
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _start_train(tmp_path, run_id):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "train", "--minutes", "30", "--no-eval",
                             "--out", str(out), "-l", f"tcp/127.0.0.1:{free_port()}", "--run-id", run_id],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    # running for real: the monitor has seen episodes (its status file grows)
    wait_for(lambda: (out / "status.jsonl").is_file() and any(
        json.loads(line).get("episodes", 0) > 0 for line in (out / "status.jsonl").read_text().splitlines()[-3:]
        if line.strip()) or proc.poll() is not None, 240, message="train's first episodes")
    assert proc.poll() is None, proc.stdout.read()
    children = _children(proc.pid)
    assert len(children) == 5, children          # router, learner, monitor, two actors
    return proc, out, children


@pytest.mark.timeout(400)
@pytest.mark.parametrize("signum,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_to_train_stops_every_service_after_a_checkpoint(tmp_path, signum, code):
    proc, out, children = _start_train(tmp_path, f"t-stop-{signum}")
    proc.send_signal(signum)
    output, _ = proc.communicate(timeout=120)
    assert proc.returncode == code, output
    assert "the learner checkpoints" in output and (out / "checkpoint.msgpack").is_file(), output
    assert not [c for c in children if _alive(c)]


@pytest.mark.timeout(400)
def test_no_service_outlives_a_killed_train(tmp_path):
    proc, out, children = _start_train(tmp_path, "t-stop-kill")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    wait_for(lambda: not [c for c in children if _alive(c)], 90, message="every service gone after train's SIGKILL")
    assert (out / "checkpoint.msgpack").is_file()      # the learner stopped as on any SIGTERM: it checkpointed
