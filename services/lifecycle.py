"""How every service learns that it should stop: SIGTERM or SIGINT (Ctrl-C), or the death of
the process that started it."""

from __future__ import annotations

import faulthandler
import os
import signal
import sys
from typing import Callable

PARENT_ENV = "ACCH_SERVO_PARENT_PID"   # set by processes.start: the pid a child must not outlive
# a service still running this long after its stop signal is stuck (a clean stop, checkpoint
# included, takes about a second): it writes every thread's stack to its log and exits
STOP_GRACE_S = 60.0


def die_with_parent() -> None:
    """When started by ``processes.start`` (``train``, the tests, the benches): receive SIGTERM
    the moment that parent dies, even by SIGKILL (Linux's parent-death signal), so no service
    outlives the command that started it; the service then stops as on any SIGTERM."""
    parent = os.environ.pop(PARENT_ENV, None)     # for this process only: not for what it starts
    if not parent or not parent.isdigit():
        return
    if os.getppid() != int(parent):
        if not _alive(int(parent)):                 # it died before this process got here
            os.kill(os.getpid(), signal.SIGTERM)
        return      # started through something else (a shell, a tool): that one's death is not the parent's
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)      # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return                                       # not Linux: the parent's own stop path remains
    if os.getppid() != int(parent):                 # the parent died between the check and the line above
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
