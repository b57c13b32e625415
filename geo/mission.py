"""Mission files: one TOML document that says what to cover, with whom, and how high.

The reference is docs/mission-file.md. ``load_mission(path)`` / ``loads_mission(text,
base_dir)`` return a frozen ``Mission``; every problem raises MissionFileError naming the
file and the field, e.g. ``mission.toml: altitudes.cover: must be > 0, got -5``.
``Mission.to_toml()`` writes a self-contained copy (the area inlined as GeoJSON) that can
be sent to the swarm and loaded anywhere.
"""

from __future__ import annotations

import datetime
import json
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geo.area import MissionArea
from geo.camera import Camera
from geo.errors import GeoError, MissionFileError
from geo.grid import CoverageGrid

#: Home must lie within this distance (metres) of the area centre (catches sign typos).
MAX_HOME_DISTANCE_M = 50_000.0
_ID_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_DRONE_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")  # used in MQTT topics: no / + #
_REQUIRED = object()


@dataclass(frozen=True)
class Altitudes:
    """Flight altitudes in metres above home: ``transit`` to and from the area, ``cover``
    while covering, and ``layer_spacing`` between the drones' altitude layers."""

    transit: float = 40.0
    cover: float = 30.0
    layer_spacing: float = 5.0


@dataclass(frozen=True)
class Speeds:
    """Horizontal speeds in m/s: ``transit`` to and from the area, ``cover`` over it."""

    transit: float = 8.0
    cover: float = 5.0


@dataclass(frozen=True)
class Home:
    """Launch point: (lat, lon) degrees, ``alt_amsl`` metres above mean sea level."""

    lat: float
    lon: float
    alt_amsl: float = 0.0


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

    lat: float
    lon: float
    label: str = ""
    confidence: float = 1.0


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
        raise GeoError(f"mission {self.id}: no drone {drone_id!r} (have {', '.join(d.id for d in self.drones)})")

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
        doc["altitudes"] = {"transit": a.transit, "cover": a.cover, "layer_spacing": a.layer_spacing}
        doc["speeds"] = {"transit": s.transit, "cover": s.cover}
        doc["navigation"] = {"acceptance_radius": self.acceptance_radius}
        if self.home is not None:
            doc["home"] = {"lat": self.home.lat, "lon": self.home.lon, "alt_amsl": self.home.alt_amsl}
        if self._camera_table is not None:
            doc["camera"] = dict(self._camera_table)
        drones = []
        for d in self.drones:
            t: dict[str, Any] = {"id": d.id, "cover_altitude": d.cover_alt, "transit_altitude": d.transit_alt}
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


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission TOML file; paths inside it are relative to its folder."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")  # tolerate a byte-order mark
    except OSError as exc:
        raise MissionFileError(str(p), "", f"cannot read ({exc.strerror or exc})") from exc
    except UnicodeDecodeError as exc:
        raise MissionFileError(str(p), "", "is not UTF-8 text") from exc
    return loads_mission(text, p.parent, source=p.name)


