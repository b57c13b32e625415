"""Baselines, the registry and the Policy protocol."""

import itertools

import numpy as np
import pytest

from world.core import CoverageBatch, WorldError, WorldSpec, cell_distances
from world.evaluate import run_episodes
from world.policies import (
    BASELINES,
    Policy,
    bottleneck_assignment,
    insertion_routes,
    make_baseline,
    moves_towards,
    step_towards,
)

UP, DOWN, LEFT, RIGHT = range(4)
PLANNERS = ("greedy", "insertion", "bottleneck")


def one(rows, cols, agents, points, blocked=None):
    spec = WorldSpec(rows, cols, len(agents), len(points))
    return CoverageBatch(spec, np.array([agents]), np.array([points]), blocked)


def test_registry_and_protocol():
    for name in BASELINES:
        policy = make_baseline(name)
        assert isinstance(policy, Policy) and policy.name == name
    with pytest.raises(WorldError, match="unknown baseline"):
        make_baseline("nope")
    with pytest.raises(WorldError, match="bad options"):
        make_baseline("greedy", speed=3)
    with pytest.raises(WorldError):
        make_baseline("insertion", criterion="whatever")


def test_greedy_breaks_ties_by_point_index():
    b = one(5, 5, [(2, 2)], [(2, 4), (2, 0)])
    assert make_baseline("greedy").act(b)[0] == RIGHT
    b = one(5, 5, [(2, 2)], [(2, 0), (2, 4)])
    assert make_baseline("greedy").act(b)[0] == LEFT


def test_step_towards_walks_shortest_paths_around_walls():
    blocked = np.zeros((5, 5), bool)
    blocked[0:4, 2] = True
    b = one(5, 5, [(0, 0)], [(0, 4)], blocked)
    goal = np.array([[0, 4]])
    dist = cell_distances(5, 5, np.array([[0, 0]]), goal, blocked)[0, 0]
    steps = 0
    while not b.done[0]:
        b.move(step_towards(b, 0, goal))
        steps += 1
    assert steps == dist == 12


def test_moves_towards_gives_every_first_step_of_a_shortest_path():
    b = one(6, 6, [(3, 3)], [(0, 0)])
    goal = np.array([[1, 5]])  # up and right both shorten the way
    assert moves_towards(b, 0, goal)[0].tolist() == [True, False, False, True]
    assert step_towards(b, 0, goal)[0] == 0  # the first of them
    assert moves_towards(b, 0, np.array([[3, 3]]))[0].all()  # already there: all equally far
    edge = one(6, 6, [(0, 0)], [(5, 5)])  # in a corner, moves off the grid stay put
    assert moves_towards(edge, 0, np.array([[0, 0]]))[0].tolist() == [True, False, True, False]


def test_baselines_act_on_the_first_of_their_moves():
    rng = np.random.default_rng(6)
    b = CoverageBatch.random(WorldSpec(8, 8, 3, 4), 16, rng)
    for name in ("greedy", "insertion", "bottleneck"):
        p = make_baseline(name)
        p.reset(b)
        moves = p.moves(b)
        assert moves.any(1).all() and np.array_equal(p.act(b), moves.argmax(1))


def test_bottleneck_assignment_is_optimal():
    rng = np.random.default_rng(0)
    for n_rows, n_cols in [(3, 3), (4, 2), (2, 5)]:
        for _ in range(20):
            cost = rng.integers(0, 9, (n_rows, n_cols))
            r, c = bottleneck_assignment(cost)
            assert len(r) == min(n_rows, n_cols) == len(set(c.tolist()))
            best = min(
                (
                    max(cost[i, j] for i, j in zip(rows, cols, strict=True)),
                    sum(cost[i, j] for i, j in zip(rows, cols, strict=True)),
                )
                for rows in itertools.permutations(range(n_rows), min(n_rows, n_cols))
                for cols in itertools.permutations(range(n_cols), min(n_rows, n_cols))
            )
            assert (cost[r, c].max(), cost[r, c].sum()) == best


