"""Errors a user can act on.

`UsageError` (exit code 2) is bad usage or bad input: a missing file, a broken
DBC, an unknown interface, a config key out of range. Its message says what was
wrong, where, and what to do. Anything else that escapes a command is a runtime
failure (exit code 1).
"""


class UsageError(Exception):
    """Bad usage or input; the CLI prints the message and exits with code 2."""

    exit_code = 2
