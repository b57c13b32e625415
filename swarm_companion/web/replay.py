"""A finished sim run as a timeline for the web view's replay (a time slider).

Read from the run folder that `swarm-companion sim` writes: mission.toml (the map), the
autopilots' tlogs (tlogs/vehicle_<sysid>.tlog from the mock, tlogs/<drone>.tlog from
the relay in front of real autopilots: the vehicles' own positions, headings, modes and
batteries), the companions' JSON logs (logs/<drone>.jsonl: mission states, points found
and visited, warnings) and report.json (the verdict, the bounds and the optimum).
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

from swarm_companion.errors import UsageError
from swarm_companion.web.model import mission_geometry

SAMPLE_S = 0.25  # track resolution kept from the tlogs
LOG_MSGS = ("coverage phase", "coverage complete", "abort commanded", "operator command")


def _tlog_drone(path: Path, sysids: dict[int, str]) -> tuple[str, int | None]:
    stem = path.stem
    if stem.startswith("vehicle_") and stem[8:].isdigit():
        n = int(stem[8:])
        return sysids.get(n, f"d{n}"), n
    return stem, None


# The three messages a replay needs, decoded here (pymavlink decodes every message of the
# log, ~30x slower): wire layouts of the MAVLink common set, fields sorted by size.
GLOBAL_POSITION_INT, HEARTBEAT, SYS_STATUS = 33, 0, 1
_LAYOUT = {
    GLOBAL_POSITION_INT: struct.Struct("<IiiiihhhH"),
    HEARTBEAT: struct.Struct("<IBBBBB"),
    SYS_STATUS: struct.Struct("<IIIHHhHHHHHHb"),
}
MAV_AUTOPILOT_INVALID = 8


def scan_tlog(data: bytes):
    """(t, sysid, msgid, fields) of the wanted messages of a tlog: records of an 8-byte
    big-endian microsecond timestamp and one MAVLink 1 or 2 frame. A record that does not
    parse is skipped by scanning to the next plausible one."""
    i, n, last = 0, len(data), None
    while i + 8 + 8 <= n:
        t = int.from_bytes(data[i : i + 8], "big") / 1e6
        j = i + 8
        magic = data[j]
        if last is not None and not last - 3600 <= t <= last + 86400:
            i += 1  # not a timestamp of this log: lost sync, look for the next record
            continue
        if magic == 0xFD and j + 10 <= n and data[j + 2] <= 1:
            size, flags = data[j + 1], data[j + 2]
            sysid, msgid = data[j + 5], int.from_bytes(data[j + 7 : j + 10], "little")
            body, end = j + 10, j + 10 + size + 2 + (13 if flags & 1 else 0)
        elif magic == 0xFE and j + 6 <= n:
            size, sysid, msgid = data[j + 1], data[j + 3], data[j + 5]
            body, end = j + 6, j + 6 + size + 2
        else:
            i += 1  # lost sync: look for the next record
            continue
        if end > n:
            break
        last = t
        layout = _LAYOUT.get(msgid)
        if layout is not None:
            payload = data[body : body + size][: layout.size].ljust(layout.size, b"\0")
            yield t, sysid, msgid, layout.unpack(payload)
        i = end


def read_tlog(path: Path, sysid: int | None) -> dict:
    """Track [t, lat, lon, alt_rel, heading], modes [t, mode] and battery [t, %] of one
    vehicle (messages from other systems in the log, the companion's, are skipped)."""
    from pymavlink import mavutil

    track: list = []
    modes: list = []
    battery: list = []
    for t, src, msgid, f in scan_tlog(path.read_bytes()):
        if sysid is not None and src != sysid:
            continue
        t = round(t, 3)
        if msgid == GLOBAL_POSITION_INT:
            if track and t - track[-1][0] < SAMPLE_S:
                continue
            hdg = None if f[8] == 65535 else f[8] / 100.0
            track.append([t, f[1] / 1e7, f[2] / 1e7, round(f[4] / 1000, 1), hdg])
        elif msgid == HEARTBEAT and f[2] != MAV_AUTOPILOT_INVALID:
            names = mavutil.mode_mapping_bynumber(f[1]) or {}
            mode = names.get(f[0], f"mode {f[0]}")
            if not modes or modes[-1][1] != mode:
                modes.append([t, mode])
        elif msgid == SYS_STATUS and f[12] >= 0:
            if not battery or battery[-1][1] != f[12]:
                battery.append([t, f[12]])
    return {"track": track, "modes": modes, "battery": battery}


def _events(path: Path):
    with path.open(encoding="utf-8", errors="replace") as f:
        for line in f:
            try:
                e = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(e, dict) and isinstance(e.get("ts"), int | float):
                yield e


def load_run(folder: str | Path) -> dict:
    """The replay timeline of a sim run folder; UsageError if it is not one."""
    from geo.errors import GeoError
    from geo.mission import load_mission

    run = Path(folder)
    if not (run / "mission.toml").is_file():
        raise UsageError(f"--replay {folder}: not a sim run folder (no mission.toml)")
    try:
        mission = load_mission(run / "mission.toml")
    except GeoError as exc:
        raise UsageError(f"--replay {folder}: {exc}") from None
    sysids = {d.sysid: d.id for d in mission.drones if d.sysid is not None}
    drones: dict[str, dict] = {}
    for tlog in sorted((run / "tlogs").glob("*.tlog")):
        drone, sysid = _tlog_drone(tlog, sysids)
        drones[drone] = read_tlog(tlog, sysid) | {"states": []}
    points: dict[tuple, dict] = {}
    visits: dict[tuple, dict] = {}
    log: list[dict] = []
    for path in sorted((run / "logs").glob("*.jsonl")):
        for e in _events(path):
            msg, t, drone = e.get("msg"), round(e["ts"], 3), str(e.get("drone", path.stem))
            cell = tuple(e["cell"]) if isinstance(e.get("cell"), list) else None
            if msg == "mission state" and "to" in e:
                drones.setdefault(drone, {"track": [], "modes": [], "battery": [], "states": []})
                drones[drone]["states"].append([t, str(e["to"])])
                log.append(
                    {
                        "t": t,
                        "level": "info",
                        "drone": drone,
                        "text": f"{drone}: {e.get('from')} -> {e['to']} ({e.get('reason') or e.get('event', '')})",
                    }
                )
            elif msg == "point found" and cell and cell not in points:
                conf = e.get("confidence", 1.0)
                points[cell] = {"cell": list(cell), "by": drone, "t": t, "conf": conf}
                log.append(
                    {
                        "t": t,
                        "level": "find",
                        "drone": drone,
                        "text": f"point found at {cell[0]},{cell[1]} by {drone} ({conf})",
                    }
                )
            elif msg == "point visited" and cell and cell not in visits:
                visits[cell] = {"cell": list(cell), "by": drone, "t": t}
                log.append(
                    {
                        "t": t,
                        "level": "visit",
                        "drone": drone,
                        "text": f"point {cell[0]},{cell[1]} visited by {drone}",
                    }
                )
            elif msg in LOG_MSGS or e.get("level") in ("WARNING", "ERROR"):
                level = (
                    "error"
                    if e.get("level") == "ERROR"
                    else "warn"
                    if e.get("level") == "WARNING"
                    else "info"
                )
                log.append({"t": t, "level": level, "drone": drone, "text": f"{drone}: {msg}"})
    report = {}
    if (run / "report.json").is_file():
        try:
            rep = json.loads((run / "report.json").read_text())
            report = {
                k: rep.get(k)
                for k in (
                    "ok",
                    "reason",
                    "optimum",
                    "maxmin_bound",
                    "tight_bound",
                    "cover_steps",
                    "cover_seconds",
                    "visited_cells",
                    "found_cells",
                )
            }
        except (OSError, json.JSONDecodeError, AttributeError):
            report = {}
    times = [
        x[0] for d in drones.values() for k in ("track", "states") for x in d[k][:1] + d[k][-1:]
    ]
    times += [e["t"] for e in log]
    if not times:
        raise UsageError(f"--replay {folder}: the run has no tlogs or logs to replay")
    for d in drones.values():
        d["states"].sort()
    log.sort(key=lambda e: e["t"])
    return {
        "mission": mission_geometry(mission),
        "t0": min(times),
        "t1": max(times),
        "drones": dict(sorted(drones.items())),
        "points": sorted(points.values(), key=lambda p: p["t"]),
        "visits": sorted(visits.values(), key=lambda p: p["t"]),
        "log": log,
        "report": report,
    }
