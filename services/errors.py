"""Errors the command line turns into one sentence and exit status 2 (no traceback)."""


class UsageError(Exception):
    """Bad input from the user: a flag, a file, a value. The message says what to do."""
