"""Starting and stopping services as separate processes (train, tests and benchmarks share it)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from services.lifecycle import PARENT_ENV

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def port_open(endpoint: str) -> bool:
    """Whether something accepts TCP connections at a tcp/HOST:PORT endpoint."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    with socket.socket() as sock:
        return sock.connect_ex((host.strip("[]"), int(port))) == 0


def wait_for(condition, timeout: float = 30.0, interval: float = 0.05, message: str = "condition"):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout:g} s waiting for {message}")


def start(argv: list[str], log_path: Path | None = None, env: dict | None = None,
          append: bool = False) -> subprocess.Popen:
    """``acch-servo ARGV`` in its own process (and session, so a terminal's Ctrl-C reaches the
    parent only, which stops the children in order), stopped with SIGTERM if this process dies
    first (``lifecycle.die_with_parent``); ``env``: its environment (default this one's);
    ``append``: to the log (a service started again)."""
    log = open(log_path, "a" if append else "w") if log_path else subprocess.DEVNULL
    try:
        return subprocess.Popen([sys.executable, "-m", "services.cli", *map(str, argv)],
                                stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                                env=dict(env if env is not None else os.environ, PYTHONUNBUFFERED="1",
                                         **{PARENT_ENV: str(os.getpid())}))
    finally:
        if log_path:
            log.close()


def stop(proc: subprocess.Popen, timeout: float = 30.0) -> int:
    """SIGTERM, then SIGKILL after ``timeout``; returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


@contextmanager
def running(argv: list[str], log_path: Path | None = None):
    proc = start(argv, log_path)
    try:
        yield proc
    finally:
        stop(proc)


@contextmanager
def router(endpoint: str, log_path: Path | None = None):
    """A router on ``endpoint``, up and listening inside the block."""
    with running(["router", "-l", endpoint], log_path) as proc:
        wait_for(lambda: port_open(endpoint) or proc.poll() is not None, 15, message=f"router on {endpoint}")
        if proc.poll() is not None:
            raise RuntimeError(f"the router on {endpoint} exited at start-up")
        yield proc


def zenoh_client(endpoint: str, login: dict | None = None):
    """A plain zenoh client session (not the project's flags), for tests and benchmarks;
    ``login``: a run's user and password (``secrets.credentials``)."""
    import zenoh

    from services.session import block_config

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if login is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(login))
    block_config(conf)      # as the services: a loaded machine's slow reader is not a dead one
    return zenoh.open(conf)


def children_by_role(parent: int) -> dict[str, list[int]]:
    """The ``acch-servo`` services ``parent`` started (its child processes), by subcommand."""
    found: dict[str, list[int]] = {}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            argv = (proc / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError, IndexError):
            continue
        if ppid == parent and b"services.cli" in argv[:-1]:
            found.setdefault(argv[argv.index(b"services.cli") + 1].decode(), []).append(int(proc.name))
    return found


def rss_mb(pid: int) -> float | None:
    """A process's resident memory (VmRSS) in MB, or None when it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None
