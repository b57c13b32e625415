"""One drone's planning step: shared map + own cell -> observation -> policy -> next cell
-> waypoint.

This is the live end of the same code that training and evaluation use: the state the
drone knows is put into a one-episode :class:`~world.core.CoverageBatch` (the
drone itself as agent 0, whose turn it is), and the policy (a shipped DDQN or a baseline,
see :func:`models.registry.parse_policy`) picks one of the four grid moves.

Safety lives in :func:`waypoint_for`: whatever the policy says, no target outside the
mission area ever leaves this module.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from geo.grid import Cell
from world.core import ACTIONS, CoverageBatch, WorldSpec, cell_distances, manhattan, move
from world.policies import bottleneck_assignment


class UnsafeTarget(ValueError):
    """A target outside the mission area (off the grid, a no-go cell, outside the polygon)."""


@dataclass(frozen=True)
class Waypoint:
    lat: float
    lon: float
    alt_rel: float
    cell: Cell


@dataclass(frozen=True)
class Decision:
    """The next cell to fly to, and why: ``policy`` (an action), ``survey``, ``hold`` (nothing
    left to do) or ``spare`` (more drones than points: this one is not needed now, it stays)."""

    cell: Cell
    reason: str
    action: int | None = None

    @property
    def action_name(self) -> str | None:
        return None if self.action is None else ACTIONS[self.action]


def waypoint_for(grid, cell: Cell, alt_rel: float) -> Waypoint:
    """The waypoint at the centre of ``cell``, or UnsafeTarget if it lies outside the area.

    ``grid`` is a geo.CoverageGrid. This check is the last line before the autopilot.
    """
    r, c = int(cell[0]), int(cell[1])
    if not (0 <= r < grid.rows and 0 <= c < grid.cols):
        raise UnsafeTarget(f"cell ({r}, {c}) is off the {grid.rows} x {grid.cols} grid")
    if bool(grid.nogo[r, c]):
        raise UnsafeTarget(f"cell ({r}, {c}) is a no-go cell")
    lat, lon, inside = _centre(grid, r, c)
    if not inside:
        raise UnsafeTarget(f"centre of cell ({r}, {c}) is outside the mission area")
    if not (np.isfinite(alt_rel) and 0.0 < alt_rel < 1000.0):
        raise UnsafeTarget(f"altitude {alt_rel!r} m is not a sane flight altitude")
    return Waypoint(lat, lon, float(alt_rel), (r, c))


def cell_centre(grid, cell: Cell) -> tuple[float, float]:
    """(lat, lon) of the centre of a cell of ``grid`` (GeoError off the grid), worked out
    once per cell."""
    lat, lon, _ = _centre(grid, int(cell[0]), int(cell[1]))
    return lat, lon


@functools.lru_cache(maxsize=8192)
def _centre(grid, r: int, c: int) -> tuple[float, float, bool]:
    """(lat, lon) of the centre of cell (r, c) and whether it lies inside the mission area:
    geometry of the grid (a mission's grid does not change; a new mission has a new one),
    worked out once per cell, as it costs two projections and a polygon test."""
    lat, lon = grid.cell_center(r, c)
    return lat, lon, grid.contains(lat, lon)


class Planner:
    """Chooses a drone's next cell from what it knows.

    ``policy`` follows the Policy protocol of world.policies. ``survey`` is the
    drone's own survey route (cells, in order) flown while no unvisited point is known.
    """

    def __init__(
        self,
        rows: int,
        cols: int,
        nogo: np.ndarray | None,
        policy,
        survey: Sequence[Cell] = (),
        spare_factor: float = 0.0,
    ):
        self.rows, self.cols = rows, cols
        self.spare_factor = spare_factor  # config planner.spare_factor; 0: no spare drones
        self.nogo = None if nogo is None or not np.any(nogo) else np.asarray(nogo, dtype=bool)
        self.policy = policy
        self.survey = list(survey)
        self._survey_next = 0

    @property
    def survey_done(self) -> bool:
        return self._survey_next >= len(self.survey)

    def survey_step(self, own_cell: Cell) -> Cell | None:
        """The next survey cell (skipping those already reached); None when the route is flown."""
        while self._survey_next < len(self.survey) and tuple(
            self.survey[self._survey_next]
        ) == tuple(own_cell):
            self._survey_next += 1
        return None if self.survey_done else tuple(self.survey[self._survey_next])

    def decide(
        self,
        agents: Sequence[Cell],
        me: int,
        unvisited: Iterable[Cell],
        allow_survey: bool = True,
    ) -> Decision:
        """The next cell for drone ``agents[me]``.

        ``agents`` are the cells of every live drone in the swarm's canonical order (sorted
        drone ids), the same on every drone, so that every drone builds the same episode and
        a planning policy computes the same joint plan everywhere; this drone is the agent
        whose turn it is. With unvisited points known, the policy moves one cell (one grid
        action); otherwise the drone follows its survey route, and holds when that is flown.
        """
        cells = [(int(r), int(c)) for r, c in agents]
        own = cells[me]
        points = sorted({(int(r), int(c)) for r, c in unvisited} - {own})
        if points:
            active = self.active(cells, points)
            if me not in active:
                return Decision(own, "spare")
            action = self.act([cells[i] for i in active], active.index(me), points)
            return Decision(self._apply(own, action), "policy", action)
        nxt = self.survey_step(own) if allow_survey else None
        if nxt is not None:
            return Decision(nxt, "survey")
        return Decision(own, "hold")

    def active(self, agents: list[Cell], points: list[Cell]) -> list[int]:
        """The drones that plan, by index into ``agents`` (the same on every drone: it is a
        function of the canonical state). All of them unless ``spare_factor`` is set and
        there are at least that many drones per point: then, as a larger swarm must not be
        slower than its best sub-swarm, and extra
        agents only crowd the policy's episode: the active drones are those of a bottleneck
        matching of drones to points (the fewest moves for the farthest point, each point
        its own drone) and, for each point, its nearest drone; the others are spare and
        stay where they are. Re-chosen at every decision, so a point found (or a drone
        lost) changes the choice."""
        if not self.spare_factor or len(agents) < self.spare_factor * len(points):
            return list(range(len(agents)))
        cost = cell_distances(
            self.rows, self.cols, np.array(agents), np.array(points), self.nogo
        )  # (A, P)
        matched, _ = bottleneck_assignment(cost)
        nearest = cost.argmin(0)  # ties: the first in the canonical order
        return sorted({int(i) for i in matched} | {int(i) for i in nearest})

    def act(self, agents: list[Cell], me: int, points: list[Cell]) -> int:
        """Ask the policy for agent ``me``'s action in the episode (agents, unvisited points)."""
        a = np.array([agents], dtype=np.int64)
        pts = np.array([points], dtype=np.int64)
        if not self._fits(
            a, pts
        ):  # more known points + agents than cells can only come from odd input
            pts = pts[:, : max(1, self.rows * self.cols - a.shape[1])]
        spec = WorldSpec(self.rows, self.cols, a.shape[1], pts.shape[1])
        batch = CoverageBatch(spec, a, pts, self.nogo)
        batch.turn = me
        self.policy.reset(batch)
        return int(self.policy.act(batch)[0])

    def _fits(self, agents: np.ndarray, pts: np.ndarray) -> bool:
        return agents.shape[1] + pts.shape[1] <= self.rows * self.cols

    def _apply(self, own: Cell, action: int) -> Cell:
        """The rules' move (world.core.move): off the grid or into a no-go cell stays put."""
        r, c = move(np.array(own), action, self.rows, self.cols, self.nogo).tolist()
        return (r, c)


