"""Coverage policies: the :class:`Policy` protocol, a registry, and the baselines.

A policy picks the move of the agent whose turn it is (``batch.turn``) in every episode
of a :class:`~world.core.CoverageBatch`. The same objects serve Monte Carlo
evaluation (many episodes) and the live planner (a one-episode batch built from the
swarm's shared map, with ``batch.turn`` set to the planner's own agent), so no policy
assumes it saw an episode from t = 0: plans are rebuilt from whatever state they meet.

Baselines (the yardsticks the DDQN must beat):

* ``random``     - uniform random moves (option ``seed``, default 0).
* ``greedy``     - head for the nearest unvisited point (ties: lowest point index).
* ``insertion``  - sequential greedy insertion: starting from empty routes at the agents'
  current cells, repeatedly insert the unassigned point, agent and route position that
  give the smallest resulting finish time of that agent (option
  ``criterion="increase"``: the smallest increase of it), ties broken by the increase and
  then by index. Agents follow their routes; the plan is rebuilt whenever points change
  (a point visited, an episode reset).
* ``bottleneck`` - bottleneck assignment, re-planned every time step: match agents to
  unvisited points (at most one each) minimising the largest agent-to-point distance
  (binary search over thresholds, each checked with scipy's linear_sum_assignment), the
  smallest total distance among those; each agent heads for its point.
DDQN models are built by :mod:`models.registry` (the world does not import models).

An agent without a target (no plan entry left) heads for its nearest unvisited point.
Moves follow shortest paths: the first action in ``ACTIONS`` order whose resulting cell
(:func:`world.core.move`) is closest to the target (:func:`world.core.cell_distances`,
around blocked cells too).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np
from scipy.optimize import linear_sum_assignment

from world.core import DELTAS, CoverageBatch, WorldError, cell_distances, move


@runtime_checkable
class Policy(Protocol):
    """What evaluation, training and the live planner call."""

    name: str

    def reset(self, batch: CoverageBatch) -> None:
        """Episodes (re)started: forget plans; ``batch`` may be in any state."""
        ...

    def act(self, batch: CoverageBatch) -> np.ndarray:
        """(B,) int actions for agent ``batch.turn`` in every episode (ignored where done)."""
        ...


# ---------------------------------------------------------------------- movement
def _distances(batch: CoverageBatch, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return cell_distances(batch.spec.rows, batch.spec.cols, a, b, batch.blocked)


def step_towards(batch: CoverageBatch, agent: int, targets: np.ndarray) -> np.ndarray:
    """Actions (B,) moving ``agent`` one step along a shortest path to ``targets`` (B, 2):
    the first action (in ACTIONS order) of :func:`moves_towards`."""
    return moves_towards(batch, agent, targets).argmax(1)


def moves_towards(batch: CoverageBatch, agent: int, targets: np.ndarray) -> np.ndarray:
    """(B, 4) bool: the moves whose resulting cell is nearest ``targets`` (B, 2), i.e. every
    first step of a shortest path; a move off the grid or onto a blocked cell counts as
    staying put."""
    nb = move(
        batch.agents[:, agent, None, :],
        np.arange(len(DELTAS)),
        batch.spec.rows,
        batch.spec.cols,
        batch.blocked,
    )  # (B, 4, 2)
    dist = _distances(batch, nb, np.asarray(targets, dtype=np.int64)[:, None, :])[..., 0]
    return dist == dist.min(1, keepdims=True)


def nearest_unvisited(batch: CoverageBatch, agent: int) -> np.ndarray:
    """(B,) index of the unvisited point nearest ``agent`` (lowest index on ties; 0 if none)."""
    dist = _distances(batch, batch.agents[:, agent, None, :], batch.points)[:, 0]
    return np.where(batch.visited, np.inf, dist).argmin(1)  # visited: after every unvisited one


def _go(batch: CoverageBatch, agent: int, target: np.ndarray) -> np.ndarray:
    """(B, 4) moves heading for point ``target`` (B,); where it is -1, for the nearest
    unvisited point."""
    target = np.where(target >= 0, target, nearest_unvisited(batch, agent))
    return moves_towards(batch, agent, batch.points[np.arange(batch.size), target])


class _Heading:
    """A baseline that heads for one target point per agent: ``moves`` gives every move
    along a shortest path to it (the set a teacher labels), ``act`` the first of them."""

    def moves(self, batch: CoverageBatch) -> np.ndarray:
        raise NotImplementedError

    def act(self, batch: CoverageBatch) -> np.ndarray:
        return self.moves(batch).argmax(1)


# ---------------------------------------------------------------------- baselines
class RandomPolicy:
    """Uniform random moves."""

    name = "random"

    def __init__(self, seed: int | None = 0) -> None:
        self.rng = np.random.default_rng(seed)  # seeded by default: evaluation tables repeat

    def reset(self, batch: CoverageBatch) -> None:
        pass

    def act(self, batch: CoverageBatch) -> np.ndarray:
        return self.rng.integers(0, len(DELTAS), batch.size)


class GreedyPolicy(_Heading):
    """Each agent heads for its nearest unvisited point (memoryless)."""

    name = "greedy"

    def reset(self, batch: CoverageBatch) -> None:
        pass

    def moves(self, batch: CoverageBatch) -> np.ndarray:
        return _go(batch, batch.turn, np.full(batch.size, -1))


class _Replanning(_Heading):
    """Keeps one target plan per episode; rebuilds it where the episode's state moved on.

    Stale: after reset(), a new batch size, points or visited flags that changed, and (with
    ``per_step``) a new time step or an agent that moved although its turn has not come
    yet in this step (a batch rebuilt from live positions).
    """

    per_step = False

    def __init__(self) -> None:
        self._seen: tuple[np.ndarray, ...] | None = None

    def reset(self, batch: CoverageBatch) -> None:
        self._seen = None

    def _stale(self, batch: CoverageBatch) -> np.ndarray:
        now = (batch.points, batch.visited, batch.t, batch.agents)
        if (
            self._seen is None
            or self._seen[0].shape != batch.points.shape
            or self._seen[3].shape != batch.agents.shape
        ):
            stale = np.ones(batch.size, dtype=bool)
            self._init(batch)
        else:
            old_p, old_v, old_t, old_a = self._seen
            stale = (old_p != batch.points).any((1, 2)) | (old_v != batch.visited).any(1)
            if self.per_step:
                waiting = slice(batch.turn, None)  # agents that have not moved in this step
                stale |= (old_t != batch.t) | (old_a[:, waiting] != batch.agents[:, waiting]).any(
                    (1, 2)
                )
        self._seen = tuple(x.copy() for x in now)
        return stale & ~batch.done

    def _init(self, batch: CoverageBatch) -> None:
        raise NotImplementedError


class InsertionPolicy(_Replanning):
    """Sequential greedy insertion of points into per-agent routes (see module doc)."""

    name = "insertion"

    def __init__(self, criterion: str = "finish") -> None:
        super().__init__()
        if criterion not in ("finish", "increase"):
            raise WorldError(
                f"insertion criterion must be 'finish' or 'increase', got {criterion!r}"
            )
        self.criterion = criterion
        self.name = "insertion" if criterion == "finish" else f"insertion({criterion})"
        self.routes = np.zeros((0, 0, 0), dtype=np.int64)

    def _init(self, batch: CoverageBatch) -> None:
        self.routes = np.full((batch.size, batch.spec.n_agents, batch.spec.n_points), -1, np.int64)

    def moves(self, batch: CoverageBatch) -> np.ndarray:
        stale = self._stale(batch)
        if stale.any():
            idx = np.flatnonzero(stale)
            self.routes[idx] = insertion_routes(
                batch, batch.agents[idx], batch.points[idx], batch.visited[idx], self.criterion
            )
        return _go(batch, batch.turn, self.routes[:, batch.turn, 0])


def insertion_routes(
    batch: CoverageBatch,
    agents: np.ndarray,
    points: np.ndarray,
    done: np.ndarray,
    criterion: str = "finish",
) -> np.ndarray:
    """Routes (n, A, P) of point indices (-1 padded) by sequential greedy insertion.

    agents (n, A, 2) start cells, points (n, P, 2), done (n, P) points to leave out.
    """
    n, n_agents = agents.shape[:2]
    p = points.shape[1]
    nodes = np.concatenate([points, agents], axis=1)  # points first, then agent starts
    dist = _distances(batch, nodes, nodes)  # (n, P + A, P + A), symmetric
    routes = np.full((n, n_agents, p), -1, dtype=np.int64)
    length = np.zeros((n, n_agents), dtype=np.int64)
    count = np.zeros((n, n_agents), dtype=np.int64)
    assigned = done.copy()
    ii = np.arange(n)[:, None, None]
    starts = np.broadcast_to(p + np.arange(n_agents)[None, :, None], (n, n_agents, 1))
    slot = np.arange(p + 1)
    for _ in range(p):
        active = ~assigned.all(1)
        if not active.any():
            break
        prev = np.concatenate([starts, routes], axis=2).clip(0)  # node before slot k
        nxt = np.concatenate([routes, np.full((n, n_agents, 1), -1)], axis=2)  # node at slot k
        has_next = nxt >= 0
        d_prev = dist[ii, prev][..., :p]  # (n, A, P+1, P): prev -> point
        d_next = dist[ii, nxt.clip(0)][..., :p]  # next -> point
        d_skip = dist[ii, prev, nxt.clip(0)]  # prev -> next
        delta = d_prev + np.where(has_next[..., None], d_next - d_skip[..., None], 0)
        finish = length[:, :, None, None] + delta
        first, second = (finish, delta) if criterion == "finish" else (delta, finish)
        bad = (slot[None, None, :] > count[:, :, None])[..., None] | assigned[:, None, None, :]
        first = np.where(bad, np.inf, first).reshape(
            n, -1
        )  # step counts as floats (exact); inf: never
        tied = first == first.min(1, keepdims=True)
        best = np.where(tied, second.reshape(n, -1), np.inf).argmin(1)
        a, k, q = np.unravel_index(best, (n_agents, p + 1, p))
        e = np.flatnonzero(active)
        a, k, q = a[e], k[e], q[e]
        row = routes[e, a]  # (m, P)
        shifted = np.concatenate([np.full((len(e), 1), -1), row[:, :-1]], axis=1)
        j = np.arange(p)[None, :]
        routes[e, a] = np.where(j < k[:, None], row, np.where(j == k[:, None], q[:, None], shifted))
        length[e, a] += delta[e, a, k, q]
        count[e, a] += 1
        assigned[e, q] = True
    return routes


def bottleneck_assignment(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Match rows to columns (min(rows, cols) pairs) minimising the largest cost, then
    the total cost among such matchings. Returns (row indices, column indices)."""
    cost = np.asarray(cost)
    values = np.unique(cost)
    lo, hi = 0, len(values) - 1
    while lo < hi:  # smallest threshold that still allows a full matching
        mid = (lo + hi) // 2
        over = cost > values[mid]
        r, c = linear_sum_assignment(over)
        if over[r, c].any():
            lo = mid + 1
        else:
            hi = mid
    return linear_sum_assignment(np.where(cost > values[lo], np.inf, cost))  # inf: a forbidden pair


