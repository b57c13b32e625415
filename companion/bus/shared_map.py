"""SharedMap: the swarm's common view of the coverage grid, as a state-based CRDT.

Three kinds of entry, each with a merge that is commutative, associative and idempotent
(a join semilattice), so lost, duplicated or reordered messages never corrupt the map and
any two drones that heard the same entries hold the same map:

* ``agents``: drone id -> AgentState(cell, target, stamp). Last writer wins by stamp;
  equal stamps are broken deterministically by (cell, target) so the merge stays a join.
* ``found``: cell -> PointInfo(confidence, finder, stamp). Grow-only; when two drones
  report the same cell the higher confidence wins, then the earlier stamp, then the
  larger finder id.
* ``visited``: cell -> VisitInfo(by, stamp). Grow-only (a point is never un-visited);
  the earliest (stamp, by) is kept.

Cells are (row, col) integers, row 0 at the grid origin. Stamps are float seconds from a
:class:`~companion.bus.clock.HybridClock` (see there why an HLC); they are rounded to
microseconds, and confidences to 1/65535, exactly as the wire codec carries them, so a
map and its decoded copy compare equal.

Local writes (``set_agent``, ``add_point``, ``mark_visited``) also land in an outbox that
the bus drains into delta messages; merges of remote entries (``merge_*``) do not.

Plausible visits (docs/safety.md, "Bus trust model"): a visit that arrives from the
network counts only if the drone it names reported standing on that cell itself: in
its own STATE frames, or in the TRACK frame it keeps retained on the broker (the cells
it stood on when it marked its visits). ``record_track(drone, cells)`` takes those
reports; ``offer_visit(cell, info)`` merges a remote visit when the visitor's track
holds the cell and otherwise *holds* it until the report arrives (a visit
frame may overtake the state or track frame that shows the drone there). The visited
set is then a function of the visits and reports heard, whatever their order, so the
merge stays a join. Tracks (``TRACK_LIMIT`` cells per drone, ``TRACKED_DRONES``
drones) and held visits (``HELD_LIMIT``) are bounded; the oldest go first. Local
writes are trusted (the owner's own visits always count).

Staleness is local and not part of the CRDT: ``stale(now, timeout)`` marks peers not heard
from for ``timeout`` seconds (by local receipt time, so clock skew between drones does not
matter); their claimed targets are released and, by default, they are left out of the
planner's arrays until they are heard again.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass

import numpy as np

from companion.bus.clock import HybridClock, to_s, to_us
from geo.grid import Cell

CONF_SCALE = 65535
TRACK_LIMIT = 8192  # cells remembered per drone
TRACKED_DRONES = 1024
HELD_LIMIT = 4096  # implausible-so-far visits held for a report that may still come


def quantize_confidence(confidence: float) -> float:
    """Clamp to [0, 1] and round to the codec's 1/65535 steps."""
    c = min(1.0, max(0.0, float(confidence)))
    return round(c * CONF_SCALE) / CONF_SCALE


def quantize_stamp(stamp: float) -> float:
    """Round a stamp to whole microseconds (the codec's resolution)."""
    return to_s(to_us(stamp))


@dataclass(frozen=True, slots=True)
class AgentState:
    """Where a drone is and which cell it is heading for (None: no claim)."""

    cell: Cell
    target: Cell | None
    stamp: float

    def key(self) -> tuple:
        """Total order used by last-writer-wins."""
        return (self.stamp, self.cell, self.target if self.target is not None else (-1, -1))


@dataclass(frozen=True, slots=True)
class PointInfo:
    """An interest point: how sure the finder was, who found it, when."""

    confidence: float
    finder: str
    stamp: float

    def key(self) -> tuple:
        """The larger key wins the merge."""
        return (self.confidence, -self.stamp, self.finder)


@dataclass(frozen=True, slots=True)
class VisitInfo:
    """Who visited a cell first, and when."""

    by: str
    stamp: float

    def key(self) -> tuple:
        """The smaller key wins the merge."""
        return (self.stamp, self.by)