def loads_mission(text: str, base_dir: str | Path = ".", source: str = "mission.toml") -> Mission:
    """Parse and validate mission TOML ``text``; ``base_dir`` resolves relative paths and
    ``source`` names the text in error messages."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MissionFileError(source, "", f"not valid TOML: {exc}") from exc
    return _Reader(source, Path(base_dir)).mission(doc)


class _Reader:
    """Validates one parsed document; every error names ``source`` and the field path."""

    TOP = ("mission", "area", "grid", "altitudes", "speeds", "navigation", "home", "camera",
           "drones", "interest_points")

    def __init__(self, source: str, base_dir: Path) -> None:
        self.source = source
        self.base_dir = base_dir

    def fail(self, path: str, problem: str) -> MissionFileError:
        section = path.split(".")[0].split("[")[0]
        problem = problem.removeprefix(f"{section}: ")  # "grid: grid: ..." reads badly
        return MissionFileError(self.source, path, problem)

    # primitive readers

    def table(self, doc: Mapping[str, Any], key: str, allowed: tuple[str, ...], required: bool = False) -> dict:
        if key not in doc:
            if required:
                raise self.fail(key, "missing table")
            return {}
        t = doc[key]
        if not isinstance(t, dict):
            raise self.fail(key, f"must be a table, got {_kind(t)}")
        self.known(t, key, allowed)
        return t

    def known(self, t: Mapping[str, Any], path: str, allowed: tuple[str, ...]) -> None:
        for k in t:
            if k not in allowed:
                raise self.fail(f"{path}.{k}", f"unknown key (allowed: {', '.join(allowed)})")

    def number(self, t: Mapping[str, Any], key: str, path: str, default: Any = _REQUIRED, *,
               gt: float | None = None, ge: float | None = None, lt: float | None = None,
               le: float | None = None) -> float:
        where = f"{path}.{key}"
        if key not in t:
            if default is _REQUIRED:
                raise self.fail(where, "missing")
            return default
        v = t[key]
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.fail(where, f"must be a number, got {_kind(v)} {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise self.fail(where, f"must be finite, got {v}")
        for bound, ok, word in ((gt, lambda b: v > b, ">"), (ge, lambda b: v >= b, ">="),
                                (lt, lambda b: v < b, "<"), (le, lambda b: v <= b, "<=")):
            if bound is not None and not ok(bound):
                raise self.fail(where, f"must be {word} {bound:g}, got {v:g}")
        return v

    def string(self, t: Mapping[str, Any], key: str, path: str, default: Any = _REQUIRED,
               pattern: re.Pattern[str] | None = None) -> str:
        where = f"{path}.{key}"
        if key not in t:
            if default is _REQUIRED:
                raise self.fail(where, "missing")
            return default
        v = t[key]
        if not isinstance(v, str):
            raise self.fail(where, f"must be a string, got {_kind(v)} {v!r}")
        if pattern is not None and not pattern.match(v):
            raise self.fail(where, f"{v!r} must match {pattern.pattern}")
        return v

    def latlon(self, t: Mapping[str, Any], path: str) -> tuple[float, float]:
        lat = self.number(t, "lat", path, ge=-90.0, le=90.0)
        lon = self.number(t, "lon", path, ge=-180.0, le=180.0)
        return lat, lon

    # sections

    def mission(self, doc: dict[str, Any]) -> Mission:
        for k, v in doc.items():
            if k not in self.TOP and not isinstance(v, dict):
                raise self.fail(k, f"unknown key (sections: {', '.join(self.TOP)}; other tables are kept as extra)")
        head = self.table(doc, "mission", ("id", "description"), required=True)
        mission_id = self.string(head, "id", "mission", pattern=_ID_RE)
        description = self.string(head, "description", "mission", default="")
        area = self.area(doc)
        g = self.table(doc, "grid", ("cell_size", "rotation"), required=True)
        cell = self.number(g, "cell_size", "grid", gt=0.0)
        rotation = self.number(g, "rotation", "grid", 0.0, gt=-360.0, lt=360.0)
        alt = self.altitudes(doc)
        sp = self.table(doc, "speeds", ("transit", "cover"))
        speeds = Speeds(self.number(sp, "transit", "speeds", Speeds.transit, gt=0.0),
                        self.number(sp, "cover", "speeds", Speeds.cover, gt=0.0))
        nav = self.table(doc, "navigation", ("acceptance_radius",))
        acc = self.number(nav, "acceptance_radius", "navigation", min(2.0, cell / 4.0), gt=0.0)
        if acc >= cell / 2.0:
            raise self.fail("navigation.acceptance_radius",
                            f"must be < half the cell size ({cell / 2:g}), got {acc:g}")
        try:
            grid = CoverageGrid.from_area(area, cell, rotation)
        except GeoError as exc:
            raise self.fail("grid", str(exc)) from exc
        home = self.home(doc, area)
        camera, camera_table = self.camera(doc)
        drones = self.drones(doc, alt)
        points = self.points(doc, grid)
        extra = {k: v for k, v in doc.items() if k not in self.TOP}
        return Mission(
            id=mission_id, area=area, cell_size=cell, rotation_deg=rotation, altitudes=alt,
            speeds=speeds, acceptance_radius=acc, drones=drones, interest_points=points,
            home=home, camera=camera, description=description, extra=extra, source=self.source,
            _camera_table=camera_table, _grid=grid,
        )

    def area(self, doc: dict[str, Any]) -> MissionArea:
        t = self.table(doc, "area", ("file", "geojson", "polygon", "name"), required=True)
        given = [k for k in ("file", "geojson", "polygon") if k in t]
        if len(given) != 1:
            raise self.fail("area", "give exactly one of file, geojson, polygon"
                            + (f" (got {', '.join(given)})" if given else ""))
        name = self.string(t, "name", "area", default="")
        key = given[0]
        try:
            if key == "file":
                rel = self.string(t, "file", "area")
                area = MissionArea.from_file(self.base_dir / rel)
                return MissionArea(area.include, area.exclude, name=name or area.name)
            if key == "geojson":
                v = t["geojson"]
                if not isinstance(v, str | dict):
                    raise self.fail("area.geojson", f"must be a GeoJSON string or table, got {_kind(v)}")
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

    def altitudes(self, doc: dict[str, Any]) -> Altitudes:
        t = self.table(doc, "altitudes", ("transit", "cover", "layer_spacing"))
        cover = self.number(t, "cover", "altitudes", Altitudes.cover, gt=0.0)
        transit = self.number(t, "transit", "altitudes", max(cover, Altitudes.transit), gt=0.0)
        spacing = self.number(t, "layer_spacing", "altitudes", Altitudes.layer_spacing, ge=0.0)
        return Altitudes(transit=transit, cover=cover, layer_spacing=spacing)

    def home(self, doc: dict[str, Any], area: MissionArea) -> Home | None:
        if "home" not in doc:
            return None
        t = self.table(doc, "home", ("lat", "lon", "alt_amsl"))
        lat, lon = self.latlon(t, "home")
        alt = self.number(t, "alt_amsl", "home", 0.0, ge=-500.0, le=9000.0)
        e, n = area.projection.forward(lat, lon)
        d = math.hypot(e, n)
        if not math.isfinite(d) or d > MAX_HOME_DISTANCE_M:
            raise self.fail("home", f"is {d / 1000:.1f} km from the area centre; at most "
                            f"{MAX_HOME_DISTANCE_M / 1000:.0f} km allowed")
        return Home(lat, lon, alt)

    def camera(self, doc: dict[str, Any]) -> tuple[Camera | None, dict | None]:
        if "camera" not in doc:
            return None, None
        keys = ("width", "height", "hfov_deg", "K", "dist", "mount_rpy_deg", "offset_m")
        t = self.table(doc, "camera", keys)
        for k in ("width", "height"):
            v = t.get(k)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise self.fail(f"camera.{k}", f"must be an integer >= 1 pixels, got {v!r}")
        mount = self.vector(t, "mount_rpy_deg", 3)
        offset = self.vector(t, "offset_m", 3)
        kw = {"mount_rpy": tuple(math.radians(a) for a in mount), "offset_m": tuple(offset)}
        try:
            if ("hfov_deg" in t) == ("K" in t):
                raise self.fail("camera", "give exactly one of hfov_deg or K")
            if "hfov_deg" in t:
                if "dist" in t:
                    raise self.fail("camera.dist", "needs K (a calibration), not hfov_deg")
                hfov = self.number(t, "hfov_deg", "camera", gt=0.0, lt=180.0)
                cam = Camera.from_fov(t["width"], t["height"], hfov, **kw)
            else:
                cam = Camera.from_calibration(t["K"], t.get("dist", []), t["width"], t["height"], **kw)
        except MissionFileError:
            raise
        except (GeoError, ValueError, TypeError) as exc:
            raise self.fail("camera", str(exc)) from exc
        return cam, dict(t)

    def vector(self, t: Mapping[str, Any], key: str, n: int) -> list[float]:
        v = t.get(key, [0.0] * n)
        if not isinstance(v, list) or len(v) != n or not all(_is_num(x) and math.isfinite(x) for x in v):
            raise self.fail(f"camera.{key}", f"must be a list of {n} numbers, got {v!r}")
        return [float(x) for x in v]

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
        allowed = ("id", "sysid", "endpoint", "video", "cover_altitude", "transit_altitude")
        for i, d in enumerate(raw):
            path = f"drones[{i}]"
            self.known(d, path, allowed)
            did = self.string(d, "id", path, pattern=_DRONE_ID_RE)
            if did in seen:
                raise self.fail(f"{path}.id", f"duplicate {did!r} (also drones[{seen[did]}])")
            seen[did] = i
            sysid = d.get("sysid")
            if sysid is not None:
                if isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= 255:
                    raise self.fail(f"{path}.sysid", f"must be an integer in 1..255, got {sysid!r}")
                if sysid in sysids:
                    raise self.fail(f"{path}.sysid", f"duplicate {sysid} (also drones[{sysids[sysid]}])")
                sysids[sysid] = i
            endpoint = self.string(d, "endpoint", path, default=None)
            if endpoint is not None and (not endpoint or any(c.isspace() for c in endpoint)):
                raise self.fail(f"{path}.endpoint", f"must be a MAVLink connection string, got {endpoint!r}")
            video = self.string(d, "video", path, default=None)
            cover = self.number(d, "cover_altitude", path, alt.cover + i * alt.layer_spacing, gt=0.0)
            transit = self.number(d, "transit_altitude", path, alt.transit + i * alt.layer_spacing, gt=0.0)
            if cover in layers:
                raise self.fail(f"{path}.cover_altitude",
                                f"{cover:g} m is drones[{layers[cover]}]'s layer too; each drone "
                                "needs its own (set altitudes.layer_spacing > 0)")
            layers[cover] = i
            out.append(DroneSpec(did, cover, transit, sysid, endpoint, video))
        return tuple(out)

    def points(self, doc: dict[str, Any], grid: CoverageGrid) -> tuple[KnownPoint, ...]:
        raw = doc.get("interest_points", [])
        if not isinstance(raw, list) or not all(isinstance(p, dict) for p in raw):
            raise self.fail("interest_points", "must be an array of tables ([[interest_points]])")
        out = []
        for i, p in enumerate(raw):
            path = f"interest_points[{i}]"
            self.known(p, path, ("lat", "lon", "label", "confidence"))
            lat, lon = self.latlon(p, path)
            label = self.string(p, "label", path, default="")
            conf = self.number(p, "confidence", path, 1.0, gt=0.0, le=1.0)
            if not grid.contains(lat, lon):
                raise self.fail(path, f"({lat}, {lon}) is outside the mission area")
            out.append(KnownPoint(lat, lon, label, conf))
        return tuple(out)


def _is_num(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _kind(v: Any) -> str:
    return {dict: "a table", list: "an array", str: "a string", bool: "a boolean"}.get(type(v), type(v).__name__)


# -- a small TOML writer (tomllib only reads) -----------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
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
