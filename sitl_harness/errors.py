"""Errors raised by the simulation harness: bad scenes, sequences and simulation settings."""

from __future__ import annotations


class HarnessError(ValueError):
    """A simulation, scene or sequence setting (or folder) the harness cannot use.

    One clear line; the CLI reports it as a usage error (exit 2).
    """