def survey_route(
    rows: int, cols: int, nogo: np.ndarray | None, index: int, count: int, swath: int
) -> list[Cell]:
    """Survey of this drone's band of columns, in lanes along the columns (north-south).

    The grid's columns are split into ``count`` contiguous bands; drone ``index`` flies
    ceil(band width / ``swath``) lanes spread evenly over its band (``swath``: the columns
    one pass of the camera sees, i.e. its cross-track footprint with some overlap),
    alternating direction, each lane from its first to its last flyable cell.
    """
    if count < 1 or not (0 <= index < count):
        raise ValueError(f"drone index {index} out of range for {count} drones")
    edges = np.linspace(0, cols, count + 1).round().astype(int)
    c0, c1 = int(edges[index]), int(edges[index + 1])
    if c1 <= c0:
        return []
    width = c1 - c0
    lanes = -(-width // max(1, int(swath)))
    route: list[Cell] = []
    for k in range(lanes):
        c = min(c1 - 1, c0 + int((k + 0.5) * width / lanes))
        free = [r for r in range(rows) if nogo is None or not nogo[r, c]]
        if not free:
            continue
        ends = [(free[0], c), (free[-1], c)]
        route += ends if k % 2 == 0 else ends[::-1]
    return route


def nearest_free_cell(rows: int, cols: int, nogo: np.ndarray | None, cell: Cell) -> Cell:
    """``cell`` clamped onto the grid and moved to the nearest flyable cell."""
    r = min(max(int(cell[0]), 0), rows - 1)
    c = min(max(int(cell[1]), 0), cols - 1)
    if nogo is None or not nogo[r, c]:
        return (r, c)
    free = np.argwhere(~np.asarray(nogo, dtype=bool))
    if free.size == 0:
        raise UnsafeTarget("the mission area has no flyable cell")
    k = manhattan(np.array([[r, c]]), free)[0].argmin()
    return (int(free[k][0]), int(free[k][1]))


def canonical_agents(
    cells: Mapping[str, Cell | None],
    own_id: str,
    own_cell: Cell,
    targets: Mapping[str, Cell | None] | None = None,
) -> tuple[list[Cell], int]:
    """Every known drone's cell in sorted-id order, with this drone's own (fresh) cell;
    returns (cells, index of this drone).

    Shared intents: a peer's committed target (``targets``, from its published state)
    stands for its cell, as that is where it will be when this decision takes effect (a
    target is one move away); so the joint plan every drone computes counts each peer
    where it is going, and two drones do not chase one point unless the plan says so."""
    merged = {d: tuple(c) for d, c in cells.items() if c is not None}
    for d, t in (targets or {}).items():
        if d in merged and t is not None:
            merged[d] = tuple(t)
    merged[own_id] = tuple(own_cell)
    ids = sorted(merged)
    return [merged[d] for d in ids], ids.index(own_id)
