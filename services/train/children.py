"""The run's services as child processes: started, restarted when they die (a crash loop given
up on, as systemd's StartLimitBurst), and stopped in order."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

from services import processes
from services.errors import UsageError
from services.learner import checkpoint
from services.processes import port_open


def wait_listening(endpoint: str, process: subprocess.Popen, timeout: float = 15.0) -> None:
    try:
        processes.wait_for(lambda: port_open(endpoint) or process.poll() is not None, timeout,
                           message=f"the router on {endpoint}")
    except TimeoutError:
        raise UsageError(f"the router did not listen on {endpoint} within {timeout:g} s") from None
    if process.poll() is not None:
        raise UsageError(f"the router exited at start-up (code {process.returncode}); see its log")


MAX_RESTARTS, RESTART_WINDOW_S = 5, 60.0    # a service dying a 6th time within a minute (a crash loop) is
                                            # not restarted again (systemd's StartLimitBurst / IntervalSec)


class Services:
    """The child processes, started and stopped in order."""

    def __init__(self, out: Path):
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.argv: dict[str, list[str]] = {}
        self.restarts: dict[str, list[float]] = {}   # when each was restarted
        self.given_up: set[str] = set()

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        proc = processes.start(argv, self.logs / f"{name}.log", append=name in self.procs)
        self.procs[name], self.argv[name] = proc, list(argv)
        return proc

    def failed(self, name: str) -> bool:
        """Did ``name`` exit unexpectedly (not 0, not from a SIGTERM), and not given up on?"""
        code = self.procs[name].poll()
        return code is not None and code not in (0, -signal.SIGTERM) and name not in self.given_up

    def restart(self, name: str, argv: list[str], why: str) -> bool:
        """Start ``name`` again with ``argv``, unless it was restarted ``MAX_RESTARTS`` times in
        the last ``RESTART_WINDOW_S`` (then it is given up on); says so in one sentence."""
        now = time.time()
        recent = [t for t in self.restarts.get(name, []) if now - t < RESTART_WINDOW_S]
        code = self.procs[name].returncode
        if len(recent) >= MAX_RESTARTS:
            self.given_up.add(name)
            print(f"\ntrain: {name} exited unexpectedly (code {code}), its {MAX_RESTARTS + 1}th time within "
                  f"{RESTART_WINDOW_S:g} s; not restarted again (see {self.logs / (name + '.log')})", flush=True)
            return False
        self.restarts[name] = [*recent, now]
        print(f"\ntrain: {name} exited unexpectedly (code {code}); restarted {why} ({len(recent) + 1} of at "
              f"most {MAX_RESTARTS} within {RESTART_WINDOW_S:g} s; see {self.logs / (name + '.log')})", flush=True)
        self.start(name, argv)
        return True

    def stop(self, names: list[str], timeout: float = 30.0) -> None:
        for name in names:
            proc = self.procs.get(name)
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.time() + timeout
        for name in names:
            proc = self.procs.get(name)
            if proc is None:
                continue
            try:
                proc.wait(max(0.1, deadline - time.time()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def close(self) -> None:
        self.stop(list(self.procs), timeout=10.0)


def resuming(argv: list[str]) -> list[str]:
    """A learner's argv, continuing from its checkpoint when it wrote one."""
    argv = [a for a in argv if a != "--resume"]
    out = Path(argv[argv.index("--out") + 1])
    return [*argv, "--resume"] if (out / checkpoint.CHECKPOINT_NAME).is_file() else argv


def rest_of(argv: list[str], episodes_done: int, steps_done: int) -> list[str] | None:
    """An actor's argv for what is left of its share (None: nothing is)."""
    argv = list(argv)
    for flag, done in (("--episodes", episodes_done), ("--steps", steps_done)):
        if flag in argv:
            i = argv.index(flag) + 1
            left = int(argv[i]) - done
            if left <= 0:
                return None
            argv[i] = str(left)
    return argv