def block_of(cell: Cell, k: int, cols: int) -> int:
    """Index of the k x k block holding `cell`, row-major over ceil(cols / k) blocks per row."""
    return (cell[0] // k) * (-(-cols // k)) + cell[1] // k


class SharedMap:
    """The merged map of one drone. See the module docstring for the merge rules."""

    def __init__(
        self, rows: int, cols: int, owner: str | None = None, clock: HybridClock | None = None
    ) -> None:
        from geo.limits import MAX_GRID_SIDE  # the codec's u16 cells; mission files check it too

        if rows < 1 or cols < 1 or rows > MAX_GRID_SIDE or cols > MAX_GRID_SIDE:
            raise ValueError(f"grid size must be 1..{MAX_GRID_SIDE}, got {rows} x {cols}")
        self.rows, self.cols = rows, cols
        self.owner = owner
        self.clock = clock or HybridClock()
        self.agents: dict[str, AgentState] = {}
        self.found: dict[Cell, PointInfo] = {}
        self.visited: dict[Cell, VisitInfo] = {}
        self.heard: dict[str, float] = {}
        self.stale_ids: set[str] = set()
        self.version = 0  # bumped on every change, local or merged
        self._out_found: dict[Cell, PointInfo] = {}
        self._out_visited: dict[Cell, VisitInfo] = {}
        self.points_version = 0
        self._digest_cache: dict[int, tuple[int, dict[int, tuple[int, int, int]]]] = {}
        self.tracks: dict[str, dict[Cell, None]] = {}  # drone -> cells it reported standing on
        self.held: dict[Cell, dict[str, VisitInfo]] = {}  # cell -> visitor -> visit held back
        self.n_held = 0
        self.own_visits: dict[Cell, None] = {}  # cells the owner stood on when it marked a visit
        self.own_visits_version = 0

    # ---- checks -------------------------------------------------------------------
    def in_grid(self, cell: Cell | None) -> bool:
        """True for a (row, col) inside the grid."""
        return cell is not None and 0 <= cell[0] < self.rows and 0 <= cell[1] < self.cols

    def _check(self, cell: Cell | None, what: str) -> Cell | None:
        if cell is None:
            return None
        c = (int(cell[0]), int(cell[1]))
        if not self.in_grid(c):
            raise ValueError(f"{what} {c} is outside the {self.rows} x {self.cols} grid")
        return c

    def _stamp(self, stamp: float | None) -> float:
        return self.clock.now() if stamp is None else quantize_stamp(stamp)

    # ---- local writes -------------------------------------------------------------
    def set_agent(
        self,
        drone_id: str,
        cell: Cell,
        target: Cell | None = None,
        stamp: float | None = None,
        heard: float | None = None,
    ) -> bool:
        """Record a drone's cell and target (LWW by stamp). Returns True if the map changed."""
        cell = self._check(cell, "cell")
        target = self._check(target, "target")
        self.record_track(drone_id, [cell])
        return self.merge_agent(drone_id, AgentState(cell, target, self._stamp(stamp)), heard)

    def add_point(
        self, cell: Cell, confidence: float, finder: str, stamp: float | None = None
    ) -> bool:
        """Record an interest point found locally; it is queued for the peers if it is news."""
        cell = self._check(cell, "point")
        info = PointInfo(quantize_confidence(confidence), finder, self._stamp(stamp))
        changed = self.merge_point(cell, info)
        if changed:
            self._out_found[cell] = self.found[cell]
        return changed

    def mark_visited(self, cell: Cell, by: str, stamp: float | None = None) -> bool:
        """Record a visit made locally; it is queued for the peers if it is news.

        Local writes are trusted: the cell joins `by`'s track, and the owner's own visit
        cells are what its TRACK frame tells the peers (their evidence for the visit).
        """
        cell = self._check(cell, "visited cell")
        if by == self.owner and cell not in self.own_visits:
            self.own_visits[cell] = None
            if len(self.own_visits) > TRACK_LIMIT:
                del self.own_visits[next(iter(self.own_visits))]
            self.own_visits_version += 1
        self.record_track(by, [cell])
        changed = self.merge_visit(cell, VisitInfo(by, self._stamp(stamp)))
        if changed:
            self._out_visited[cell] = self.visited[cell]
        return changed

    # ---- merges (the CRDT join; also used for remote entries) ----------------------
    def merge_agent(self, drone_id: str, state: AgentState, heard: float | None = None) -> bool:
        """Last-writer-wins merge of one agent's state. `heard`: local receipt time."""
        old = self.agents.get(drone_id)
        h = state.stamp if heard is None else heard
        if old is not None and old.key() >= state.key():
            return False
        self.agents[drone_id] = state
        self.heard[drone_id] = max(h, self.heard.get(drone_id, h))
        self.stale_ids.discard(drone_id)
        self.version += 1
        return True

    def merge_point(self, cell: Cell, info: PointInfo) -> bool:
        """Grow-only merge of one interest point."""
        old = self.found.get(cell)
        if old is not None and old.key() >= info.key():
            return False
        self.found[cell] = info
        self.version += 1
        self.points_version += 1
        return True

    def merge_visit(self, cell: Cell, info: VisitInfo) -> bool:
        """Grow-only merge of one visit (earliest wins)."""
        old = self.visited.get(cell)
        if old is not None and old.key() <= info.key():
            return False
        self.visited[cell] = info
        self.version += 1
        self.points_version += 1
        held = self.held.get(cell)
        if held:  # held visits this one beats can never count: forget them
            for by in [b for b, v in held.items() if v.key() >= info.key()]:
                del held[by]
                self.n_held -= 1
            if not held:
                del self.held[cell]
        return True

    # ---- plausibility of remote visits -----------------------------------------------
    def record_track(self, drone_id: str, cells: list[Cell] | tuple[Cell, ...]) -> bool:
        """`drone_id` reported standing on `cells` (its own STATE or TRACK frame, or a local
        write). Visits by it held for these cells are merged now. True if the map changed."""
        track = self.tracks.get(drone_id)
        if track is None:
            if len(self.tracks) >= TRACKED_DRONES:
                del self.tracks[next(iter(self.tracks))]
            track = self.tracks[drone_id] = {}
        changed = False
        for cell in cells:
            if cell in track:
                continue
            track[cell] = None
            if len(track) > TRACK_LIMIT:
                del track[next(iter(track))]
            held = self.held.get(cell)
            if held and drone_id in held:
                info = held.pop(drone_id)
                self.n_held -= 1
                if not held:
                    del self.held[cell]
                changed |= self.merge_visit(cell, info)
        return changed

    def plausible(self, cell: Cell, by: str) -> bool:
        """True if `by` reported standing on `cell`."""
        track = self.tracks.get(by)
        return track is not None and cell in track

    def offer_visit(self, cell: Cell, info: VisitInfo) -> str:
        """A visit heard from the network: "merged" (it changed the map), "known" (nothing
        new), or "held" (the visitor has not reported standing there yet: kept aside,
        merged if its report arrives; counted by the bus as ``implausible_visit``)."""
        if self.plausible(cell, info.by):
            return "merged" if self.merge_visit(cell, info) else "known"
        old = self.visited.get(cell)
        if old is not None and old.key() <= info.key():
            return "known"  # could never win the merge anyway
        held = self.held.setdefault(cell, {})
        prev = held.get(info.by)
        if prev is not None:
            if info.key() < prev.key():
                held[info.by] = info
            return "known"
        held[info.by] = info
        self.n_held += 1
        while self.n_held > HELD_LIMIT:  # drop the oldest held visit
            first = next(iter(self.held))
            bucket = self.held[first]
            del bucket[next(iter(bucket))]
            self.n_held -= 1
            if not bucket:
                del self.held[first]
        return "held"

    def held_visits(self) -> list[tuple[Cell, VisitInfo]]:
        """Visits held back for want of the visitor's report, sorted."""
        return sorted(
            ((c, v) for c, by in self.held.items() for v in by.values()),
            key=lambda cv: (cv[0], cv[1].key()),
        )

    def merge_map(self, other: SharedMap) -> bool:
        """Join another map into this one (what a full-state exchange does).

        The other map is trusted (an in-process join): its visits are merged as they are;
        its tracks and held visits are joined too, so what it held back may count here.
        """
        changed = False
        for d, s in other.agents.items():
            changed |= self.merge_agent(d, s)
        for c, p in other.found.items():
            changed |= self.merge_point(c, p)
        for d, track in other.tracks.items():
            changed |= self.record_track(d, list(track))
        for c, v in other.visited.items():
            changed |= self.merge_visit(c, v)
        for c, v in other.held_visits():
            changed |= self.offer_visit(c, v) == "merged"
        return changed

    # ---- outbox ---------------------------------------------------------------------
    def take_outbox(self) -> tuple[list[tuple[Cell, PointInfo]], list[tuple[Cell, VisitInfo]]]:
        """Local entries not yet sent; the outbox is emptied (see `return_outbox`)."""
        found, visited = list(self._out_found.items()), list(self._out_visited.items())
        self._out_found.clear()
        self._out_visited.clear()
        return found, visited

    def return_outbox(
        self, found: list[tuple[Cell, PointInfo]], visited: list[tuple[Cell, VisitInfo]]
    ) -> None:
        """Put back entries whose sending failed (only the current winners are kept)."""
        for c, _ in found:
            self._out_found[c] = self.found[c]
        for c, _ in visited:
            self._out_visited[c] = self.visited[c]

    def pending(self) -> int:
        """Number of local entries waiting to be sent."""
        return len(self._out_found) + len(self._out_visited)

    # ---- staleness ------------------------------------------------------------------
    def stale(self, now: float, timeout: float) -> set[str]:
        """Peers not heard from for `timeout` seconds (local receipt time) are marked stale.

        Their targets are released (`claimed_targets`) and they are left out of
        `agent_cells` until they are heard again. Returns the current stale set.
        """
        for d, h in self.heard.items():
            if d != self.owner and now - h > timeout:
                self.stale_ids.add(d)
        return set(self.stale_ids)

    def mark_offline(self, drone_id: str) -> None:
        """A peer said goodbye (or its last will arrived): stale right away."""
        if drone_id != self.owner and drone_id in self.agents:
            self.stale_ids.add(drone_id)

    def live_agents(self) -> dict[str, AgentState]:
        """Agents that are not stale."""
        return {d: s for d, s in self.agents.items() if d not in self.stale_ids}

    def claimed_targets(self, exclude: str | None = None) -> dict[str, Cell]:
        """drone id -> claimed target cell, for live agents with a target."""
        return {
            d: s.target
            for d, s in self.live_agents().items()
            if s.target is not None and d != exclude
        }

    # ---- views for the planner ------------------------------------------------------
    def unvisited(self) -> set[Cell]:
        """Cells of interest points found and not yet visited."""
        return set(self.found) - set(self.visited)

    def unvisited_cells(self) -> np.ndarray:
        """(M, 2) int64 array of unvisited point cells, sorted."""
        cells = sorted(self.unvisited())
        return np.array(cells, dtype=np.int64).reshape(-1, 2)

    def agent_cells(self, include_stale: bool = False) -> dict[str, Cell]:
        """drone id -> cell of every known (by default live) agent."""
        src = self.agents if include_stale else self.live_agents()
        return {d: s.cell for d, s in src.items()}

    def world_arrays(
        self, me: str, include_stale: bool = False
    ) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
        """Inputs of ``world.observation.ObservationSpec.build`` for drone `me`.

        Returns (agents (A, 2), observer index of `me` in agents, points (P, 2),
        visited (P,) bool); `me` must have a state in the map. Add a batch axis with
        ``[None]`` before calling ``build``.
        """
        cells = self.agent_cells(include_stale)
        if me not in cells:
            cells[me] = self.agents[me].cell
        ids = sorted(cells)
        agents = np.array([cells[d] for d in ids], dtype=np.int64).reshape(-1, 2)
        pts = sorted(self.found)
        points = np.array(pts, dtype=np.int64).reshape(-1, 2)
        visited = np.array([c in self.visited for c in pts], dtype=bool)
        return agents, ids.index(me), points, visited

    def summary(self, k: int) -> np.ndarray:
        """The downsampled global map: unvisited points per k x k block, (ceil(R/k), ceil(C/k))."""
        out = np.zeros((-(-self.rows // k), -(-self.cols // k)), dtype=np.int64)
        for r, c in self.unvisited():
            out[r // k, c // k] += 1
        return out

    # ---- anti-entropy support -----------------------------------------------------------
    def block_digest(self, k: int) -> dict[int, tuple[int, int, int]]:
        """Per non-empty k x k block: (points found, points visited, 32-bit content hash).

        The hash covers every field of every entry (as the codec carries it), so two
        blocks with equal digests hold equal entries. Cached until the map changes.
        """
        cached = self._digest_cache.get(k)
        if cached is not None and cached[0] == self.points_version:
            return cached[1]
        parts: dict[int, list[bytes]] = {}
        counts: dict[int, list[int]] = {}
        for cell, p in sorted(self.found.items()):
            b = block_of(cell, k, self.cols)
            parts.setdefault(b, []).append(
                struct.pack(
                    "<BHHHq", 1, cell[0], cell[1], round(p.confidence * CONF_SCALE), to_us(p.stamp)
                )
                + p.finder.encode()
            )
            counts.setdefault(b, [0, 0])[0] += 1
        for cell, v in sorted(self.visited.items()):
            b = block_of(cell, k, self.cols)
            parts.setdefault(b, []).append(
                struct.pack("<BHHq", 2, cell[0], cell[1], to_us(v.stamp)) + v.by.encode()
            )
            counts.setdefault(b, [0, 0])[1] += 1
        out = {}
        for b, chunks in parts.items():
            h = hashlib.blake2b(b"\0".join(chunks), digest_size=4).digest()
            out[b] = (counts[b][0], counts[b][1], int.from_bytes(h, "little"))
        self._digest_cache[k] = (self.points_version, out)
        return out

    def block_entries(
        self, k: int, blocks: set[int]
    ) -> tuple[list[tuple[Cell, PointInfo]], list[tuple[Cell, VisitInfo]]]:
        """All found and visited entries that lie in the given blocks."""
        found = [
            (c, p) for c, p in sorted(self.found.items()) if block_of(c, k, self.cols) in blocks
        ]
        visited = [
            (c, v) for c, v in sorted(self.visited.items()) if block_of(c, k, self.cols) in blocks
        ]
        return found, visited

    def content(self) -> tuple:
        """Canonical, comparable form of the CRDT state (agents, found, visited)."""
        return (
            tuple(sorted(self.agents.items())),
            tuple(sorted(self.found.items())),
            tuple(sorted(self.visited.items())),
        )
