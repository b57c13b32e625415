"""The rules of the coverage world (paper IV-A), batched: many episodes at once in numpy.

Grid cells are ``(row, col)`` integers, row 0 at the grid origin. Actions use array
convention: ``up`` = row - 1, ``down`` = row + 1, ``left`` = col - 1, ``right`` = col + 1.
A move off the grid, or onto a blocked (no-go) cell, leaves the agent where it is.

Turn order: within one time step agents move one after another (agent 0 first), each
seeing the moves already made in that step; one time step = every agent moved once.
A point is visited when an agent stands on its cell, also at t = 0. Each move earns
``+r_p`` when the agent lands on a previously unvisited point and ``-r_n`` otherwise; the
system reward r(t) of a step is the sum over its moves. An episode terminates as soon as
every point is visited (its completion time is the number of the step in which that
happened, 0 if all points were covered at t = 0) and is truncated after ``max_steps``.

This is the one implementation of the rules: the Gymnasium and PettingZoo environments
(world.envs), the baselines, training and the live planner all drive it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np

from world.errors import WorldError

if TYPE_CHECKING:  # the one cell type, (row, col); a type only, so world loads without pyproj
    from geo.grid import Cell

ACTIONS: tuple[str, ...] = ("up", "down", "left", "right")
DELTAS = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64)

#: The fewest moves to a cell that no legal path reaches: the one "unreachable" value of
#: every step count in the world (distances, route lengths). A time computed from such a
#: count is impossible; float times (the optimum, the bounds) show it as ``inf``.
UNREACHABLE = 10**9


@dataclass(frozen=True)
class WorldSpec:
    """Size and rules of one family of coverage episodes.

    ``max_steps`` defaults to rows * cols; it may not be smaller than the grid's diameter
    (rows + cols - 2), below which some instances could never be completed.
    """

    rows: int
    cols: int
    n_agents: int
    n_points: int
    r_p: float = 1.0
    r_n: float = 0.1
    max_steps: int | None = None

    def __post_init__(self) -> None:
        for name in ("rows", "cols", "n_agents", "n_points"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise WorldError(f"{name} must be a positive integer, got {value!r}")
        if self.rows * self.cols < 2:
            raise WorldError(f"a {self.rows} x {self.cols} grid is too small")
        if self.n_agents + self.n_points > self.rows * self.cols:
            raise WorldError(
                f"{self.n_agents} agents + {self.n_points} points do not fit on "
                f"{self.rows} x {self.cols} = {self.rows * self.cols} cells"
            )
        if self.max_steps is not None and self.max_steps < self.rows + self.cols - 2:
            raise WorldError(
                f"max_steps {self.max_steps} is below the grid diameter "
                f"{self.rows + self.cols - 2}: some instances could never be completed"
            )

    @property
    def step_limit(self) -> int:
        return self.max_steps if self.max_steps is not None else self.rows * self.cols


@dataclass(frozen=True)
class Instance:
    """One starting configuration: agent cells and interest-point cells on a grid."""

    rows: int
    cols: int
    agents: tuple[Cell, ...]
    points: tuple[Cell, ...]
    blocked: np.ndarray | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if self.rows < 1 or self.cols < 1:
            raise WorldError(f"grid must be at least 1 x 1, got {self.rows} x {self.cols}")
        if not self.agents:
            raise WorldError("an instance needs at least one agent")
        for kind, cells in (("agent", self.agents), ("point", self.points)):
            for r, c in cells:
                if not (0 <= r < self.rows and 0 <= c < self.cols):
                    raise WorldError(
                        f"{kind} cell ({r}, {c}) is outside the {self.rows} x {self.cols} grid"
                    )
                if self.blocked is not None and self.blocked[r, c]:
                    raise WorldError(f"{kind} cell ({r}, {c}) is a blocked cell")


def random_instances(
    spec: WorldSpec, count: int, rng: np.random.Generator, blocked: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``count`` instances: agents and points on distinct free cells, uniformly.

    Returns ``(agents, points)`` of shapes (count, n_agents, 2) and (count, n_points, 2).
    """
    free = (
        np.flatnonzero(~blocked.ravel())
        if blocked is not None
        else np.arange(spec.rows * spec.cols)
    )
    need = spec.n_agents + spec.n_points
    if need > free.size:
        raise WorldError(f"{need} agents + points do not fit on {free.size} free cells")
    keys = rng.random((count, free.size))
    picks = (
        free[np.argpartition(keys, need - 1, axis=1)[:, :need]]
        if need < free.size
        else free[np.argsort(keys, axis=1)]
    )
    rng.permuted(picks, axis=1, out=picks)
    cells = np.stack(np.divmod(picks, spec.cols), axis=-1).astype(np.int64)
    return cells[:, : spec.n_agents], cells[:, spec.n_agents :]


