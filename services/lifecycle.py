"""How every service learns that it should stop: SIGTERM or SIGINT (Ctrl-C), or the death of
the process that started it."""

from __future__ import annotations

import faulthandler
import os
import select
import signal
import sys
import threading
import time
from typing import Callable

PARENT_ENV = "ACCH_SERVO_PARENT_PID"   # set by processes.start: the pid a child must not outlive
# a service still running this long after its stop signal is stuck (a clean stop, checkpoint
# included, takes about a second): it writes every thread's stack to its log and exits
STOP_GRACE_S = 60.0
PARENT_POLL_S = 0.2      # where there is no pidfd: how often a child looks for its parent


def die_with_parent() -> None:
    """When started by ``processes.start`` (``train``, the tests, the benches, a program that
    embeds the project): receive SIGTERM the moment that parent *process* dies, even by SIGKILL,
    so no service outlives the command that started it; the service then stops as on any SIGTERM.

    Not Linux's parent-death signal (``PR_SET_PDEATHSIG``): it fires when the *thread* that
    started the child ends, so a service started from a short-lived thread stopped at once. A
    daemon thread here waits on a pidfd of the parent (``os.pidfd_open``: readable when the
    process exits), or, where there is none, watches for this process being handed to another
    parent."""
    parent = os.environ.pop(PARENT_ENV, None)     # for this process only: not for what it starts
    if not parent or not parent.isdigit():
        return
    pid = int(parent)
    if os.getppid() != pid:
        if not _alive(pid):                 # it died before this process got here
            os.kill(os.getpid(), signal.SIGTERM)
        return      # started through something else (a shell, a tool): that one's death is not the parent's
    try:
        handle = os.pidfd_open(pid)
    except (AttributeError, OSError):
        handle = None

    def wait_for_parent() -> None:
        if handle is not None:
            select.select([handle], [], [])          # returns once the parent has exited
        else:
            while os.getppid() == pid:
                time.sleep(PARENT_POLL_S)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=wait_for_parent, name="die-with-parent", daemon=True).start()
    if os.getppid() != pid:                 # the parent died before the watch began
        os.kill(os.getpid(), signal.SIGTERM)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stop_on_signals(request_stop: Callable[[], None], grace_s: float = STOP_GRACE_S) -> None:
    """Call ``request_stop`` on SIGTERM and SIGINT; the service's loop then ends cleanly. If it
    has not ended ``grace_s`` later, the stacks of its threads go to stderr (its log) and the
    process exits with 1: nothing outlives a stop, even a service stuck in a call. SIGUSR1
    writes the stacks at any time, without stopping (``kill -USR1 PID``: where is it?)."""
    armed = []

    def handler(signum, frame):  # noqa: ARG001
        if grace_s > 0 and not armed:               # from the first signal on: a second does not postpone it
            faulthandler.dump_traceback_later(grace_s, exit=True, file=sys.stderr)
            armed.append(signum)
        request_stop()
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    try:
        faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)
    except (AttributeError, ValueError, OSError):
        pass                                            # no SIGUSR1 here (Windows), or no stderr
