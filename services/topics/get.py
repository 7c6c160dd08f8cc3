"""``acch-servo get KEY_EXPR``: ask the queryables on a key expression, print every reply."""

from __future__ import annotations

import argparse

from services.errors import UsageError
from services.session import attachment_of, identity, open_session

from . import add_common_arguments, describe, print_line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)


def run(args: argparse.Namespace) -> int:
    import zenoh

    replies = 0
    login = identity(args, "get")
    with open_session(args, "get", login=login) as session:
        try:
            answers = session.get(args.key, timeout=args.timeout or 10.0,
                                  consolidation=zenoh.ConsolidationMode.NONE)
        except Exception as exc:  # noqa: BLE001
            raise UsageError(f"{args.key!r} is not a key expression zenoh accepts ({exc})") from None
        for answer in answers:
            if answer.ok is not None:
                sample = answer.ok
                print_line(describe(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), args.full,
                                    login.verifier, attachment_of(sample)))
            else:
                print_line({"key": args.key, "error": answer.err.payload.to_string()[:500]})
            replies += 1
    if not replies:
        raise UsageError(f"no queryable answered {args.key!r} (is the run up, and the key right?)")
    return 0
