"""Lower bounds on the optimal completion time, vectorised over instances.

* :func:`maxmin_bound` - the paper's eq. (6): ``max over points i of min over agents d of
  t_i(d)``, with t_i(d) the fewest moves from d's start to i (Manhattan on an open grid).
* :func:`subset_bound` - the exact optimum restricted to every subset of k points
  (k = 2, 3), maximised over the subsets.

Why the subset bounds are valid: take an optimal solution of the whole instance, with
completion time T*. For any subset S of the points, the very same agent walks visit every
point of S no later than T*, so they are a feasible solution of the instance restricted to
S; hence opt(S) <= T*. (Covering a superset can never be faster: the optimum is monotone
in the set of points.) Taking the maximum over all subsets of size k keeps the bound
valid. For k = 1 it *is* eq. (6) - opt({i}) = min_d t_i(d) - and since every subset of
size k - 1 lies inside one of size k, the bounds can only grow with k:

    maxmin_bound <= subset_bound(k=2) <= subset_bound(k=3) <= optimum.

The subset optima come from the same dynamic programme as the exact optimum
(:mod:`world.optimum`), with C(P, k) small problems per instance, so they stay
cheap long after the exact optimum is out of reach (any number of points).
"""

from __future__ import annotations

from itertools import combinations
from typing import overload

import numpy as np

from world.core import UNREACHABLE, Instance, cell_distances
from world.optimum import optimal_times_from_distances

TIGHT_K = 3  # the subset size of the "tight" bound in the evaluation tables


def _one(inst: Instance) -> tuple[int, int, np.ndarray, np.ndarray]:
    agents = np.array(inst.agents, dtype=np.int64).reshape(1, -1, 2)
    return inst.rows, inst.cols, agents, np.array(inst.points, dtype=np.int64).reshape(1, -1, 2)


def _batch_args(
    what: str, cols: int | None, agents: np.ndarray | None, points: np.ndarray | None
) -> tuple[int, np.ndarray, np.ndarray]:
    if cols is None or agents is None or points is None:
        raise TypeError(f"{what} takes one Instance, or rows, cols, agents and points")
    return cols, agents, points


@overload
def maxmin_bound(rows: Instance) -> float: ...
@overload
def maxmin_bound(
    rows: int, cols: int, agents: np.ndarray, points: np.ndarray, blocked: np.ndarray | None = None
) -> np.ndarray: ...
def maxmin_bound(
    rows: int | Instance,
    cols: int | None = None,
    agents: np.ndarray | None = None,
    points: np.ndarray | None = None,
    blocked: np.ndarray | None = None,
) -> np.ndarray | float:
    """Eq. (6) for N instances: agents (N, A, 2), points (N, P, 2) -> float64 (N,).

    0 for instances without points; ``inf`` where a point cannot be reached.
    ``maxmin_bound(instance)`` gives one Instance's bound as a float.
    """
    if isinstance(rows, Instance):
        return float(maxmin_bound(*_one(rows), blocked=rows.blocked)[0])
    cols, agents, points = _batch_args("maxmin_bound", cols, agents, points)
    d0 = cell_distances(rows, cols, agents, points, blocked)  # (N, A, P)
    if d0.shape[-1] == 0:
        return np.zeros(d0.shape[0])
    out = d0.min(1).max(1).astype(np.float64)
    out[out >= UNREACHABLE] = np.inf
    return out


@overload
def subset_bound(rows: Instance, cols: int | None = None, *, k: int = TIGHT_K) -> float: ...
@overload
def subset_bound(
    rows: int,
    cols: int,
    agents: np.ndarray,
    points: np.ndarray,
    k: int = TIGHT_K,
    blocked: np.ndarray | None = None,
) -> np.ndarray: ...
def subset_bound(
    rows: int | Instance,
    cols: int | None = None,
    agents: np.ndarray | None = None,
    points: np.ndarray | None = None,
    k: int = TIGHT_K,
    blocked: np.ndarray | None = None,
) -> np.ndarray | float:
    """Max over all k-point subsets of their exact optimum: float64 (N,).

    With fewer than k points it is the exact optimum of all of them.
    ``subset_bound(instance, k=3)`` gives one Instance's bound as a float.
    """
    if isinstance(rows, Instance):
        k = k if cols is None else cols  # subset_bound(instance, 3)
        return float(subset_bound(*_one(rows), k=k, blocked=rows.blocked)[0])
    cols, agents, points = _batch_args("subset_bound", cols, agents, points)
    d0 = cell_distances(rows, cols, agents, points, blocked)  # (N, A, P)
    dpp = cell_distances(rows, cols, points, points, blocked)  # (N, P, P)
    n, a, p = d0.shape
    if p == 0:
        return np.zeros(n)
    k = max(1, min(k, p))
    idx = np.array(list(combinations(range(p), k)), dtype=np.int64)  # (C, k)
    c = len(idx)
    sub0 = d0[:, :, idx].transpose(0, 2, 1, 3).reshape(n * c, a, k)
    subpp = dpp[:, idx[:, :, None], idx[:, None, :]].reshape(n * c, k, k)
    return optimal_times_from_distances(sub0, subpp).reshape(n, c).max(1)
