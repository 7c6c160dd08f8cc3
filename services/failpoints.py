"""Failpoints: named places where a test holds a service so that it dies exactly there.

``ACCH_FAILPOINT=NAME`` or ``NAME:K``: the K-th time (default the first) the service passes
``failpoint(NAME)`` it prints ``failpoint NAME: holding`` and sleeps ``ACCH_FAILPOINT_S``
seconds (default 600), for the test to ``kill -9`` it mid-way (FoundationDB's and TiKV's
failpoints, in a few lines). Unset, ``failpoint`` does nothing. The learner's: ``apply`` (a
batch applied, its bookkeeping not yet), ``checkpoint`` (a checkpoint being written, not yet in
place), ``plan`` (a planning round).
"""

from __future__ import annotations

import os
import time

_SPEC = os.environ.get("ACCH_FAILPOINT", "")
_NAME, _, _COUNT = _SPEC.partition(":")
_left = int(_COUNT) if _COUNT.isdigit() else 1


def failpoint(name: str) -> None:
    global _left
    if not _NAME or name != _NAME or _left <= 0:
        return
    _left -= 1
    if _left == 0:
        print(f"failpoint {name}: holding", flush=True)
        time.sleep(float(os.environ.get("ACCH_FAILPOINT_S", "600")))
