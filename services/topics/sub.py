"""``acch-servo sub KEY_EXPR``: print every sample published on a key expression, as it comes."""

from __future__ import annotations

import argparse
import queue
import threading
import time

from services.errors import UsageError
from services.lifecycle import stop_on_signals
from services.session import attachment_of, identity, open_session

from . import Freshness, add_common_arguments, describe, print_line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument("--count", type=int, default=None, metavar="N", help="stop after N samples")


def run(args: argparse.Namespace) -> int:
    if args.count is not None and args.count < 1:
        raise UsageError(f"--count must be >= 1, got {args.count}")
    stop = threading.Event()
    stop_on_signals(stop.set)
    samples: queue.Queue = queue.Queue(maxsize=10_000)
    deadline = time.time() + args.timeout if args.timeout else float("inf")
    seen = 0
    freshness = Freshness()
    login = identity(args, "sub")
    with open_session(args, "sub", login=login) as session:
        try:
            subscriber = session.declare_subscriber(args.key, lambda s: samples.put(
                (str(s.key_expr), s.payload.to_bytes(), str(s.encoding), attachment_of(s))))
        except Exception as exc:  # noqa: BLE001 - zenoh's error for a bad key expression
            raise UsageError(f"{args.key!r} is not a key expression zenoh accepts ({exc})") from None
        try:
            while not stop.is_set() and time.time() < deadline and (args.count is None or seen < args.count):
                try:
                    key, payload, encoding, attachment = samples.get(timeout=0.1)
                except queue.Empty:
                    continue
                print_line(describe(key, payload, encoding, args.full, login.verifier, attachment, freshness))
                seen += 1
        finally:
            subscriber.undeclare()
    return 0
