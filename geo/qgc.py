"""QGroundControl interchange: routes to ``.plan`` and ``QGC WPL 110``, areas from geofences.

So operators can open a planned or flown route in the ground station they already use,
and draw the mission area there: ``read_plan_geofence`` turns a ``.plan`` file's geofence
(inclusion polygons and circles; exclusion ones become holes) into a MissionArea.

Altitudes of route waypoints are metres above home (MAV_FRAME_GLOBAL_RELATIVE_ALT); the
home line / plannedHomePosition carries the home's altitude above mean sea level.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pyproj import Geod

from geo.area import MissionArea
from geo.errors import GeoError

if TYPE_CHECKING:
    from geo.grid import Cell, CoverageGrid
    from geo.mission import Mission

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_TAKEOFF = 22
MAV_FRAME_GLOBAL = 0
MAV_FRAME_MISSION = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_TYPE_QUADROTOR = 2
#: firmware name -> MAV_AUTOPILOT value QGC stores as firmwareType
FIRMWARE = {"ardupilot": 3, "px4": 12, "generic": 0}
_CIRCLE_VERTICES = 64
_GEOD = Geod(ellps="WGS84")


@dataclass(frozen=True)
class Waypoint:
    """A route point: (lat, lon) degrees, ``alt`` metres above home, ``hold`` seconds."""

    lat: float
    lon: float
    alt: float
    hold: float = 0.0


@dataclass(frozen=True)
class MissionItem:
    """One MAVLink mission item as both file formats store it (params 1..7, x=lat, y=lon)."""

    command: int
    frame: int
    params: tuple[float, float, float, float, float, float, float]
    autocontinue: bool = True


def route_from_cells(grid: CoverageGrid, cells: Iterable[Cell], alt: float) -> list[Waypoint]:
    """Waypoints at the centres of ``cells`` (row, col), all at ``alt`` metres above home."""
    cells = list(cells)
    if not cells:
        return []
    rows, cols = np.array(cells, dtype=np.int64).T
    lats, lons = grid.cell_centers(rows, cols)
    return [Waypoint(float(a), float(b), float(alt)) for a, b in zip(lats, lons, strict=True)]


def sweep_cells(grid: CoverageGrid) -> list[Cell]:
    """A boustrophedon (lawn-mower) order over the grid's free cells: row 0 by increasing
    col, row 1 by decreasing col, and so on; no-go cells are skipped. A planned route to
    preview or fly when no policy is involved."""
    out: list[Cell] = []
    for r in range(grid.rows):
        cols = range(grid.cols) if r % 2 == 0 else range(grid.cols - 1, -1, -1)
        out += [(r, c) for c in cols if not grid.nogo[r, c]]
    return out


def mission_items(
    route: Sequence[Waypoint],
    home: tuple[float, float, float],
    *,
    acceptance_radius: float = 2.0,
    takeoff_alt: float | None = None,
    rtl: bool = True,
    firmware: str = "ardupilot",
) -> list[MissionItem]:
    """The route as mission items: optional takeoff, one NAV_WAYPOINT per point, optional
    return-to-launch. Yaw is left to the autopilot (0 for ArduPilot, which ignores it;
    NaN, "keep heading", for PX4)."""
    if firmware not in FIRMWARE:
        raise GeoError(f"qgc: firmware must be one of {', '.join(FIRMWARE)}, got {firmware!r}")
    if not acceptance_radius > 0:
        raise GeoError(f"qgc: acceptance_radius must be > 0, got {acceptance_radius}")
    yaw = math.nan if firmware == "px4" else 0.0
    items: list[MissionItem] = []
    if takeoff_alt is not None:
        if not takeoff_alt > 0:
            raise GeoError(f"qgc: takeoff_alt must be > 0, got {takeoff_alt}")
        items.append(
            MissionItem(
                MAV_CMD_NAV_TAKEOFF,
                MAV_FRAME_GLOBAL_RELATIVE_ALT,
                (0.0, 0.0, 0.0, yaw, home[0], home[1], float(takeoff_alt)),
            )
        )
    for i, wp in enumerate(route):
        if not (math.isfinite(wp.lat) and math.isfinite(wp.lon) and math.isfinite(wp.alt)):
            raise GeoError(f"qgc: route point {i} is not finite: {wp}")
        items.append(
            MissionItem(
                MAV_CMD_NAV_WAYPOINT,
                MAV_FRAME_GLOBAL_RELATIVE_ALT,
                (float(wp.hold), float(acceptance_radius), 0.0, yaw, wp.lat, wp.lon, wp.alt),
            )
        )
    if rtl:
        items.append(MissionItem(MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV_FRAME_MISSION, (0.0,) * 7))
    return items


def plan_document(
    items: Sequence[MissionItem],
    home: tuple[float, float, float],
    *,
    firmware: str = "ardupilot",
    cruise_speed: float = 8.0,
    hover_speed: float = 5.0,
    fence: MissionArea | None = None,
) -> dict[str, Any]:
    """A QGroundControl ``.plan`` document (JSON-able dict) with the items, the planned
    home position and, when given, the area as inclusion/exclusion polygon geofences."""
    if firmware not in FIRMWARE:
        raise GeoError(f"qgc: firmware must be one of {', '.join(FIRMWARE)}, got {firmware!r}")
    out_items = []
    for n, it in enumerate(items, start=1):
        doc: dict[str, Any] = {
            "type": "SimpleItem",
            "autoContinue": bool(it.autocontinue),
            "command": int(it.command),
            "doJumpId": n,
            "frame": int(it.frame),
            "params": [None if math.isnan(p) else float(p) for p in it.params],
        }
        if it.frame == MAV_FRAME_GLOBAL_RELATIVE_ALT:
            doc.update(
                {"AMSLAltAboveTerrain": None, "Altitude": float(it.params[6]), "AltitudeMode": 1}
            )
        out_items.append(doc)
    polygons = []
    if fence is not None:
        for ring, inclusion in [(r, True) for r in fence.include] + [
            (r, False) for r in fence.exclude
        ]:
            polygons.append(
                {
                    "inclusion": inclusion,
                    "polygon": [[float(a), float(b)] for a, b in ring],
                    "version": 1,
                }
            )
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "QGroundControl",
        "mission": {
            "version": 2,
            "firmwareType": FIRMWARE[firmware],
            "vehicleType": MAV_TYPE_QUADROTOR,
            "cruiseSpeed": float(cruise_speed),
            "hoverSpeed": float(hover_speed),
            "globalPlanAltitudeMode": 1,
            "plannedHomePosition": [float(home[0]), float(home[1]), float(home[2])],
            "items": out_items,
        },
        "geoFence": {"circles": [], "polygons": polygons, "version": 2},
        "rallyPoints": {"points": [], "version": 2},
    }


def wpl_text(items: Sequence[MissionItem], home: tuple[float, float, float]) -> str:
    """The items as ``QGC WPL 110`` text: tab-separated, line 0 the home (absolute alt)."""
    lines = ["QGC WPL 110"]
    rows = [MissionItem(MAV_CMD_NAV_WAYPOINT, MAV_FRAME_GLOBAL, (0.0, 0.0, 0.0, 0.0, *home))]
    for i, it in enumerate(rows + list(items)):
        fields = [str(i), "1" if i == 0 else "0", str(it.frame), str(it.command)]
        fields += [_num(p) for p in it.params] + ["1" if it.autocontinue else "0"]
        lines.append("\t".join(fields))
    return "\n".join(lines) + "\n"


def _num(x: float) -> str:
    return "nan" if math.isnan(x) else repr(float(x))


def read_wpl(text: str) -> tuple[tuple[float, float, float], list[MissionItem]]:
    """Parse ``QGC WPL 110`` text into (home, items); GeoError names the bad line."""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines or not lines[0].startswith("QGC WPL 110"):
        raise GeoError("WPL: first line must be 'QGC WPL 110'")
    parsed: list[MissionItem] = []
    for n, ln in enumerate(lines[1:], start=2):
        f = ln.split()
        if len(f) != 12:
            raise GeoError(f"WPL: line {n}: want 12 fields, got {len(f)}")
        try:
            p = tuple(float(x) for x in f[4:11])
            parsed.append(MissionItem(int(f[3]), int(f[2]), p, f[11] == "1"))  # type: ignore[arg-type]
        except ValueError as exc:
            raise GeoError(f"WPL: line {n}: {exc}") from exc
    if not parsed:
        raise GeoError("WPL: no home line")
    h = parsed[0].params
    return (h[4], h[5], h[6]), parsed[1:]


def read_plan_geofence(text: str, name: str = "") -> MissionArea:
    """MissionArea from a ``.plan`` document's geofence: inclusion polygons (and circles,
    as 64-gons) are the area, exclusion ones its holes. Also reads the older single
    ``geoFence.polygon`` form."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise GeoError(f"plan: not valid JSON ({exc.msg}, line {exc.lineno})") from exc
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise GeoError("plan: not a QGroundControl plan (fileType must be 'Plan')")
    fence = doc.get("geoFence")
    if not isinstance(fence, dict):
        raise GeoError("plan: has no geoFence")
    include: list[list[tuple[float, float]]] = []
    exclude: list[list[tuple[float, float]]] = []
    if isinstance(fence.get("polygon"), list) and fence["polygon"]:
        include.append(_plan_ring(fence["polygon"], "geoFence.polygon"))
    for i, poly in enumerate(fence.get("polygons") or []):
        what = f"geoFence.polygons[{i}]"
        if not isinstance(poly, dict) or not isinstance(poly.get("polygon"), list):
            raise GeoError(f"plan: {what}: needs a 'polygon' list of [lat, lon]")
        (include if poly.get("inclusion", True) else exclude).append(
            _plan_ring(poly["polygon"], what)
        )
    for i, circ in enumerate(fence.get("circles") or []):
        what = f"geoFence.circles[{i}]"
        try:
            c = circ["circle"]
            lat, lon = float(c["center"][0]), float(c["center"][1])
            radius = float(c["radius"])
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise GeoError(
                f"plan: {what}: needs circle.center [lat, lon] and circle.radius"
            ) from exc
        if not radius > 0:
            raise GeoError(f"plan: {what}: radius must be > 0, got {radius}")
        az = np.linspace(0.0, 360.0, _CIRCLE_VERTICES, endpoint=False)
        lo, la, _ = _GEOD.fwd(
            np.full(az.shape, lon), np.full(az.shape, lat), az, np.full(az.shape, radius)
        )
        (include if circ.get("inclusion", True) else exclude).append(list(zip(la, lo, strict=True)))
    if not include:
        raise GeoError("plan: the geofence has no inclusion polygon or circle")
    return MissionArea(include, exclude, name=name)


