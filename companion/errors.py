"""Errors raised by the drone service (autopilot link, bus, perception runtime, planner)."""

from __future__ import annotations


class ConfigError(ValueError):
    """Bad input to the service: its configuration, a mission it was given, a key file.

    One clear line naming the file and field; the CLI reports it as exit status 2.
    """

    exit_code = 2


class MissionError(Exception):
    """A mission could not be carried out (autopilot refused, link lost, ...): exit status 1."""

    exit_code = 1
