"""Errors raised by the coverage world."""

from __future__ import annotations


class WorldError(ValueError):
    """An impossible world: bad sizes, too many agents and points, a step limit too small.

    The CLI reports it as a usage error (exit status 2).
    """
