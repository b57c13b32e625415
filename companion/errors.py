"""Errors the CLI turns into a one-line message and an exit status instead of a traceback."""


class UsageError(Exception):
    """Bad input from the user (arguments, config, mission or instance files): exit status 2."""

    exit_code = 2


class MissionError(Exception):
    """A mission could not be carried out (autopilot refused, link lost, ...): exit status 1."""

    exit_code = 1
