"""How every service learns that it should stop: SIGTERM or SIGINT (Ctrl-C), or the death of
the process that started it."""

from __future__ import annotations

import os
import signal
from typing import Callable

PARENT_ENV = "ACCH_SERVO_PARENT_PID"   # set by processes.start: the pid a child must not outlive


def die_with_parent() -> None:
    """When started by ``processes.start`` (``train``, the tests, the benches): receive SIGTERM
    the moment that parent dies, even by SIGKILL (Linux's parent-death signal), so no service
    outlives the command that started it; the service then stops as on any SIGTERM."""
    parent = os.environ.pop(PARENT_ENV, None)     # for this process only: not for what it starts
    if not parent or not parent.isdigit():
        return
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)      # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return                                       # not Linux: the parent's own stop path remains
    if os.getppid() != int(parent):                 # the parent died before the line above
        os.kill(os.getpid(), signal.SIGTERM)


def stop_on_signals(request_stop: Callable[[], None]) -> None:
    """Call ``request_stop`` on SIGTERM and SIGINT; the service's loop then ends cleanly."""
    def handler(signum, frame):  # noqa: ARG001
        request_stop()
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