def _plan_ring(points: Any, what: str) -> list[tuple[float, float]]:
    try:
        return [(float(p[0]), float(p[1])) for p in points]
    except (TypeError, ValueError, IndexError) as exc:
        raise GeoError(f"plan: {what}: vertices must be [lat, lon] numbers") from exc


# -- a mission's route, in one call ---------------------------------------------------


def mission_plan(
    mission: Mission,
    drone_id: str,
    route: Sequence[Waypoint],
    *,
    firmware: str = "ardupilot",
    takeoff: bool = True,
    rtl: bool = True,
) -> tuple[list[MissionItem], tuple[float, float, float]]:
    """(items, home) for one drone's route in a mission: takeoff to its transit layer,
    the route, RTL; home from the mission (else the first route point at 0 m AMSL)."""
    d = mission.drone(drone_id)
    if mission.home is not None:
        home = (mission.home.lat, mission.home.lon, mission.home.alt_amsl)
    elif route:
        home = (route[0].lat, route[0].lon, 0.0)
    else:
        home = (*mission.area.centre, 0.0)
    items = mission_items(
        route,
        home,
        acceptance_radius=mission.acceptance_radius,
        takeoff_alt=d.transit_alt if takeoff else None,
        rtl=rtl,
        firmware=firmware,
    )
    return items, home


def write_route(
    path: str | Path,
    items: Sequence[MissionItem],
    home: tuple[float, float, float],
    **plan_kw: Any,
) -> Path:
    """Write items as ``.plan`` (JSON) or, for ``.waypoints`` / ``.txt``, QGC WPL 110."""
    p = Path(path)
    if p.suffix.lower() == ".plan":
        p.write_text(
            json.dumps(plan_document(items, home, **plan_kw), indent=2) + "\n", encoding="utf-8"
        )
    elif p.suffix.lower() in (".waypoints", ".txt", ".wpl"):
        p.write_text(wpl_text(items, home), encoding="utf-8")
    else:
        raise GeoError(f"{p}: unknown route file type (use .plan, .waypoints or .txt)")
    return p
