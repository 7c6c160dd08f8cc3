"""``acch-servo sub`` and ``acch-servo get``: any live topic of a run, one JSON line a sample.

Messages of the project are decoded and printed whole, arrays summarised (dtype, shape, min,
max, mean, and the values when there are at most ``SMALL`` of them; ``--full`` prints every
value); any other payload is shown as its size and encoding (and the text, if it is UTF-8). With
``--secrets`` they log in as the run's read-only viewer and say who signed each sample, and a
signed sample that is not news is shown ``refused`` by why (``Freshness``): a status or summary
no newer than the last on its key, stamped ahead of this clock or a minute before it; a table or
codebook older than what the learner's latest status announced.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from protocol.messages import MAX_STATUS_AGE_S, ProtocolError, decode, not_news
from services.session import add_session_arguments

SMALL = 16


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("key", metavar="KEY_EXPR", help="a zenoh key expression, e.g. 'acchservo/*/monitor/status'")
    parser.add_argument("--full", action="store_true", help="print every array value, not a summary")
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help="stop after this many seconds (default: sub runs until Ctrl-C, get waits 10 s)")
    add_session_arguments(parser)


def _plain(value, full: bool):
    if isinstance(value, np.ndarray):
        summary = {"dtype": value.dtype.str, "shape": list(value.shape)}
        if value.size and value.dtype.kind in "biuf":
            numbers = value.astype(np.float64)
            summary.update(min=float(numbers.min()), max=float(numbers.max()), mean=float(numbers.mean()))
        if full or value.size <= SMALL:
            summary["values"] = value.tolist()
        return summary
    if isinstance(value, dict):
        return {str(k): _plain(v, full) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v, full) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


class Freshness:
    """What a reader has taken so far, to tell news from a replay: the latest stamp of each key's
    statuses and summaries, and what the learner's latest status announced (its version, its
    states)."""

    def __init__(self):
        self.stamps: dict[str, float] = {}
        self.announced: tuple[str, int, int] | None = None   # (learner incarnation, version, states)

    def verdict(self, key: str, message) -> str | None:
        """Why ``message`` (signed, on ``key``) is not news, or None; takes it when it is."""
        if message.kind in ("learner_status", "monitor_status", "episode"):
            reason = not_news(message.wall_time, self.stamps.get(key),
                              max_age=None if message.kind == "episode" else MAX_STATUS_AGE_S)
            if reason is None:
                self.stamps[key] = message.wall_time
                if message.kind == "learner_status":
                    self.announce(message)
            return reason
        if self.announced is not None and message.learner_incarnation == self.announced[0]:
            if message.kind == "qtable" and message.full and message.version < self.announced[1]:
                return "replayed"
            if message.kind == "codebook" and message.total < self.announced[2]:
                return "replayed"
        return None

    def announce(self, status) -> None:
        self.announced = (status.learner_incarnation, status.version, status.n_states)


def describe(key: str, payload: bytes, encoding: str, full: bool = False, verifier=None,
             attachment: bytes | None = None, freshness: Freshness | None = None) -> dict:
    """One sample as a JSON-ready dict: the decoded message, or what can be said of the bytes;
    with a ``verifier`` (``--secrets``), who signed it (``signed_by``) or why the run's keys do
    not vouch for it (``refused``), a replay included (``freshness``)."""
    line = {"key": key, "encoding": encoding, "size": len(payload)}
    if verifier is not None:
        try:
            line["signed_by"] = verifier.signer(key, payload, attachment)
        except ProtocolError as exc:
            line["refused"] = exc.reason
    try:
        message = decode(payload)
    except ProtocolError as exc:
        line["not_a_message"] = exc.reason
        try:
            line["text"] = payload.decode("utf-8")[:2000]
        except UnicodeDecodeError:
            pass
        return line
    line["kind"] = message.kind
    line["message"] = _plain({name: getattr(message, name) for name in type(message).model_fields}, full)
    if "signed_by" in line and freshness is not None:
        reason = freshness.verdict(key, message)
        if reason:
            del line["signed_by"]
            line["refused"] = reason
    return line


def print_line(line: dict) -> None:
    print(json.dumps(line), flush=True)
