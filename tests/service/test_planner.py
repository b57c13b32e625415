"""The planner: canonical episode, policy step, and the waypoint area check."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.planner import (
    Planner,
    UnsafeTarget,
    canonical_agents,
    nearest_free_cell,
    survey_route,
    waypoint_for,
)
from geo import CoverageGrid, MissionArea
from models.registry import make_policy

CENTRE = (42.629, 13.29)


class ScriptedPolicy:
    """A hostile policy: whatever actions it is told, wherever the drone is."""

    name = "scripted"

    def __init__(self, actions):
        self.actions = list(actions)

    def reset(self, batch):
        pass

    def act(self, batch):
        return np.array([self.actions.pop(0) if self.actions else 0] * batch.size)


def polygon_area(points_m, centre=CENTRE):
    """A MissionArea from (east, north) metre vertices around centre (flat-earth offsets)."""
    lat0, lon0 = centre
    ring = [
        (lat0 + n / 111_320.0, lon0 + e / (111_320.0 * math.cos(math.radians(lat0))))
        for e, n in points_m
    ]
    return MissionArea([ring])


def test_policy_moves_one_cell_towards_the_point():
    planner = Planner(10, 10, None, make_policy("greedy"))
    d = planner.decide([(0, 0), (9, 9)], 0, {(0, 3)})
    assert d.reason == "policy" and d.cell == (0, 1) and d.action_name == "right"


def test_the_any_grid_ddqn_plans_a_large_swarm_live():
    """The service loads the shipped any-grid model by name and flies it on a grid none of
    the fixed-size models serves: a drone next to the last point steps onto it."""
    pytest.importorskip("torch")
    planner = Planner(24, 30, None, make_policy("ddqn:any32"))
    agents = [(r, c) for r in (2, 12, 21) for c in (3, 15, 27)]  # 9 drones spread out
    d = planner.decide(agents, 4, {(12, 16)})  # drone 4 sits at (12, 15)
    assert d.reason == "policy" and d.cell == (12, 16)


def test_canonical_order_is_the_same_on_every_drone():
    cells = {"b": (1, 1), "a": (0, 0), "c": None}
    assert canonical_agents(cells, "b", (2, 2)) == ([(0, 0), (2, 2)], 1)
    assert canonical_agents(cells, "c", (5, 5)) == ([(0, 0), (1, 1), (5, 5)], 2)


def test_co_located_drones_split_the_work():
    """Two drones in one cell must not chase the same point: with the canonical order a
    planning policy computes one joint plan and each drone follows its own part."""
    planner = Planner(10, 10, None, make_policy("insertion"))
    agents, points = [(5, 5), (5, 5)], {(5, 0), (5, 9)}
    first = planner.decide(agents, 0, points).cell
    second = planner.decide(agents, 1, points).cell
    assert {first, second} == {(5, 4), (5, 6)}


def test_survey_then_hold():
    planner = Planner(4, 4, None, make_policy("greedy"), survey=[(0, 0), (0, 3)])
    assert planner.decide([(0, 0)], 0, set()).cell == (0, 3)
    assert planner.decide([(0, 3)], 0, set()).reason == "hold"


def test_survey_lanes_cover_every_band():
    for swath in (1, 2, 3):
        routes = [survey_route(10, 10, None, i, 3, swath) for i in range(3)]
        bands = [(0, 3), (3, 7), (7, 10)]
        for route, (c0, c1) in zip(routes, bands, strict=True):
            lanes = sorted({c for _, c in route})
            assert all(c0 <= c < c1 for c in lanes)
            assert len(lanes) == -(-(c1 - c0) // swath)  # enough lanes for the band
            # every column of the band is within the swath of some lane
            assert all(
                min(abs(c - lane) for lane in lanes) <= swath / 2 + 0.5 for c in range(c0, c1)
            )
            assert {r for r, _ in route} == {0, 9}  # each lane runs the whole length


def test_survey_lane_skips_no_go_ends():
    nogo = np.zeros((5, 2), bool)
    nogo[0, :] = nogo[4, :] = True
    assert survey_route(5, 2, nogo, 0, 1, 2) == [(1, 1), (3, 1)]


def test_waypoint_refuses_cells_outside_the_area():
    grid = CoverageGrid.from_origin(*CENTRE, 4, 4, 20.0)
    wp = waypoint_for(grid, (1, 2), 30.0)
    assert grid.to_cell(wp.lat, wp.lon) == (1, 2)
    for bad in [(-1, 0), (0, 4), (4, 4)]:
        with pytest.raises(UnsafeTarget):
            waypoint_for(grid, bad, 30.0)
    with pytest.raises(UnsafeTarget):
        waypoint_for(grid, (0, 0), float("nan"))


def test_nearest_free_cell_avoids_no_go():
    nogo = np.zeros((3, 3), bool)
    nogo[0, 0] = True
    assert nearest_free_cell(3, 3, nogo, (-5, -5)) in {(0, 1), (1, 0)}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    verts=st.lists(st.tuples(st.floats(-120, 120), st.floats(-120, 120)), min_size=3, max_size=7),
    actions=st.lists(st.integers(0, 3), min_size=1, max_size=40),
    start=st.tuples(st.integers(0, 20), st.integers(0, 20)),
)
def test_no_waypoint_ever_leaves_the_area(verts, actions, start):
    """Random mission areas, a policy saying anything: every waypoint made is inside."""
    hull = _convex_hull(verts)
    if len(hull) < 3 or _area(hull) < 2000.0:
        return
    grid = CoverageGrid.from_area(polygon_area(hull), 20.0)
    if grid.nogo.all():
        return
    planner = Planner(grid.rows, grid.cols, grid.nogo, ScriptedPolicy(actions))
    cell = nearest_free_cell(grid.rows, grid.cols, grid.nogo, start)
    for _ in range(len(actions)):
        d = planner.decide(
            [cell], 0, {nearest_free_cell(grid.rows, grid.cols, grid.nogo, (0, 0)), (-1, -1)}
        )
        try:
            wp = waypoint_for(grid, d.cell, 30.0)
        except UnsafeTarget:
            continue
        assert grid.contains(wp.lat, wp.lon)
        assert not grid.nogo[wp.cell]
        cell = wp.cell


def _cross(o, a, b):
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _convex_hull(points):
    pts = sorted(set(points))
    if len(pts) < 3:
        return pts
    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and _cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and _cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return lower[:-1] + upper[:-1]


def _area(poly):
    return (
        abs(
            sum(
                x0 * y1 - x1 * y0
                for (x0, y0), (x1, y1) in zip(poly, poly[1:] + poly[:1], strict=False)
            )
        )
        / 2
    )