def move(
    cells: np.ndarray,
    actions: np.ndarray | int,
    rows: int,
    cols: int,
    blocked: np.ndarray | None = None,
) -> np.ndarray:
    """The one move rule: the cells (..., 2) that agents on ``cells`` (..., 2) reach with
    ``actions`` (ints 0..3, broadcast against ``cells[..., 0]``).

    One cell in the action's direction (:data:`DELTAS`); a move off the ``rows`` x ``cols``
    grid or onto a ``blocked`` (no-go) cell leaves the agent where it is.
    """
    cells = np.asarray(cells, dtype=np.int64)
    new = cells + DELTAS[np.asarray(actions, dtype=np.int64)]
    r, c = new[..., 0], new[..., 1]
    ok = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    if blocked is not None:
        ok &= ~blocked[r.clip(0, rows - 1), c.clip(0, cols - 1)]
    return np.where(ok[..., None], new, cells)


class CoverageBatch:
    """B coverage episodes of the same spec, stepped in lockstep (vectorised over B).

    State (all numpy, B = batch size, A = agents, P = points):
      agents (B, A, 2), points (B, P, 2), visited (B, P), t (B,), turn (int, whose move),
      terminated (B,), truncated (B,), completion (B,; -1 while unfinished).
    """

    def __init__(
        self,
        spec: WorldSpec,
        agents: np.ndarray,
        points: np.ndarray,
        blocked: np.ndarray | None = None,
    ) -> None:
        self.spec = spec
        self.blocked = None if blocked is None or not blocked.any() else blocked.astype(bool)
        self.agents = np.array(agents, dtype=np.int64)
        self.points = np.array(points, dtype=np.int64)
        b = self.agents.shape[0]
        if self.agents.shape[1:] != (spec.n_agents, 2) or self.points.shape != (
            b,
            spec.n_points,
            2,
        ):
            raise WorldError(
                f"agents {self.agents.shape} / points {self.points.shape} do not match the spec "
                f"({spec.n_agents} agents, {spec.n_points} points)"
            )
        self.visited = np.zeros((b, spec.n_points), dtype=bool)
        self.t = np.zeros(b, dtype=np.int64)
        self.turn = 0
        self.terminated = np.zeros(b, dtype=bool)
        self.truncated = np.zeros(b, dtype=bool)
        self.completion = np.full(b, -1, dtype=np.int64)
        self.step_reward = np.zeros(b, dtype=np.float64)
        self._mark_initial(np.ones(b, dtype=bool))
        self._step_active = ~self.done

    # ----------------------------------------------------------------- construction
    @classmethod
    def random(
        cls,
        spec: WorldSpec,
        batch: int,
        rng: np.random.Generator,
        blocked: np.ndarray | None = None,
    ) -> CoverageBatch:
        agents, points = random_instances(spec, batch, rng, blocked)
        return cls(spec, agents, points, blocked)

    @classmethod
    def from_instances(
        cls,
        instances: Sequence[Instance],
        r_p: float = 1.0,
        r_n: float = 0.1,
        max_steps: int | None = None,
    ) -> CoverageBatch:
        """A batch from given instances, which must share grid size and counts (rules as in
        :class:`WorldSpec`)."""
        if not instances:
            raise WorldError("no instances given")
        first = instances[0]
        shape = (first.rows, first.cols, len(first.agents), len(first.points))
        for inst in instances:
            if (inst.rows, inst.cols, len(inst.agents), len(inst.points)) != shape:
                raise WorldError(
                    "instances of one batch must share grid size, agent and point counts"
                )
        spec = WorldSpec(
            first.rows, first.cols, len(first.agents), len(first.points), r_p, r_n, max_steps
        )
        agents = np.array([inst.agents for inst in instances], dtype=np.int64)
        points = np.array([inst.points for inst in instances], dtype=np.int64).reshape(
            len(instances), -1, 2
        )
        return cls(spec, agents, points, first.blocked)

    def instance(self, i: int) -> Instance:
        """Episode i's *current* configuration as an Instance (unvisited points only)."""
        pts = self.points[i][~self.visited[i]]
        return Instance(
            self.spec.rows,
            self.spec.cols,
            tuple(map(tuple, self.agents[i].tolist())),
            tuple(map(tuple, pts.tolist())),
            self.blocked,
        )

    # ----------------------------------------------------------------------- state
    @property
    def size(self) -> int:
        return self.agents.shape[0]

    @property
    def done(self) -> np.ndarray:
        return self.terminated | self.truncated

    def reset(self, mask: np.ndarray, rng: np.random.Generator) -> None:
        """Replace the episodes where ``mask`` is set by fresh random ones (between steps)."""
        if self.turn != 0:
            raise RuntimeError("reset() only between time steps (turn == 0)")
        n = int(mask.sum())
        if n == 0:
            return
        agents, points = random_instances(self.spec, n, rng, self.blocked)
        self.agents[mask], self.points[mask] = agents, points
        self.visited[mask] = False
        self.t[mask] = 0
        self.terminated[mask] = self.truncated[mask] = False
        self.completion[mask] = -1
        self._mark_initial(mask)

    def _mark_initial(self, mask: np.ndarray) -> None:
        on = (self.points[:, :, None, :] == self.agents[:, None, :, :]).all(-1).any(-1)
        self.visited |= on & mask[:, None]
        finished = mask & self.visited.all(1)
        self.terminated |= finished
        self.completion[finished] = 0

    # ------------------------------------------------------------------------ rules
    def move(self, actions: np.ndarray) -> np.ndarray:
        """Move the agent whose turn it is, in every unfinished episode.

        ``actions``: (B,) ints in 0..3. Returns the move's reward (B,), 0 in finished episodes.
        """
        actions = np.asarray(actions, dtype=np.int64)
        if (
            actions.shape != (self.size,)
            or actions.min(initial=0) < 0
            or actions.max(initial=0) > 3
        ):
            raise ValueError(f"actions must be {self.size} integers in 0..3")
        d = self.turn
        if d == 0:
            self.step_reward[:] = 0.0
            self._step_active = ~self.done  # t advances for every episode live at the step's start
        active = ~self.done
        pos = self.agents[:, d]  # a view: the moves land in self.agents
        np.copyto(
            pos,
            move(pos, actions, self.spec.rows, self.spec.cols, self.blocked),
            where=active[:, None],
        )
        on = (self.points == pos[:, None, :]).all(-1) & active[:, None]
        hit = (on & ~self.visited).any(1)
        self.visited |= on
        reward = np.where(hit, self.spec.r_p, -self.spec.r_n) * active
        self.step_reward += reward
        finished = active & self.visited.all(1)
        self.terminated |= finished
        self.completion[finished] = self.t[finished] + 1
        self.turn = (d + 1) % self.spec.n_agents
        if self.turn == 0:
            self._end_step(self._step_active)
        return reward

    def _end_step(self, active: np.ndarray) -> None:
        self.t[active] += 1
        self.truncated |= active & ~self.terminated & (self.t >= self.spec.step_limit)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One whole time step: ``actions`` (B, A) applied in turn order.

        Returns the system reward r(t) (B,) and ``done`` (B,).
        """
        actions = np.asarray(actions)
        if self.turn != 0:
            raise RuntimeError("step() must start at turn 0; use move() for single turns")
        for d in range(self.spec.n_agents):
            self.move(actions[:, d])
        return self.step_reward.copy(), self.done

    def moved_mask(self) -> np.ndarray:
        """(A,) bool: which agents have already moved in the current time step."""
        return np.arange(self.spec.n_agents) < self.turn


def manhattan(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise step counts between cells a (..., n, 2) and b (..., m, 2) on an open grid."""
    return np.abs(a[..., :, None, :] - b[..., None, :, :]).sum(-1)


