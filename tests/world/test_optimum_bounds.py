"""Exact optimum against brute force; bounds <= optimum <= every baseline (hypothesis)."""

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from world.bounds import maxmin_bound, subset_bound
from world.core import (
    UNREACHABLE,
    CoverageBatch,
    Instance,
    WorldError,
    WorldSpec,
    cell_distances,
    random_instances,
)
from world.evaluate import run_episodes
from world.optimum import MAX_POINTS, optimal_plan, optimal_times
from world.policies import BASELINES, make_baseline, step_towards


def brute_force(rows, cols, agents, points, blocked=None):
    """Every assignment of points to agents, every visiting order."""
    cells = np.array(list(agents) + list(points))
    d = cell_distances(rows, cols, cells, cells, blocked)
    n_a = len(agents)
    best = np.inf
    for assign in itertools.product(range(n_a), repeat=len(points)):
        worst = 0
        for a in range(n_a):
            mine = [n_a + i for i, x in enumerate(assign) if x == a]
            if mine:
                worst = max(
                    worst,
                    min(
                        sum(d[u, v] for u, v in zip((a, *perm), perm, strict=False))
                        for perm in itertools.permutations(mine)
                    ),
                )
        best = min(best, worst)
    return best


@pytest.mark.parametrize(("n_agents", "n_points"), [(1, 1), (1, 5), (2, 4), (3, 3), (3, 5)])
def test_optimum_matches_brute_force(n_agents, n_points):
    spec = WorldSpec(6, 7, n_agents, n_points)
    agents, points = random_instances(spec, 12, np.random.default_rng(n_agents * 10 + n_points))
    got = optimal_times(6, 7, agents, points)
    expected = [
        brute_force(6, 7, a.tolist(), p.tolist()) for a, p in zip(agents, points, strict=True)
    ]
    assert got.tolist() == expected


def test_optimum_around_blocked_cells():
    blocked = np.zeros((5, 5), bool)
    blocked[1:5, 2] = True  # a wall with a gap at the top
    spec = WorldSpec(5, 5, 2, 3)
    agents, points = random_instances(spec, 10, np.random.default_rng(4), blocked)
    got = optimal_times(5, 5, agents, points, blocked)
    expected = [
        brute_force(5, 5, a.tolist(), p.tolist(), blocked)
        for a, p in zip(agents, points, strict=True)
    ]
    assert got.tolist() == expected
    cells = np.stack(np.divmod(np.arange(25), 5), -1)
    d = cell_distances(5, 5, cells, cells, blocked)
    free = ~blocked.ravel()
    assert (
        d[np.ix_(free, free)] < 5 * 5
    ).all()  # the wall has a gap: every free cell reaches every other
    assert (d[np.ix_(free, ~free)] == UNREACHABLE).all()  # no move enters a blocked cell


def test_unreachable_point_is_impossible():
    blocked = np.zeros((3, 3), bool)
    blocked[0, 1] = blocked[1, 0] = blocked[1, 1] = True
    agents, points = np.array([[[2, 2]]]), np.array([[[0, 0]]])
    assert optimal_times(3, 3, agents, points, blocked)[0] == np.inf
    assert maxmin_bound(3, 3, agents, points, blocked)[0] == np.inf
    with pytest.raises(WorldError):
        optimal_plan(Instance(3, 3, ((2, 2),), ((0, 0),), blocked))


def test_points_under_agents_and_duplicates_cost_nothing():
    agents = np.array([[[0, 0], [4, 4]]])
    points = np.array([[[0, 0], [0, 0], [4, 4]]])
    assert optimal_times(5, 5, agents, points)[0] == 0


def follow(plan, inst: Instance) -> int:
    """Play the plan under the rules: each agent walks to its points in order."""
    batch = CoverageBatch.from_instances([inst])
    queues = [list(route) for route in plan.routes]
    while not batch.done[0]:
        for a in range(batch.spec.n_agents):
            q = queues[a]
            while q and batch.visited[0, q[0]]:
                q.pop(0)
            target = batch.points[0, q[0]] if q else batch.agents[0, a]
            batch.move(step_towards(batch, a, target[None]))
    return int(batch.completion[0])


