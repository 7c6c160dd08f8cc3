"""``acch-servo get KEY_EXPR``: ask the queryables on a key expression, print every reply.

With ``--secrets``, it first waits (at most a few seconds) for the learner's latest signed status of
the run the key names, so a reply older than what that status announced (a table or codebook a
router kept and replays) is shown ``refused: replayed``, not ``signed_by``."""

from __future__ import annotations

import argparse

from services.errors import UsageError
from services.session import attachment_of, identity, open_session

from protocol import keys
from protocol.messages import LearnerStatus, ProtocolError, decode

from . import Freshness, add_common_arguments, describe, print_line

STATUS_WAIT_S = 3.0      # the longest get waits for the learner's status before asking


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)


def run(args: argparse.Namespace) -> int:
    import zenoh

    replies = 0
    login = identity(args, "get")
    freshness = Freshness()
    with open_session(args, "get", login=login) as session:
        if login.verifier is not None:
            _learners_word(session, args.key, login.verifier, freshness)
        try:
            answers = session.get(args.key, timeout=args.timeout or 10.0,
                                  consolidation=zenoh.ConsolidationMode.NONE)
        except Exception as exc:  # noqa: BLE001
            raise UsageError(f"{args.key!r} is not a key expression zenoh accepts ({exc})") from None
        for answer in answers:
            if answer.ok is not None:
                sample = answer.ok
                print_line(describe(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), args.full,
                                    login.verifier, attachment_of(sample), freshness))
            else:
                print_line({"key": args.key, "error": answer.err.payload.to_string()[:500]})
            replies += 1
    if not replies:
        raise UsageError(f"no queryable answered {args.key!r} (is the run up, and the key right?)")
    return 0


def _learners_word(session, key: str, verifier, freshness: Freshness) -> None:
    """The learner's latest signed status of the run ``key`` names (``acchservo/RUN/...``), into
    ``freshness``: what a reply must not be older than. Nothing when none comes in time."""
    import threading

    parts = key.split("/")
    if len(parts) < 3 or parts[0] != keys.ROOT or "*" in parts[1]:
        return
    got = threading.Event()

    def on_status(sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            verifier.signer(str(sample.key_expr), payload, attachment_of(sample))
            status = decode(payload, LearnerStatus, run_id=parts[1])
        except ProtocolError:
            return
        if freshness.verdict(str(sample.key_expr), status) is None:
            got.set()
    sub = session.declare_subscriber(keys.learner_status(parts[1]), on_status)
    try:
        got.wait(STATUS_WAIT_S)
    finally:
        sub.undeclare()
