"""Mission files: one TOML document that says what to cover, with whom, and how high.

The reference is docs/mission-file.md. ``load_mission(path)`` / ``loads_mission(text,
base_dir)`` return a frozen ``Mission``; every problem raises MissionFileError naming the
file and the field, e.g. ``mission.toml: altitudes.cover: must be > 0, got -5``.
``Mission.to_toml()`` writes a self-contained copy (the area inlined as GeoJSON) that can
be sent to the swarm and loaded anywhere.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geo import schema
from geo.area import MissionArea
from geo.camera import Camera
from geo.errors import GeoError, MissionFileError
from geo.grid import CoverageGrid
from geo.limits import (
    ALT_REL_MAX_M,
    BUS_ID_PATTERN,
    DEFAULT_SUMMARY_K,
    MAX_AREA_FILE_BYTES,
    MAX_MISSION_BYTES,
    MAX_TEXT_FILE_BYTES,
    RESERVED_IDS,
    SPEED_MAX_MS,
    SPEED_MIN_MS,
    SYSID_MAX,
    SYSID_MIN,
    grid_problem,
)
from geo.schema import setting

#: Home must lie within this distance (metres) of the area centre (catches sign typos).
MAX_HOME_DISTANCE_M = 50_000.0
MISSION_ID_PATTERN = r"[A-Za-z0-9_.-]{1,64}"
_ALT = {"gt": 0.0, "le": ALT_REL_MAX_M}  # an altitude the link sends (geo.limits)
_SPEED = {"ge": SPEED_MIN_MS, "le": SPEED_MAX_MS}  # a speed the link commands (geo.limits)


@dataclass(frozen=True)
class Altitudes:
    """Flight altitudes in metres above home: ``transit`` to and from the area, ``cover``
    while covering, and ``layer_spacing`` between the drones' altitude layers."""

    transit: float = setting(40.0, **_ALT)
    cover: float = setting(30.0, **_ALT)
    layer_spacing: float = setting(5.0, ge=0.0, le=ALT_REL_MAX_M)


@dataclass(frozen=True)
class Speeds:
    """Horizontal speeds in m/s: ``transit`` to and from the area, ``cover`` over it."""

    transit: float = setting(8.0, **_SPEED)
    cover: float = setting(5.0, **_SPEED)


@dataclass(frozen=True)
class Home:
    """Launch point: (lat, lon) degrees, ``alt_amsl`` metres above mean sea level."""

    lat: float = setting(ge=-90.0, le=90.0)
    lon: float = setting(ge=-180.0, le=180.0)
    alt_amsl: float = setting(0.0, ge=-500.0, le=9000.0)


@dataclass(frozen=True)
class DroneSpec:
    """One drone of the mission. ``cover_alt``/``transit_alt`` are its own altitude layer
    (metres above home), resolved from [altitudes] unless the file sets them."""

    id: str
    cover_alt: float
    transit_alt: float
    sysid: int | None = None
    endpoint: str | None = None
    video: str | None = None


@dataclass(frozen=True)
class KnownPoint:
    """An interest point known before take-off (lat, lon degrees)."""

    lat: float = setting(ge=-90.0, le=90.0)
    lon: float = setting(ge=-180.0, le=180.0)
    label: str = ""
    confidence: float = setting(1.0, gt=0.0, le=1.0)