def cell_distances(
    rows: int, cols: int, a: np.ndarray, b: np.ndarray, blocked: np.ndarray | None = None
) -> np.ndarray:
    """The one grid distance: fewest moves under the rules from cells ``a`` (..., n, 2) to
    cells ``b`` (..., m, 2), int64 (..., n, m).

    :func:`manhattan` on an open grid; around blocked cells breadth-first search over the
    legal moves (scipy's csgraph), cached per grid and source cell. Pairs that no path
    joins get :data:`UNREACHABLE`.
    """
    a = np.asarray(a, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    if blocked is None or not blocked.any():
        return manhattan(a, b)
    fields = _fields(rows, cols, np.ascontiguousarray(blocked, dtype=bool).tobytes())
    fa = (a[..., 0] * cols + a[..., 1])[..., :, None]
    fb = (b[..., 0] * cols + b[..., 1])[..., None, :]
    fa, fb = np.broadcast_arrays(fa, fb)
    uniq, inverse = np.unique(fa, return_inverse=True)
    field = fields.rows_for(uniq)
    return field[inverse.reshape(fa.shape), fb]


class _Fields:
    """Distance fields (fewest moves from one cell to every cell) of one blocked grid,
    computed on demand by breadth-first search and kept."""

    def __init__(self, rows: int, cols: int, blocked: np.ndarray) -> None:
        self.rows, self.cols, self.blocked = rows, cols, blocked
        self.known = np.zeros(rows * cols, dtype=bool)
        self.table = np.zeros(
            (rows * cols, rows * cols) if rows * cols <= 4096 else (0, 0), dtype=np.int64
        )
        self.extra: dict[int, np.ndarray] = {}  # rows of a grid too large for a full table

    def rows_for(self, flat: np.ndarray) -> np.ndarray:
        """(n, rows * cols) fields of the cells ``flat`` (n,)."""
        need = np.unique(flat[~self.known[flat]])
        if len(need):
            d = _breadth_first(self.rows, self.cols, need, self.blocked)
            if self.table.size:
                self.table[need] = d
            else:
                if len(self.extra) > 2048:
                    self.extra.clear()
                    self.known[:] = False
                self.extra.update(zip(need.tolist(), d, strict=True))
            self.known[need] = True
        if self.table.size:
            return self.table[flat]
        return (
            np.stack([self.extra[int(f)] for f in flat])
            if len(flat)
            else np.zeros((0, self.rows * self.cols), np.int64)
        )


@lru_cache(maxsize=8)
def _fields(rows: int, cols: int, blocked_bytes: bytes) -> _Fields:
    return _Fields(rows, cols, np.frombuffer(blocked_bytes, dtype=bool).reshape(rows, cols))


def _breadth_first(rows: int, cols: int, sources: np.ndarray, blocked: np.ndarray) -> np.ndarray:
    """(n, rows * cols) fewest moves from the flat cells ``sources`` (n,) to every cell
    (one unweighted search per source over the legal moves; :data:`UNREACHABLE` where none)."""
    from scipy.sparse.csgraph import shortest_path

    dist = shortest_path(
        _move_graph(rows, cols, blocked), method="D", unweighted=True, indices=sources
    )
    return np.where(np.isfinite(dist), dist, UNREACHABLE).astype(np.int64)


def _move_graph(rows: int, cols: int, blocked: np.ndarray) -> Any:
    """Sparse directed graph of the legal moves (:func:`move`): cell -> each cell one move
    reaches."""
    from scipy.sparse import csr_matrix

    n = rows * cols
    cells = np.stack(np.divmod(np.arange(n), cols), axis=-1)
    reach = move(cells[:, None, :], np.arange(len(DELTAS)), rows, cols, blocked)  # (n, 4, 2)
    u = np.repeat(np.arange(n)[:, None], len(DELTAS), axis=1)
    v = reach[..., 0] * cols + reach[..., 1]
    moved = v != u
    return csr_matrix((np.ones(int(moved.sum())), (u[moved], v[moved])), shape=(n, n))
