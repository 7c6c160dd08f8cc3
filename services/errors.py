"""Errors the command line turns into one sentence and exit status 2 (no traceback)."""

from __future__ import annotations


class UsageError(Exception):
    """Bad input from the user: a flag, a file, a value. The message says what to do."""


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
