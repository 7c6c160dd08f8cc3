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

from conftest import ROOT, free_port, port_open, wait_for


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


def _left(children: list[int]) -> str:
    """The services still alive, by command line (for the failure message)."""
    names = []
    for c in children:
        if _alive(c):
            try:
                with open(f"/proc/{c}/cmdline", "rb") as f:
                    names.append(f"{c}: " + f.read().replace(b"\0", b" ").decode(errors="replace")[-120:])
            except FileNotFoundError:
                pass
    return "; ".join(names)


def _logs(out) -> str:
    """The tail of every service log train wrote."""
    tails = []
    for log in sorted((out / "logs").glob("*.log")) if (out / "logs").is_dir() else []:
        tails.append(f"[{log.name}] " + "\n".join(log.read_text(errors="replace").splitlines()[-40:]))
    return "\n".join(tails)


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
    try:
        wait_for(lambda: not [c for c in children if _alive(c)], 120, message="every service gone after train's SIGKILL")
    except TimeoutError as e:
        left = _left(children)
        for c in children:                      # where they are stuck: their stacks, into their logs
            if _alive(c):
                os.kill(c, signal.SIGUSR1)
        time.sleep(2)
        raise AssertionError(f"{e}; still alive: {left}; logs:\n{_logs(out)}") from None
    assert (out / "checkpoint.msgpack").is_file()      # the learner stopped as on any SIGTERM: it checkpointed


def test_a_service_stuck_after_its_stop_signal_exits_with_its_stacks():
    """A stop request the service's loop never sees (stuck in a call): after the grace period
    it writes where every thread is and exits with 1, instead of outliving its stop."""
    code = ("import time\nfrom services.lifecycle import stop_on_signals\n"
            "stop_on_signals(lambda: None, grace_s=1.0)\nprint('up', flush=True)\n"
            "def stuck_in_a_call():\n    while True: time.sleep(0.1)\nstuck_in_a_call()\n")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "up"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1, err
    assert "stuck_in_a_call" in err, err          # the stack says where it was


@pytest.mark.timeout(300)
def test_a_killed_pytest_leaves_no_service(tmp_path):
    """A test that starts a service itself (Popen of services.cli, not processes.start) and the
    pytest running it killed with SIGKILL: the service goes too (conftest names pytest as the
    parent every service must not outlive)."""
    pidfile, endpoint = tmp_path / "router.pid", f"tcp/127.0.0.1:{free_port()}"
    (tmp_path / "test_inner.py").write_text(
        "import subprocess, sys, time\n"
        f"sys.path.insert(0, {str(ROOT / 'tests')!r})\n"
        "import conftest\n"
        "def test_hangs_with_a_router():\n"
        f"    proc = subprocess.Popen([sys.executable, '-m', 'services.cli', 'router', '-l', {endpoint!r}], "
        f"cwd={str(ROOT)!r})\n"
        f"    open({str(pidfile)!r}, 'w').write(str(proc.pid))\n"
        "    time.sleep(600)\n")
    inner = subprocess.Popen([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path / "test_inner.py")],
                             cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_for(lambda: pidfile.is_file() and pidfile.read_text().strip(), 120, message="the inner test's router")
    router = int(pidfile.read_text())
    wait_for(lambda: port_open(endpoint), 60, message="the router listening (past its start-up)")
    inner.kill()
    inner.wait(timeout=30)
    wait_for(lambda: not _alive(router), 90, message="the router gone after pytest's SIGKILL")


EMBEDDING_PROGRAM = """
import sys, threading, time
from services import processes
started = []
def start():                        # a short-lived thread starts the service, sees it up, then ends
    started.append(processes.start(["router", "-l", sys.argv[1]]))
    processes.wait_for(lambda: processes.port_open(sys.argv[1]), 60, message="the router")
worker = threading.Thread(target=start)
worker.start()
worker.join()
print(started[0].pid, flush=True)   # the thread that forked the router is gone now
time.sleep(600)
"""


def test_a_service_started_from_a_short_lived_thread_lives_until_its_process_dies(tmp_path):
    """The child dies with its parent *process*, not with the thread that started it (Linux's
    parent-death signal fires on the thread's end, which stopped such a service at once)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    program = subprocess.Popen([sys.executable, "-c", EMBEDDING_PROGRAM, endpoint], cwd=ROOT,
                               stdout=subprocess.PIPE, text=True)
    try:
        child = int(program.stdout.readline())
        wait_for(lambda: port_open(endpoint) or not _alive(child), 60, message="the router listening")
        # a stop signal reaches a service at once; a service that lives on for 3 s got none
        for _ in range(30):
            assert _alive(child), "the service stopped when the thread that started it ended"
            time.sleep(0.1)
        assert port_open(endpoint)
        program.kill()                       # the embedding program dies: its service goes too
        program.wait(30)
        wait_for(lambda: not _alive(child), 60, message="the service stopping with its parent process")
    finally:
        if program.poll() is None:
            program.kill()
