"""Spare drones (issue 16, ``planner.spare_factor``): with that many drones per point
only an active subset plans (a bottleneck matching of drones to points, plus each
point's nearest drone); the spare drones stay where they are. Off by default."""

import numpy as np

from companion.planner import Planner
from models.registry import make_policy
from world.bounds import maxmin_bound


def test_no_more_drones_than_points_all_plan():
    planner = Planner(10, 10, None, make_policy("bottleneck"), spare_factor=1)
    assert planner.active([(0, 0), (9, 9)], [(5, 5), (1, 1), (2, 2)]) == [0, 1]


def test_off_by_default_every_drone_plans():
    planner = Planner(10, 10, None, make_policy("bottleneck"))
    assert planner.active([(0, 0), (0, 9), (9, 0)], [(0, 1)]) == [0, 1, 2]


def test_spare_drones_stay_and_the_needed_ones_plan():
    planner = Planner(10, 10, None, make_policy("bottleneck"), spare_factor=1)
    agents = [(0, 0), (0, 9), (9, 0), (9, 9), (5, 5)]
    points = {(0, 1), (9, 8)}
    assert planner.active(agents, sorted(points)) == [0, 3]
    d = planner.decide(agents, 4, points)
    assert d.reason == "spare" and d.cell == (5, 5)
    assert planner.decide(agents, 0, points).cell == (0, 1)
    assert planner.decide(agents, 3, points).cell == (9, 8)


def test_the_choice_is_the_same_whoever_computes_it_and_follows_new_points():
    planner = Planner(12, 12, None, make_policy("bottleneck"), spare_factor=1)
    rng = np.random.default_rng(3)
    agents = [tuple(map(int, c)) for c in rng.integers(0, 12, (9, 2))]
    points = [(0, 0), (11, 11)]
    first = planner.active(agents, points)
    assert planner.active(list(agents), list(points)) == first and len(first) <= 4
    more = planner.active(agents, [*points, (0, 11), (11, 0)])
    assert set(more) != set(first) and len(more) <= 8


def test_the_active_drones_reach_every_point_as_fast_as_the_whole_swarm_could():
    """The matching keeps the farthest point as near as any drone of the swarm can be."""
    planner = Planner(16, 16, None, make_policy("bottleneck"), spare_factor=1)
    rng = np.random.default_rng(7)
    for _ in range(20):
        cells = rng.choice(256, 14, replace=False)
        agents = [(int(c) // 16, int(c) % 16) for c in cells[:10]]
        points = [(int(c) // 16, int(c) % 16) for c in cells[10:]]
        sub = planner.active(agents, points)
        whole = maxmin_bound(16, 16, np.array([agents]), np.array([points]))[0]
        part = maxmin_bound(16, 16, np.array([[agents[i] for i in sub]]), np.array([points]))[0]
        assert part == whole and len(sub) < len(agents)
