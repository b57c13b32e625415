"""Errors raised by geo: bad areas, grids, cameras and mission files."""

from __future__ import annotations


class GeoError(ValueError):
    """Input that geo cannot represent well or that is malformed (one clear line).

    The CLI reports it like a usage error (exit status 2). Subclasses: MissionFileError.
    """


class MissionFileError(GeoError):
    """A mission file (or an area/plan file it names) is malformed.

    The message names the file and the field: ``mission.toml: altitudes.cover: must be > 0,
    got -5``. ``field`` holds the dotted field name ("" for file-level problems).
    """

    def __init__(self, source: str, field: str, problem: str) -> None:
        self.source = source
        self.field = field
        self.problem = problem
        where = f"{source}: {field}: " if field else f"{source}: "
        super().__init__(where + problem)
