"""`swarm-companion mission-file`: check a mission file, inline it, export routes to QGC.

    swarm-companion mission-file check FILE
    swarm-companion mission-file inline FILE > self-contained.toml
    swarm-companion mission-file grid FILE -o grid.geojson                   # the cells, no-go marked
    swarm-companion mission-file export FILE --drone uav1 -o uav1.plan        # lawn-mower sweep
    swarm-companion mission-file export FILE --drone uav1 --cells "0,0 0,1 1,1" -o r.waypoints
    swarm-companion mission-file export FILE --drone uav1 --track flown.csv -o flown.plan

``.plan`` files (QGroundControl JSON, with the area as geofence) or ``.waypoints`` /
``.txt`` (QGC WPL 110). A flown track is a CSV of lat,lon,alt (metres above home) rows; a
header line is allowed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from swarm_companion.errors import UsageError


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    sub.required = True
    ck = sub.add_parser("check", help="validate a mission file and summarise it")
    ck.add_argument("file", type=Path, help="mission TOML")
    ck.add_argument(
        "--config",
        "-c",
        type=Path,
        help="a drone's drone.toml: check as `run` with it would (its drone id, bus.summary_k, "
        "its perception weights)",
    )
    il = sub.add_parser("inline", help="print a self-contained copy (area inlined) to stdout")
    il.add_argument("file", type=Path, help="mission TOML")
    gr = sub.add_parser("grid", help="write the coverage grid's cells as GeoJSON (row, col, nogo)")
    gr.add_argument("file", type=Path, help="mission TOML")
    gr.add_argument("-o", "--out", type=Path, required=True, help="output .geojson")
    ex = sub.add_parser("export", help="write a drone's route as a QGC .plan or QGC WPL 110 file")
    ex.add_argument("file", type=Path, help="mission TOML")
    ex.add_argument(
        "--drone", required=True, help="drone id from the mission (its altitude layer is used)"
    )
    src = ex.add_mutually_exclusive_group()
    src.add_argument(
        "--cells", help='cells to visit, "row,col row,col ..." (default: a lawn-mower sweep)'
    )
    src.add_argument("--track", type=Path, help="a flown track: CSV of lat,lon,alt rows")
    ex.add_argument(
        "-o", "--out", type=Path, required=True, help="output .plan, .waypoints or .txt"
    )
    ex.add_argument("--firmware", choices=["ardupilot", "px4", "generic"], default="ardupilot")
    ex.add_argument("--no-takeoff", action="store_true", help="no takeoff item first")
    ex.add_argument("--no-rtl", action="store_true", help="no return-to-launch item last")


def _load(path: Path, config: Path | None = None):
    """The mission as the service loads it (the same checks and limits: what passes flies);
    with a drone's config, exactly as `run --config` would load it."""
    from geo import GeoError
    from geo.mission import load_mission

    if config is not None:
        from companion.config import load_config, load_mission_for
        from companion.perception import perception_needed, pipeline_for

        cfg = load_config(config)
        mission = load_mission_for(cfg, path)
        if perception_needed(cfg, mission):  # the weights `run` would load and check
            pipeline_for(cfg)
        return mission
    try:
        return load_mission(path)
    except GeoError as exc:
        raise UsageError(str(exc)) from None


def _parse_cells(text: str, grid) -> list[tuple[int, int]]:
    cells = []
    for tok in text.replace(";", " ").split():
        try:
            r, c = (int(x) for x in tok.split(","))
        except ValueError:
            raise UsageError(f"--cells: {tok!r} is not row,col") from None
        if not (0 <= r < grid.rows and 0 <= c < grid.cols):
            raise UsageError(f"--cells: ({r}, {c}) is off the {grid.rows} x {grid.cols} grid")
        cells.append((r, c))
    if not cells:
        raise UsageError("--cells: no cells given")
    return cells


def _read_track(path: Path) -> list:
    from geo import schema
    from geo.qgc import Waypoint

    lines = schema.read_text(path, where=schema.Where(str(path), None, UsageError)).splitlines()
    out = []
    for n, line in enumerate(lines, start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        try:
            lat, lon, alt = (float(p) for p in parts[:3])
        except ValueError:
            if n == 1 and not out:
                continue  # header
            raise UsageError(f"{path}: line {n}: want lat,lon,alt numbers") from None
        if len(parts) < 3 or not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise UsageError(f"{path}: line {n}: want lat,lon,alt with a valid position")
        out.append(Waypoint(lat, lon, alt))
    if not out:
        raise UsageError(f"{path}: no track points")
    return out


def run(args: argparse.Namespace) -> int:
    from geo import GeoError, qgc

    m = _load(args.file, getattr(args, "config", None))
    grid = m.grid()
    if args.action == "inline":
        print(m.to_toml(), end="")
        return 0
    if args.action == "grid":
        import json

        try:
            args.out.write_text(json.dumps(grid.to_geojson()) + "\n", encoding="utf-8")
        except OSError as exc:
            raise UsageError(f"{args.out}: cannot write ({exc.strerror})") from None
        print(f"wrote {args.out}: {grid.rows} x {grid.cols} cells, {int(grid.nogo.sum())} no-go")
        return 0
    if args.action == "check":
        print(f"{args.file}: mission {m.id!r} is valid")
        lat, lon = m.area.centre
        print(
            f"  area {m.area.name or '(unnamed)'}: {m.area.area_m2:,.0f} m2 around ({lat:.6f}, {lon:.6f}), "
            f"{len(m.area.include)} polygon(s), {len(m.area.exclude)} exclusion(s)"
        )
        print(
            f"  grid {grid.rows} x {grid.cols} cells of {grid.cell_size:g} m, rotated {grid.rotation_deg:g} deg, "
            f"{int(grid.nogo.sum())} no-go; origin ({grid.origin[0]:.6f}, {grid.origin[1]:.6f})"
        )
        for d in m.drones:
            link = f", {d.endpoint}" if d.endpoint else ""
            print(
                f"  drone {d.id}: cover {d.cover_alt:g} m, transit {d.transit_alt:g} m"
                f"{f', sysid {d.sysid}' if d.sysid else ''}{link}"
            )
        print(f"  interest points known: {len(m.interest_points)} at cells {m.interest_cells()}")
        return 0
    try:
        drone = m.drone(args.drone)
    except GeoError as exc:
        raise UsageError(str(exc)) from None
    if args.track is not None:
        route = _read_track(args.track)
    else:
        cells = _parse_cells(args.cells, grid) if args.cells else qgc.sweep_cells(grid)
        route = qgc.route_from_cells(grid, cells, drone.cover_alt)
    try:
        items, home = qgc.mission_plan(
            m,
            drone.id,
            route,
            firmware=args.firmware,
            takeoff=not args.no_takeoff,
            rtl=not args.no_rtl,
        )
        plan_kw = {}
        if args.out.suffix.lower() == ".plan":
            plan_kw = {
                "firmware": args.firmware,
                "cruise_speed": m.speeds.transit,
                "hover_speed": m.speeds.cover,
                "fence": m.area,
            }
        path = qgc.write_route(args.out, items, home, **plan_kw)
    except GeoError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"{args.out}: cannot write ({exc.strerror})") from None
    print(f"wrote {path}: {len(items)} mission items ({len(route)} waypoints) for {drone.id}")
    return 0
