"""Errors the command line turns into one sentence (no traceback): exit status 2 for bad input
(``UsageError``), 1 for a service that had to stop (``ServiceError``, or anything unexpected)."""

from __future__ import annotations


class UsageError(Exception):
    """Bad input from the user: a flag, a file, a value. The message says what to do."""


class ServiceError(Exception):
    """A running service met an error it cannot handle; it has saved what it could."""


def one_sentence(exc: BaseException, limit: int = 300) -> str:
    """An exception as one line: its type and first line, cut at ``limit`` characters."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}{': ' + text if text else ''}"[:limit]


def from_validation(exc, flags: dict[str, str] | None = None) -> UsageError:
    """A pydantic ValidationError of a service's settings, as one sentence naming the flag.

    ``flags`` maps a settings field to its flag where the two names differ; otherwise the
    flag is the field with dashes (``state_budget`` -> ``--state-budget``)."""
    first = exc.errors()[0]
    field = str(first["loc"][-1]) if first["loc"] else ""
    flag = (flags or {}).get(field, "--" + field.replace("_", "-")) if field else ""
    message = first["msg"].removeprefix("Value error, ")
    if "input" in first and field and not isinstance(first["input"], dict):
        message += f" (got {first['input']!r})"
    return UsageError(f"{flag + ': ' if flag else ''}{message}")