@dataclass(frozen=True, eq=False)
class Mission:
    """A validated mission file. ``grid()`` is the coverage grid (built once, at load)."""

    id: str
    area: MissionArea
    cell_size: float
    rotation_deg: float
    altitudes: Altitudes
    speeds: Speeds
    acceptance_radius: float
    drones: tuple[DroneSpec, ...]
    interest_points: tuple[KnownPoint, ...] = ()
    home: Home | None = None
    camera: Camera | None = None
    description: str = ""
    extra: Mapping[str, Any] = field(default_factory=dict)
    source: str = "<mission>"
    _camera_table: Mapping[str, Any] | None = field(default=None, repr=False)
    _grid: CoverageGrid | None = field(default=None, repr=False)

    def grid(self) -> CoverageGrid:
        """The CoverageGrid over ``area`` with ``cell_size`` cells rotated ``rotation_deg``."""
        if self._grid is None:
            object.__setattr__(
                self, "_grid", CoverageGrid.from_area(self.area, self.cell_size, self.rotation_deg)
            )
        assert self._grid is not None
        return self._grid

    def drone(self, drone_id: str) -> DroneSpec:
        """The drone with that id; GeoError if the mission has none."""
        for d in self.drones:
            if d.id == drone_id:
                return d
        raise GeoError(
            f"mission {self.id}: no drone {drone_id!r} (have {', '.join(d.id for d in self.drones)})"
        )

    @property
    def drone_ids(self) -> tuple[str, ...]:
        return tuple(d.id for d in self.drones)

    def interest_cells(self) -> list[tuple[int, int]]:
        """Grid cells (row, col) of the known interest points, in file order."""
        g = self.grid()
        return [c for p in self.interest_points if (c := g.to_cell(p.lat, p.lon)) is not None]

    def to_dict(self) -> dict[str, Any]:
        """The mission as a TOML-shaped dict, area inlined as GeoJSON (see ``to_toml``)."""
        doc: dict[str, Any] = {"mission": {"id": self.id}}
        if self.description:
            doc["mission"]["description"] = self.description
        doc["area"] = {"geojson": json.dumps(self.area.to_geojson(), separators=(",", ":"))}
        if self.area.name:
            doc["area"]["name"] = self.area.name
        doc["grid"] = {"cell_size": self.cell_size, "rotation": self.rotation_deg}
        a, s = self.altitudes, self.speeds
        doc["altitudes"] = {
            "transit": a.transit,
            "cover": a.cover,
            "layer_spacing": a.layer_spacing,
        }
        doc["speeds"] = {"transit": s.transit, "cover": s.cover}
        doc["navigation"] = {"acceptance_radius": self.acceptance_radius}
        if self.home is not None:
            doc["home"] = {
                "lat": self.home.lat,
                "lon": self.home.lon,
                "alt_amsl": self.home.alt_amsl,
            }
        if self._camera_table is not None:
            doc["camera"] = dict(self._camera_table)
        drones = []
        for d in self.drones:
            t: dict[str, Any] = {
                "id": d.id,
                "cover_altitude": d.cover_alt,
                "transit_altitude": d.transit_alt,
            }
            for k in ("sysid", "endpoint", "video"):
                if getattr(d, k) is not None:
                    t[k] = getattr(d, k)
            drones.append(t)
        doc["drones"] = drones
        if self.interest_points:
            doc["interest_points"] = [
                {"lat": p.lat, "lon": p.lon, "label": p.label, "confidence": p.confidence}
                for p in self.interest_points
            ]
        doc.update({k: v for k, v in self.extra.items() if k not in doc})
        return doc

    def to_toml(self) -> str:
        """A self-contained TOML copy: ``loads_mission(m.to_toml())`` gives the same mission
        without the files it was read from (send this text to the swarm)."""
        return dumps_toml(self.to_dict())


# -- loading -------------------------------------------------------------------------


def load_mission(path: str | Path, *, summary_k: int = DEFAULT_SUMMARY_K) -> Mission:
    """Read and validate a mission TOML file; paths inside it are relative to its folder.

    The file must be a regular UTF-8 file of at most geo.limits.MAX_TEXT_FILE_BYTES (a
    FIFO or a device is refused without being read). ``summary_k`` is the bus digest's
    block size the grid must fit (BusConfig.summary_k of the drones that fly it)."""
    p = Path(path)
    text = schema.read_text(
        p, where=schema.Where(str(p), None, MissionFileError), max_bytes=MAX_TEXT_FILE_BYTES
    )
    return loads_mission(text, p.parent, source=p.name, summary_k=summary_k)


def loads_mission(
    text: str,
    base_dir: str | Path = ".",
    source: str = "mission.toml",
    *,
    files: bool = True,
    summary_k: int = DEFAULT_SUMMARY_K,
) -> Mission:
    """Parse and validate mission TOML ``text``; ``base_dir`` resolves relative paths and
    ``source`` names the text in error messages. ``files=False`` (a mission received over
    the bus) refuses any reference to a local file: such a mission must be self-contained
    (``Mission.to_toml()``) and nothing outside ``text`` is read."""
    where = schema.Where(source, Path(base_dir), MissionFileError)
    if len(text.encode("utf-8", "surrogatepass")) > MAX_TEXT_FILE_BYTES:
        raise where.fail("", f"is more than {MAX_TEXT_FILE_BYTES} bytes")
    doc = schema.loads_toml(text, where=where)
    mission = _Reader(where, files, summary_k).mission(doc)
    size = len(mission.to_toml().encode())
    if size > MAX_MISSION_BYTES:
        raise where.fail(
            "",
            f"its self-contained copy (mission-file inline) is {size} bytes; a mission "
            f"sent to the swarm is at most {MAX_MISSION_BYTES}: simplify the area",
        )
    return mission


