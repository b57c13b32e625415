"""What the operator's page shows, built from verified bus traffic (or a replay).

``LiveView`` keeps the mission geometry, every drone's latest status and recent track,
the interest points found and visited, coverage progress against the exact optimum (or
the max-min bound when the instance is too large for it) and an event log. ``frame()``
is one JSON-ready update for the page; ``init()`` the whole picture for a new page.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

TRACK_POINTS = 600  # per drone, the recent track the page draws
LOG_ENTRIES = 500


def _num(x: float, nd: int = 7) -> float | None:
    """JSON-safe float (NaN and inf become null)."""
    return round(float(x), nd) if x is not None and math.isfinite(x) else None


def mission_geometry(mission) -> dict:
    """The map's static layer of a geo Mission: area rings, grid (cell (0, 0)'s corner and
    the lat/lon step along a column and a row: cells are parallelograms of these), no-go
    cells, known points, drone ids and the numbers the progress estimate needs."""
    g = mission.grid()
    o = g.cell_corners(0, 0)[0]
    c00, c01, c10 = g.cell_center(0, 0), g.cell_center(0, 1), g.cell_center(1, 0)
    geom = mission.area.to_geojson().get("geometry") or {}
    polys = geom.get("coordinates", [])
    if geom.get("type") == "Polygon":
        polys = [polys]
    rings = [[[lat, lon] for lon, lat, *_ in ring] for poly in polys for ring in poly]
    return {
        "id": mission.id,
        "rows": g.rows,
        "cols": g.cols,
        "cell_size": g.cell_size,
        "rotation": g.rotation_deg,
        "origin": [o[0], o[1]],
        "col_step": [c01[0] - c00[0], c01[1] - c00[1]],
        "row_step": [c10[0] - c00[0], c10[1] - c00[1]],
        "nogo": [[int(r), int(c)] for r, c in zip(*g.nogo.nonzero(), strict=True)],
        "rings": rings,
        "known": [list(c) for c in mission.interest_cells()],
        "drones": list(mission.drone_ids),
        "cover_speed": mission.speeds.cover,
        "home": None if mission.home is None else [mission.home.lat, mission.home.lon],
    }


@dataclass
class Drone:
    id: str
    status: object | None = None  # companion.bus.codec.Status
    stamp: float = math.nan  # the drone's clock, s
    heard: float = math.nan  # our wall clock when its last status arrived
    online: bool | None = None  # presence: birth (True) or will (False)
    cover_cell: tuple[int, int] | None = None  # where it entered coverage

    def to_json(self, now: float) -> dict:
        st = self.status
        d: dict = {"id": self.id, "online": self.online}
        d["age"] = _num(now - self.heard, 2)
        if st is not None:
            d.update(
                state=st.state,
                mode=st.mode,
                cell=None if st.cell is None else list(st.cell),
                target=None if st.target is None else list(st.target),
                lat=_num(st.lat),
                lon=_num(st.lon),
                alt=_num(st.alt_rel, 1),
                heading=_num(st.heading_deg, 1),
                battery=_num(st.battery_pct, 1),
                link_age=_num(st.link_age_s, 2),
                found=st.found,
                visited=st.visited,
            )
        return d


class LiveView:
    """The page's state. Not thread-safe: fed and read on one event loop."""

    def __init__(self, clock=time.time) -> None:
        self.clock = clock
        self.geometry: dict | None = None
        self.mission_version = 0
        self.drones: dict[str, Drone] = {}
        self.tracks: dict[str, deque] = {}
        self.found: dict[tuple[int, int], dict] = {}
        self.visited: dict[tuple[int, int], dict] = {}
        self.points_version = 0
        self.log: deque[dict] = deque(maxlen=LOG_ENTRIES)
        self.seq = 0
        self.digest_counts: dict[
            str, tuple[int, int]
        ] = {}  # drone -> (found, visited) of its digest
        self.progress: dict = {}
        self._progress_key: tuple | None = None
        self.bus = {"attached": False, "connected": False, "rejected": 0, "accepted": 0}

    # ---- inputs -------------------------------------------------------------------------
    def set_mission(self, mission) -> None:
        self.geometry = mission_geometry(mission)
        self.mission_version += 1
        for d in mission.drone_ids:
            self.drones.setdefault(d, Drone(d))
        self.note(f"mission {mission.id}: {len(mission.drone_ids)} drones", "info")

    def note(self, text: str, level: str = "info", drone: str = "", t: float | None = None) -> None:
        self.seq += 1
        self.log.append(
            {
                "seq": self.seq,
                "t": round(self.clock() if t is None else t, 3),
                "level": level,
                "drone": drone,
                "text": text,
            }
        )

    def drone(self, ident: str) -> Drone:
        if ident not in self.drones:
            self.drones[ident] = Drone(ident)
        return self.drones[ident]

    def on_status(self, ident: str, stamp: float, st) -> None:
        d = self.drone(ident)
        before = d.status.state if d.status is not None else None
        d.status, d.stamp, d.heard = st, stamp, self.clock()
        if st.state != before:
            self.note(f"{ident}: {before or '-'} -> {st.state}", _level(st.state), ident)
        if st.state.startswith("cover") and d.cover_cell is None and st.cell is not None:
            d.cover_cell = tuple(st.cell)
        if math.isfinite(st.lat) and math.isfinite(st.lon):
            tr = self.tracks.setdefault(ident, deque(maxlen=TRACK_POINTS))
            p = (round(d.heard, 2), round(st.lat, 7), round(st.lon, 7), _num(st.alt_rel, 1))
            if not tr or tr[-1][1:3] != p[1:3]:
                tr.append(p)

    def on_presence(self, ident: str, online: bool) -> None:
        d = self.drone(ident)
        if d.online != online:
            self.note(
                f"{ident}: {'joined the bus' if online else 'left the bus (goodbye or last will)'}",
                "info" if online else "warn",
                ident,
            )
        d.online = online

    def on_records(self, sender: str, found, visited) -> None:
        """EVENTS / REPAIR bodies: (cell, PointInfo) and (cell, VisitInfo) pairs."""
        changed = False
        for cell, p in found:
            cur = self.found.get(cell)
            if cur is None or p.confidence > cur["conf"]:
                if cur is None:
                    self.note(
                        f"point found at {cell[0]},{cell[1]} by {p.finder} ({p.confidence:.2f})",
                        "find",
                        p.finder,
                    )
                self.found[cell] = {
                    "by": p.finder,
                    "t": round(p.stamp, 3),
                    "conf": round(p.confidence, 3),
                }
                changed = True
        for cell, v in visited:
            cur = self.visited.get(cell)
            if cur is None or (v.stamp, v.by) < (cur["t"], cur["by"]):
                if cur is None:
                    self.note(f"point {cell[0]},{cell[1]} visited by {v.by}", "visit", v.by)
                self.visited[cell] = {"by": v.by, "t": round(v.stamp, 3)}
                changed = True
        if changed:
            self.points_version += 1

    def on_digest(self, sender: str, blocks: dict) -> None:
        """A DIGEST: the sender's coarse counts (what a late joiner knows at once)."""
        self.digest_counts[sender] = (
            sum(f for f, _, _ in blocks.values()),
            sum(v for _, v, _ in blocks.values()),
        )

    # ---- progress ------------------------------------------------------------------------
    def progress_instance(self):
        """(rows, cols, agents, points) for the optimum, or None while unknown."""
        if self.geometry is None:
            return None
        agents = tuple(sorted(d.cover_cell for d in self.drones.values() if d.cover_cell))
        known = {tuple(c) for c in self.geometry["known"]}
        points = tuple(sorted(set(self.found) | known))
        if not agents or not points:
            return None
        return (self.geometry["rows"], self.geometry["cols"], agents, points)

    def update_progress(self) -> None:
        """Recompute the optimum / bound when the instance changed (cheap: <= 12 points
        for the exact optimum, the max-min bound otherwise)."""
        key = self.progress_instance()
        if key == self._progress_key:
            return
        self._progress_key = key
        self.progress = {} if key is None else progress_of(*key)

    def counts(self) -> dict:
        known = {tuple(c) for c in (self.geometry or {}).get("known", [])}
        found = len(set(self.found) | known)
        dig = max(self.digest_counts.values(), default=(0, 0))
        stat = [(d.status.found, d.status.visited) for d in self.drones.values() if d.status]
        st = (max((f for f, _ in stat), default=0), max((v for _, v in stat), default=0))
        return {
            "found": max(found, dig[0], st[0]),
            "visited": max(len(self.visited), dig[1], st[1]),
        }

    # ---- outputs -------------------------------------------------------------------------
    def points(self) -> list[dict]:
        known = {tuple(c) for c in (self.geometry or {}).get("known", [])}
        out = []
        for cell in sorted(set(self.found) | known):
            f = self.found.get(cell, {"by": "mission", "t": None, "conf": 1.0})
            v = self.visited.get(cell)
            out.append(
                {
                    "cell": list(cell),
                    "by": f["by"],
                    "t": f["t"],
                    "conf": round(f["conf"], 3),
                    "visited_by": v["by"] if v else None,
                    "visited_t": v["t"] if v else None,
                }
            )
        return out

    def init(self) -> dict:
        """Everything, for a page that just connected."""
        now = self.clock()
        return {
            "t": round(now, 3),
            "mission": self.geometry,
            "mission_version": self.mission_version,
            "drones": [d.to_json(now) for _, d in sorted(self.drones.items())],
            "tracks": {k: list(v) for k, v in self.tracks.items()},
            "points": self.points(),
            "points_version": self.points_version,
            "log": list(self.log),
            "progress": dict(self.progress, **self.counts()),
            "bus": dict(self.bus),
        }

    def frame(self, since: dict) -> dict:
        """An update: drones, progress and bus always; mission, points and log entries only
        when they changed since the versions in `since` (which is updated)."""
        now = self.clock()
        out: dict = {
            "t": round(now, 3),
            "drones": [d.to_json(now) for _, d in sorted(self.drones.items())],
            "progress": dict(self.progress, **self.counts()),
            "bus": dict(self.bus),
        }
        if since.get("mission") != self.mission_version:
            out["mission"] = self.geometry
            since["mission"] = self.mission_version
        if since.get("points") != self.points_version:
            out["points"] = self.points()
            since["points"] = self.points_version
        last = since.get("seq", 0)
        if self.seq > last:
            out["log"] = [e for e in self.log if e["seq"] > last]
            since["seq"] = self.seq
        return out


def _level(state: str) -> str:
    if state.startswith("failed"):
        return "error"
    if state in ("returning", "landing", "aborted") or "abort" in state:
        return "warn"
    return "info"


def progress_of(rows: int, cols: int, agents: tuple, points: tuple) -> dict:
    """The instance's max-min bound and, when small enough, its exact optimum (steps)."""
    from world.bounds import maxmin_bound
    from world.core import Instance
    from world.errors import WorldError
    from world.optimum import MAX_AGENTS, MAX_POINTS, optimal_plan

    try:
        inst = Instance(rows, cols, agents, points)
        out: dict = {"bound": int(maxmin_bound(inst)), "optimum": None}
        if len(points) <= MAX_POINTS and len(agents) <= MAX_AGENTS:
            out["optimum"] = int(optimal_plan(inst).time)
    except (WorldError, ValueError) as exc:
        return {"error": str(exc)}
    return out
