"""Errors raised by geo: bad areas, grids, cameras and mission files."""

from __future__ import annotations


class GeoError(ValueError):
    """Input that geo cannot represent well or that is malformed (one clear line).

    The CLI reports it like a usage error (exit status 2). Subclasses: MissionFileError.
    """


class FieldError(GeoError):
    """One bad value of some input (a file, a table, an argument), in the one wording
    ``FILE: FIELD: problem`` (geo.schema raises it; empty parts are left out).
    ``source``, ``field`` (the dotted field name, "" for file-level problems) and
    ``problem`` are kept."""

    def __init__(self, source: str, field: str, problem: str) -> None:
        self.source = source
        self.field = field
        self.problem = problem
        super().__init__(": ".join(p for p in (source, field, problem) if p))


class MissionFileError(FieldError):
    """A mission file (or an area/plan file it names) is malformed.

    The message names the file and the field: ``mission.toml: altitudes.cover: must be > 0,
    got -5``.
    """