# The tables of the file whose shape is not a public dataclass above: declared the same way.


@dataclass(frozen=True)
class _Head:
    id: str = setting(pattern=MISSION_ID_PATTERN)
    description: str = ""


@dataclass(frozen=True)
class _Grid:
    cell_size: float = setting(gt=0.0)
    rotation: float = setting(0.0, gt=-360.0, lt=360.0)


@dataclass(frozen=True)
class _Navigation:
    acceptance_radius: float | None = setting(None, gt=0.0)


@dataclass(frozen=True)
class _Drone:
    id: str = setting(
        pattern=BUS_ID_PATTERN, reserved=RESERVED_IDS
    )  # a bus id: one MQTT topic level
    sysid: int | None = setting(None, ge=SYSID_MIN, le=SYSID_MAX)
    endpoint: str | None = None
    video: str | None = None
    cover_altitude: float | None = setting(None, **_ALT)
    transit_altitude: float | None = setting(None, **_ALT)


@dataclass(frozen=True)
class _Camera:
    width: int = setting(ge=1)
    height: int = setting(ge=1)
    hfov_deg: float | None = setting(None, gt=0.0, lt=180.0)
    K: list[list[float]] | None = None  # noqa: N815 - OpenCV's name
    dist: list[float] | None = None
    mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