def test_optimal_plan_is_a_real_solution():
    spec = WorldSpec(9, 9, 4, 6)
    agents, points = random_instances(spec, 20, np.random.default_rng(7))
    times = optimal_times(9, 9, agents, points)
    for i in range(20):
        inst = Instance(
            9, 9, tuple(map(tuple, agents[i].tolist())), tuple(map(tuple, points[i].tolist()))
        )
        plan = optimal_plan(inst)
        assert plan.time == times[i]
        assert sorted(j for route in plan.routes for j in route) == list(range(6))
        assert plan.cells[0] == tuple(inst.points[j] for j in plan.routes[0])
        assert follow(plan, inst) == plan.time


def test_optimum_refuses_past_its_limits():
    agents = np.zeros((1, 2, 2), int)
    points = np.ones((1, MAX_POINTS + 1, 2), int)
    with pytest.raises(WorldError, match="limited"):
        optimal_times(30, 30, agents, points)
    with pytest.raises(WorldError, match="limited"):
        optimal_times(30, 30, np.zeros((1, 65, 2), int), points[:, :2])
    assert np.isfinite(subset_bound(30, 30, agents, points, k=3)).all()  # bounds still work


def test_subset_bound_of_size_one_is_eq6():
    spec = WorldSpec(8, 8, 3, 5)
    agents, points = random_instances(spec, 50, np.random.default_rng(1))
    d = np.abs(agents[:, :, None, :] - points[:, None, :, :]).sum(-1)
    eq6 = d.min(1).max(1)
    assert (maxmin_bound(8, 8, agents, points) == eq6).all()
    assert (subset_bound(8, 8, agents, points, k=1) == eq6).all()
    assert (subset_bound(8, 8, agents, points, k=5) == optimal_times(8, 8, agents, points)).all()


@st.composite
def instances(draw):
    rows = draw(st.integers(2, 6))
    cols = draw(st.integers(2, 6))
    cells = rows * cols
    n_agents = draw(st.integers(1, min(3, cells - 1)))
    n_points = draw(st.integers(1, min(5, cells - n_agents)))
    picks = draw(
        st.lists(
            st.integers(0, cells - 1),
            min_size=n_agents + n_points,
            max_size=n_agents + n_points,
            unique=True,
        )
    )
    flat = np.array(picks)
    c = np.stack(np.divmod(flat, cols), -1)
    blocked = None
    if draw(st.booleans()):  # some no-go cells among the free ones
        free = sorted(set(range(cells)) - set(picks))
        walls = (
            draw(st.lists(st.sampled_from(free), unique=True, max_size=len(free))) if free else []
        )
        if walls:
            blocked = np.zeros((rows, cols), bool)
            blocked.flat[walls] = True
    return rows, cols, c[:n_agents], c[n_agents:], blocked


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(instances())
def test_bounds_below_optimum_below_baselines(case):
    rows, cols, agents, points, blocked = case
    a, p = agents[None], points[None]
    lo1 = maxmin_bound(rows, cols, a, p, blocked)[0]
    lo2 = subset_bound(rows, cols, a, p, k=2, blocked=blocked)[0]
    lo3 = subset_bound(rows, cols, a, p, k=3, blocked=blocked)[0]
    opt = optimal_times(rows, cols, a, p, blocked)[0]
    assert lo1 <= lo2 <= lo3 <= opt
    assume(np.isfinite(opt))  # every point reachable by some agent
    limit = 4 * rows * cols * len(points)
    spec = WorldSpec(rows, cols, len(agents), len(points), max_steps=limit)
    for name in BASELINES:
        completion = run_episodes(make_baseline(name), CoverageBatch(spec, a, p, blocked))[0]
        if name == "random":
            assert completion == -1 or completion >= opt
        else:
            assert opt <= completion < limit, name


def test_bounds_of_one_instance():
    blocked = np.zeros((4, 4), bool)
    blocked[1, 0:3] = True
    inst = Instance(4, 4, ((0, 0), (3, 3)), ((2, 0), (0, 3), (3, 0)), blocked)
    a, p = np.array([inst.agents]), np.array([inst.points])
    assert maxmin_bound(inst) == maxmin_bound(4, 4, a, p, blocked)[0] == 4
    assert subset_bound(inst, 3) == subset_bound(inst, k=3) == optimal_times(4, 4, a, p, blocked)[0]
    assert subset_bound(inst, 2) == subset_bound(4, 4, a, p, k=2, blocked=blocked)[0]
