"""Exact optimal completion time of small coverage instances, vectorised over instances.

Under the rules of :mod:`world.core` an agent reaches a cell ``L`` moves away in
time step ``L`` (it moves once per step, and a shortest path can always be followed), and
passing over points on the way never hurts. So the optimal completion time is

    min over splits of the points among the agents of  max over agents a of  len(a, S_a)

where ``len(a, S)`` is the shortest *open* path from agent a's start through every point
of S (Held-Karp over subsets of points), and a split gives each point to one agent
(agents may get none). Both stages are dynamic programmes over subsets of points:

1. Held-Karp per agent: ``dp[S, j]`` = shortest path from the start through S ending at
   j in S, filled layer by layer (|S| = 1 .. P), all instances and agents at once.
2. Split: ``g_a[S]`` = best completion time for points S using agents 0..a,
   ``g_a[S] = min over T subset of S of max(g_{a-1}[S \\ T], len(a, T))``: 3^P pairs.

Work per instance is about A * (2^P * P^2 + 3^P). Limits (refused with a WorldError,
never a hang): at most :data:`MAX_POINTS` = 12 points and :data:`MAX_AGENTS` = 64 agents.
The paper's size (5 agents, 5 points) takes well under a millisecond per instance when
batched (see docs/BENCHMARKS.md).

Distances are the fewest moves under the rules (:func:`world.core.cell_distances`):
Manhattan on an open grid, breadth-first search around blocked cells, and
:data:`world.core.UNREACHABLE` where no path exists. The programmes' empty states
(a mask without its end point) are unreachable too. Any route length of at least
``UNREACHABLE`` is impossible; a point no agent can reach makes an instance's time ``inf``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING

import numpy as np

from world.core import UNREACHABLE, Instance, WorldError, cell_distances

if TYPE_CHECKING:
    from geo.grid import Cell

MAX_POINTS = 12
MAX_AGENTS = 64

_CHUNK_ELEMENTS = 500_000  # work arrays per chunk of instances, to bound memory


# ------------------------------------------------------------------- subset tables
@cache
def _subsets(n: int) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """Popcount layers of masks, and all (mask, submask) pairs sorted by mask."""
    masks = np.arange(1 << n)
    pop = np.zeros(1 << n, dtype=np.int64)
    for j in range(n):
        pop += (masks >> j) & 1
    layers = [masks[pop == k] for k in range(n + 1)]
    pm, ps = np.zeros(1, np.int64), np.zeros(1, np.int64)
    for j in range(n):  # each new bit is in neither, in the mask only, or in both
        bit = 1 << j
        pm = np.concatenate([pm, pm | bit, pm | bit])
        ps = np.concatenate([ps, ps, ps | bit])
    order = np.argsort(pm, kind="stable")
    pm, ps = pm[order], ps[order]
    starts = np.flatnonzero(np.r_[True, pm[1:] != pm[:-1]])
    return layers, pm, ps, starts


def _check_size(n_agents: int, n_points: int) -> None:
    if n_points > MAX_POINTS:
        raise WorldError(f"the exact optimum is limited to {MAX_POINTS} points, got {n_points}")
    if n_agents > MAX_AGENTS:
        raise WorldError(f"the exact optimum is limited to {MAX_AGENTS} agents, got {n_agents}")


# ------------------------------------------------------------------------ the DPs
def _held_karp(d0: np.ndarray, dpp: np.ndarray) -> np.ndarray:
    """dp (N, A, 2^P, P): shortest open path from each start through mask ending at j."""
    n, a, p = d0.shape
    layers = _subsets(p)[0]
    bits = 1 << np.arange(p)
    dp = np.full((n, a, 1 << p, p), UNREACHABLE, dtype=np.int64)
    dp[:, :, bits, np.arange(p)] = d0
    d_to = dpp.transpose(0, 2, 1)[:, None, None]  # (N, 1, 1, j, i) = d(i -> j)
    for layer in layers[2:]:
        prev = layer[:, None] ^ bits[None, :]  # (L, j): the mask without j
        best = (dp[:, :, prev, :] + d_to).min(-1)  # (N, A, L, j)
        inside = (layer[:, None] & bits[None, :]) != 0
        dp[:, :, layer, :] = np.where(inside, best, UNREACHABLE)
    return dp


def _route_costs(dp: np.ndarray) -> np.ndarray:
    cost = dp.min(-1)  # (N, A, 2^P)
    cost[:, :, 0] = 0
    return cost


def _split(cost: np.ndarray, keep: bool = False) -> tuple[np.ndarray, list[np.ndarray]]:
    """Best max over agents for every mask: (N, 2^P) after the last agent, and each stage."""
    p = int(np.log2(cost.shape[2]))
    _, pm, ps, starts = _subsets(p)
    g = cost[:, 0]
    stages = [g]
    for a in range(1, cost.shape[1]):
        cand = np.maximum(g[:, pm ^ ps], cost[:, a, ps])
        g = np.minimum.reduceat(cand, starts, axis=1)
        if keep:
            stages.append(g)
    return g, stages


def _problem(
    rows: int, cols: int, agents: np.ndarray, points: np.ndarray, blocked: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    d0 = cell_distances(rows, cols, agents, points, blocked)  # (N, A, P)
    dpp = cell_distances(rows, cols, points, points, blocked)  # (N, P, P)
    return d0, dpp


def optimal_times_from_distances(d0: np.ndarray, dpp: np.ndarray) -> np.ndarray:
    """Optimal completion times (N,) from start->point (N, A, P) and point->point (N, P, P)
    step counts; ``inf`` where some point is unreachable."""
    d0 = np.asarray(d0, dtype=np.int64)
    dpp = np.asarray(dpp, dtype=np.int64)
    n, a, p = d0.shape
    _check_size(a, p)
    out = np.zeros(n, dtype=np.float64)
    if p == 0 or n == 0:
        return out
    widest = max(len(layer) for layer in _subsets(p)[0])
    per_instance = a * max(widest * p * p, 3**p)
    chunk = max(1, _CHUNK_ELEMENTS // per_instance)
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        g, _ = _split(_route_costs(_held_karp(d0[lo:hi], dpp[lo:hi])))
        out[lo:hi] = g[:, -1]
    out[out >= UNREACHABLE] = np.inf
    return out


def optimal_times(
    rows: int, cols: int, agents: np.ndarray, points: np.ndarray, blocked: np.ndarray | None = None
) -> np.ndarray:
    """Exact optimal completion times of N instances: agents (N, A, 2), points (N, P, 2).

    Returns float64 (N,), ``inf`` for impossible instances. Raises WorldError past
    :data:`MAX_POINTS` points or :data:`MAX_AGENTS` agents.
    """
    agents = np.asarray(agents, dtype=np.int64)
    points = np.asarray(points, dtype=np.int64)
    _check_size(agents.shape[1], points.shape[1])
    return optimal_times_from_distances(*_problem(rows, cols, agents, points, blocked))


# --------------------------------------------------------------- one optimal plan
@dataclass(frozen=True)
class OptimalPlan:
    """An optimal solution of one instance.

    ``time``: the optimal completion time. ``routes[a]``: the indices (into the instance's
    points) agent a visits, in order; ``cells[a]`` the same as cells. Empty for idle agents.
    """

    time: int
    routes: tuple[tuple[int, ...], ...]
    cells: tuple[tuple[Cell, ...], ...]


def optimal_plan(instance: Instance) -> OptimalPlan:
    """The optimal completion time of one instance with an assignment and visiting order.

    Raises WorldError past the size limits or when a point cannot be reached.
    """
    agents = np.array(instance.agents, dtype=np.int64).reshape(1, -1, 2)
    points = np.array(instance.points, dtype=np.int64).reshape(1, -1, 2)
    n_agents, n_points = agents.shape[1], points.shape[1]
    _check_size(n_agents, n_points)
    if n_points == 0:
        return OptimalPlan(0, ((),) * n_agents, ((),) * n_agents)
    d0, dpp = _problem(instance.rows, instance.cols, agents, points, instance.blocked)
    dp = _held_karp(d0, dpp)
    cost = _route_costs(dp)
    g, stages = _split(cost, keep=True)
    best = int(g[0, -1])
    if best >= UNREACHABLE:
        raise WorldError("some interest point cannot be reached by any agent")
    _, pm, ps, _ = _subsets(n_points)
    sets = [0] * n_agents
    mask = (1 << n_points) - 1
    for a in range(n_agents - 1, 0, -1):  # undo the split, last agent first
        subs = ps[pm == mask]
        cand = np.maximum(stages[a - 1][0, mask ^ subs], cost[0, a, subs])
        sets[a] = int(subs[np.argmin(cand)])
        mask ^= sets[a]
    sets[0] = mask
    routes = tuple(_order(dp[0, a], dpp[0], sets[a]) for a in range(n_agents))
    cells = tuple(tuple(instance.points[i] for i in route) for route in routes)
    return OptimalPlan(best, routes, cells)


def _order(dp: np.ndarray, dpp: np.ndarray, mask: int) -> tuple[int, ...]:
    """Backtrack Held-Karp: the visiting order of ``mask`` that achieves its route length."""
    order: list[int] = []
    members = [j for j in range(dp.shape[1]) if mask >> j & 1]
    if not members:
        return ()
    last = min(members, key=lambda j: dp[mask, j])
    while True:
        order.append(last)
        prev = mask ^ (1 << last)
        if prev == 0:
            break
        here = dp[mask, last]
        last = next(
            i for i in range(dp.shape[1]) if prev >> i & 1 and dp[prev, i] + dpp[i, last] == here
        )
        mask = prev
    return tuple(reversed(order))