def test_bottleneck_avoids_one_agent_doing_everything():
    b = one(1, 9, [(0, 4), (0, 0)], [(0, 3), (0, 1)])
    # agent 0 is nearer both points; the bottleneck sends it to (0, 3) and agent 1 to (0, 1)
    policy = make_baseline("bottleneck")
    assert run_episodes(policy, b)[0] == 1


def test_insertion_routes_cover_every_open_point_once():
    spec = WorldSpec(8, 8, 3, 6)
    b = CoverageBatch.random(spec, 30, np.random.default_rng(5))
    done = np.zeros((30, 6), bool)
    done[:, 0] = True
    routes = insertion_routes(b, b.agents, b.points, done)
    for r in routes:
        assert sorted(r[r >= 0].tolist()) == [1, 2, 3, 4, 5]


def test_insertion_splits_work_between_agents():
    # one agent near a cluster of two points, another far: "finish" balances finish times
    b = one(1, 10, [(0, 0), (0, 9)], [(0, 1), (0, 8)])
    assert run_episodes(make_baseline("insertion"), b)[0] == 1


@pytest.mark.parametrize("name", PLANNERS)
def test_batched_play_equals_one_by_one(name):
    spec = WorldSpec(7, 6, 3, 4)
    b = CoverageBatch.random(spec, 16, np.random.default_rng(11))
    agents, points = b.agents.copy(), b.points.copy()
    together = run_episodes(make_baseline(name), b)
    single = [
        run_episodes(
            make_baseline(name), CoverageBatch(spec, agents[i : i + 1], points[i : i + 1])
        )[0]
        for i in range(16)
    ]
    assert together.tolist() == single


@pytest.mark.parametrize("name", PLANNERS)
def test_policies_pick_up_any_state(name):
    """A policy reset on a half-played batch (the live planner's case) still finishes it."""
    spec = WorldSpec(8, 8, 4, 5)
    rng = np.random.default_rng(2)
    b = CoverageBatch.random(spec, 20, rng)
    for _ in range(3):
        b.step(rng.integers(0, 4, (20, 4)))
    policy = make_baseline(name)
    policy.reset(b)
    while not b.done.all():
        b.move(policy.act(b))
    assert b.terminated.all()


@pytest.mark.parametrize("name", PLANNERS)
def test_live_planner_turn_set_by_hand(name):
    b = one(6, 6, [(0, 0), (5, 5), (0, 5)], [(5, 4)])
    b.turn = 1  # the planner is agent 1: heading for its point at (5, 4)
    policy = make_baseline(name)
    policy.reset(b)
    assert policy.act(b)[0] == LEFT


def test_random_policy_is_seeded():
    b = CoverageBatch.random(WorldSpec(5, 5, 1, 1), 400, np.random.default_rng(0))
    a1, a2 = make_baseline("random", seed=3).act(b), make_baseline("random", seed=3).act(b)
    assert (a1 == a2).all() and set(a1.tolist()) == {0, 1, 2, 3}
    assert (make_baseline("random", seed=4).act(b) != a1).any()


@pytest.mark.parametrize("name", PLANNERS)
def test_baselines_on_a_grid_with_walls(name):
    from world.instances import InstanceSet

    blocked = np.zeros((7, 7), bool)
    blocked[1:7, 3] = True  # a wall with a gap in row 0
    iset = InstanceSet.random(WorldSpec(7, 7, 3, 4), 30, seed=1, blocked=blocked)
    res = run_episodes(make_baseline(name), iset.batch())
    assert (res >= 0).all() and (res >= iset.optimum).all()


def test_bottleneck_replans_when_a_live_batch_moved_its_agents():
    """The live planner rebuilds a t = 0 batch each tick; moved agents must trigger a re-plan."""
    policy = make_baseline("bottleneck")
    b = one(1, 9, [(0, 4), (0, 8)], [(0, 0), (0, 7)])
    b.turn = 0
    assert policy.act(b)[0] == LEFT  # agent 0 takes (0, 0), agent 1 takes (0, 7)
    b2 = one(1, 9, [(0, 4), (0, 1)], [(0, 0), (0, 7)])  # next tick: agent 1 flew to (0, 1)
    b2.turn = 0
    assert policy.act(b2)[0] == RIGHT  # now agent 0 should go for (0, 7)
