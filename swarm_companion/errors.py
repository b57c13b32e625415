"""The CLI's own error: misuse of a command (arguments), reported as one line, exit 2."""

from __future__ import annotations


class UsageError(Exception):
    """Bad command-line input: one line on stderr, exit status 2."""

    exit_code = 2