class BottleneckPolicy(_Replanning):
    """Bottleneck assignment of agents to unvisited points, re-planned every time step."""

    name = "bottleneck"
    per_step = True

    def __init__(self) -> None:
        super().__init__()
        self.targets = np.zeros((0, 0), dtype=np.int64)

    def _init(self, batch: CoverageBatch) -> None:
        self.targets = np.full((batch.size, batch.spec.n_agents), -1, dtype=np.int64)

    def moves(self, batch: CoverageBatch) -> np.ndarray:
        stale = self._stale(batch)
        for i in np.flatnonzero(stale):
            open_ = np.flatnonzero(~batch.visited[i])
            cost = _distances(batch, batch.agents[i], batch.points[i, open_])
            rows, cols = bottleneck_assignment(cost)
            self.targets[i] = -1
            self.targets[i, rows] = open_[cols]
        return _go(batch, batch.turn, self.targets[:, batch.turn])


# ----------------------------------------------------------------------- registry
POLICIES: dict[str, Callable[..., Policy]] = {
    "random": RandomPolicy,
    "greedy": GreedyPolicy,
    "insertion": InsertionPolicy,
    "bottleneck": BottleneckPolicy,
}
BASELINES: tuple[str, ...] = tuple(POLICIES)


def make_baseline(name: str, **options: object) -> Policy:
    """A baseline by name (:data:`POLICIES`). WorldError for unknown names or options.

    DDQN models and checkpoints are built by :func:`models.registry.make_policy`, which
    also accepts every baseline name (the world knows nothing of models)."""
    if name not in POLICIES:
        raise WorldError(f"unknown baseline {name!r} (known: {', '.join(BASELINES)})")
    try:
        return POLICIES[name](**options)
    except TypeError as exc:
        raise WorldError(f"bad options for policy {name!r}: {exc}") from None