class _Reader:
    """Validates one parsed document; every error names the source and the field path."""

    TOP = (
        "mission",
        "area",
        "grid",
        "altitudes",
        "speeds",
        "navigation",
        "home",
        "camera",
        "drones",
        "interest_points",
    )

    def __init__(self, where: schema.Where, files: bool, summary_k: int) -> None:
        self.where = where
        self.source = where.source
        self.files = files
        self.summary_k = summary_k

    def fail(self, path: str, problem: str) -> MissionFileError:
        section = path.split(".")[0].split("[")[0]
        problem = problem.removeprefix(f"{section}: ")  # "grid: grid: ..." reads badly
        return MissionFileError(self.source, path, problem)

    def table(self, doc: Mapping[str, Any], key: str, required: bool = False) -> dict:
        if key not in doc:
            if required:
                raise self.fail(key, "missing table")
            return {}
        t = doc[key]
        if not isinstance(t, dict):
            raise self.fail(key, f"must be a table, got {schema.kind(t)}")
        return t

    def build(self, cls: type, t: Any, path: str) -> Any:
        return schema.build(cls, t, path=path, where=self.where)

    # sections

    def mission(self, doc: dict[str, Any]) -> Mission:
        for k, v in doc.items():
            if k not in self.TOP and not isinstance(v, dict):
                raise self.fail(
                    k,
                    f"unknown key (sections: {', '.join(self.TOP)}; other tables are kept as extra)",
                )
        head = self.build(_Head, self.table(doc, "mission", required=True), "mission")
        area = self.area(doc)
        g = self.build(_Grid, self.table(doc, "grid", required=True), "grid")
        cell, rotation = g.cell_size, g.rotation
        alt = self.altitudes(doc)
        speeds = self.build(Speeds, self.table(doc, "speeds"), "speeds")
        nav = self.build(_Navigation, self.table(doc, "navigation"), "navigation")
        acc = min(2.0, cell / 4.0) if nav.acceptance_radius is None else nav.acceptance_radius
        if acc >= cell / 2.0:
            raise self.fail(
                "navigation.acceptance_radius",
                f"must be < half the cell size ({cell / 2:g}), got {acc:g}",
            )
        try:
            grid = CoverageGrid.from_area(area, cell, rotation)
        except GeoError as exc:
            raise self.fail("grid", str(exc)) from exc
        problem = grid_problem(grid.rows, grid.cols, self.summary_k)
        if problem is not None:
            raise self.fail("grid", problem)
        home = self.home(doc, area)
        camera, camera_table = self.camera(doc)
        drones = self.drones(doc, alt)
        points = self.points(doc, grid)
        extra = {k: v for k, v in doc.items() if k not in self.TOP}
        return Mission(
            id=head.id,
            area=area,
            cell_size=cell,
            rotation_deg=rotation,
            altitudes=alt,
            speeds=speeds,
            acceptance_radius=acc,
            drones=drones,
            interest_points=points,
            home=home,
            camera=camera,
            description=head.description,
            extra=extra,
            source=self.source,
            _camera_table=camera_table,
            _grid=grid,
        )

    def area(self, doc: dict[str, Any]) -> MissionArea:
        t = self.table(doc, "area", required=True)
        schema.known_keys(t, ("file", "geojson", "polygon", "name"), path="area", where=self.where)
        given = [k for k in ("file", "geojson", "polygon") if k in t]
        if len(given) != 1:
            raise self.fail(
                "area",
                "give exactly one of file, geojson, polygon"
                + (f" (got {', '.join(given)})" if given else ""),
            )
        name = schema.check(t.get("name", ""), str, name="area.name", where=self.where)
        key = given[0]
        try:
            if key == "file":
                return self.area_file(t, name)
            if key == "geojson":
                v = t["geojson"]
                if not isinstance(v, str | dict):
                    raise self.fail(
                        "area.geojson", f"must be a GeoJSON string or table, got {schema.kind(v)}"
                    )
                if isinstance(v, str):
                    v = schema.loads_json(v, where=self.where, name="area.geojson", what="GeoJSON")
                return MissionArea.from_geojson(v, name=name)
            pts = t["polygon"]
            if not isinstance(pts, list) or not all(
                isinstance(p, list) and len(p) == 2 and all(_is_num(x) for x in p) for p in pts
            ):
                raise self.fail("area.polygon", "must be a list of [lat, lon] number pairs")
            return MissionArea([pts], name=name)
        except MissionFileError:
            raise
        except GeoError as exc:
            raise self.fail(f"area.{key}", str(exc)) from exc

    def area_file(self, t: Mapping[str, Any], name: str) -> MissionArea:
        """The area from the file ``area.file`` names (relative to the mission's folder),
        read once, bounded, as UTF-8; never for a mission that must be self-contained."""
        rel = schema.check(
            t["file"], str, schema.Rule(nonempty=True), name="area.file", where=self.where
        )
        if not self.files:
            raise self.fail(
                "area.file",
                f"{rel!r}: a mission sent over the bus must be self-contained "
                "(no file references); send the output of `mission-file inline`",
            )
        suffix = Path(rel).suffix.lower()
        if suffix not in (".geojson", ".json", ".kml", ".plan"):
            raise self.fail(
                "area.file",
                f"{rel}: unknown area file type {suffix!r} (use .geojson, .json, .kml or .plan)",
            )
        text = schema.read_text(
            rel, where=self.where, name="area.file", max_bytes=MAX_AREA_FILE_BYTES
        )
        stem = name or Path(rel).stem
        try:
            if suffix == ".kml":
                return MissionArea.from_kml(text.encode("utf-8"), name=stem)
            what = "plan" if suffix == ".plan" else "GeoJSON"
            parsed = schema.loads_json(text, where=schema.Where(error=GeoError), what=what)
            if suffix == ".plan":
                from geo.qgc import read_plan_geofence

                return read_plan_geofence(text, name=stem)
            return MissionArea.from_geojson(parsed, name=stem)
        except GeoError as exc:
            raise self.fail("area.file", f"{rel}: {exc}") from exc

    def altitudes(self, doc: dict[str, Any]) -> Altitudes:
        t = self.table(doc, "altitudes")
        alt = self.build(Altitudes, t, "altitudes")
        if "transit" not in t:
            alt = dataclasses.replace(alt, transit=max(alt.cover, Altitudes.transit))
        return alt

    def home(self, doc: dict[str, Any], area: MissionArea) -> Home | None:
        if "home" not in doc:
            return None
        home = self.build(Home, self.table(doc, "home"), "home")
        e, n = area.projection.forward(home.lat, home.lon)
        d = math.hypot(e, n)
        if not math.isfinite(d) or d > MAX_HOME_DISTANCE_M:
            raise self.fail(
                "home",
                f"is {d / 1000:.1f} km from the area centre; at most "
                f"{MAX_HOME_DISTANCE_M / 1000:.0f} km allowed",
            )
        return home

    def camera(self, doc: dict[str, Any]) -> tuple[Camera | None, dict | None]:
        if "camera" not in doc:
            return None, None
        t = self.table(doc, "camera")
        c = self.build(_Camera, t, "camera")
        kw = {
            "mount_rpy": tuple(math.radians(a) for a in c.mount_rpy_deg),
            "offset_m": tuple(c.offset_m),
        }
        try:
            if (c.hfov_deg is None) == (c.K is None):
                raise self.fail("camera", "give exactly one of hfov_deg or K")
            if c.hfov_deg is not None:
                if c.dist is not None:
                    raise self.fail("camera.dist", "needs K (a calibration), not hfov_deg")
                cam = Camera.from_fov(c.width, c.height, c.hfov_deg, **kw)
            else:
                cam = Camera.from_calibration(c.K, c.dist or [], c.width, c.height, **kw)
        except MissionFileError:
            raise
        except (GeoError, ValueError, TypeError) as exc:
            raise self.fail("camera", str(exc)) from exc
        return cam, dict(t)

    def drones(self, doc: dict[str, Any], alt: Altitudes) -> tuple[DroneSpec, ...]:
        raw = doc.get("drones")
        if raw is None:
            raise self.fail("drones", "missing: add at least one [[drones]] entry with an id")
        if not isinstance(raw, list) or not raw or not all(isinstance(d, dict) for d in raw):
            raise self.fail("drones", "must be a non-empty array of tables ([[drones]])")
        out: list[DroneSpec] = []
        seen: dict[str, int] = {}
        sysids: dict[int, int] = {}
        layers: dict[float, int] = {}
        for i, table in enumerate(raw):
            path = f"drones[{i}]"
            d = self.build(_Drone, table, path)
            if d.id in seen:
                raise self.fail(f"{path}.id", f"duplicate {d.id!r} (also drones[{seen[d.id]}])")
            seen[d.id] = i
            if d.sysid is not None:
                if d.sysid in sysids:
                    raise self.fail(
                        f"{path}.sysid", f"duplicate {d.sysid} (also drones[{sysids[d.sysid]}])"
                    )
                sysids[d.sysid] = i
            if d.endpoint is not None and (not d.endpoint or any(c.isspace() for c in d.endpoint)):
                raise self.fail(
                    f"{path}.endpoint", f"must be a MAVLink connection string, got {d.endpoint!r}"
                )
            cover = (
                alt.cover + i * alt.layer_spacing if d.cover_altitude is None else d.cover_altitude
            )
            transit = (
                alt.transit + i * alt.layer_spacing
                if d.transit_altitude is None
                else d.transit_altitude
            )
            for key, value in (("cover_altitude", cover), ("transit_altitude", transit)):
                if value > ALT_REL_MAX_M:  # a layer above what the link sends (geo.limits)
                    raise self.fail(
                        f"{path}.{key}",
                        f"{value:g} m is above the {ALT_REL_MAX_M:g} m the "
                        "autopilot link sends; lower altitudes or layer_spacing",
                    )
            if cover in layers:
                raise self.fail(
                    f"{path}.cover_altitude",
                    f"{cover:g} m is drones[{layers[cover]}]'s layer too; each drone "
                    "needs its own (set altitudes.layer_spacing > 0)",
                )
            layers[cover] = i
            out.append(DroneSpec(d.id, cover, transit, d.sysid, d.endpoint, d.video))
        return tuple(out)

    def points(self, doc: dict[str, Any], grid: CoverageGrid) -> tuple[KnownPoint, ...]:
        raw = doc.get("interest_points", [])
        if not isinstance(raw, list) or not all(isinstance(p, dict) for p in raw):
            raise self.fail("interest_points", "must be an array of tables ([[interest_points]])")
        out = []
        for i, table in enumerate(raw):
            path = f"interest_points[{i}]"
            p = self.build(KnownPoint, table, path)
            if not grid.contains(p.lat, p.lon):
                raise self.fail(path, f"({p.lat}, {p.lon}) is outside the mission area")
            out.append(p)
        return tuple(out)


def _is_num(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


# -- a small TOML writer (tomllib only reads) -----------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return (
            repr(v)
            if math.isfinite(v)
            else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
        )
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a JSON string is a valid TOML basic string
    if isinstance(v, datetime.date | datetime.time):  # datetime is a date
        return v.isoformat()
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def dumps_toml(doc: Mapping[str, Any]) -> str:
    """Write a dict of tables / arrays of tables of plain values as TOML text."""
    lines: list[str] = []
    for name, body in doc.items():
        if isinstance(body, dict):
            lines.append(f"[{_toml_key(name)}]")
            lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in body.items()]
        elif isinstance(body, list) and body and all(isinstance(x, dict) for x in body):
            for item in body:
                lines.append(f"[[{_toml_key(name)}]]")
                lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in item.items()]
                lines.append("")
            continue
        else:
            raise TypeError(f"top-level {name!r} must be a table or an array of tables")
        lines.append("")
    return "\n".join(lines)
