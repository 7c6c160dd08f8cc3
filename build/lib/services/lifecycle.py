"""How every service learns that it should stop: SIGTERM or SIGINT (Ctrl-C)."""

from __future__ import annotations

import signal
from typing import Callable


def stop_on_signals(request_stop: Callable[[], None]) -> None:
    """Call ``request_stop`` on SIGTERM and SIGINT; the service's loop then ends cleanly."""
    def handler(signum, frame):  # noqa: ARG001
        request_stop()
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
