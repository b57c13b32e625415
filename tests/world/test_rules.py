"""The rules of world.core: moves, edges, blocked cells, visits, turns, rewards."""

import numpy as np
import pytest

from world.core import CoverageBatch, Instance, WorldError, WorldSpec, random_instances
from world.observation import ObservationSpec, observe

UP, DOWN, LEFT, RIGHT = range(4)


def one(rows, cols, agents, points, blocked=None, **rules):
    spec = WorldSpec(rows, cols, len(agents), len(points), **rules)
    return CoverageBatch(spec, np.array([agents]), np.array([points]), blocked)


def test_moves_follow_array_convention():
    b = one(5, 5, [(2, 2)], [(4, 4)])
    for action, expected in ((UP, (1, 2)), (DOWN, (2, 2)), (LEFT, (2, 1)), (RIGHT, (2, 2))):
        b.move(np.array([action]))
        assert tuple(b.agents[0, 0]) == expected


@pytest.mark.parametrize(
    ("cell", "action"), [((0, 0), UP), ((0, 0), LEFT), ((3, 4), DOWN), ((3, 4), RIGHT)]
)
def test_move_off_the_grid_stays(cell, action):
    b = one(4, 5, [cell], [(2, 2)])
    b.move(np.array([action]))
    assert tuple(b.agents[0, 0]) == cell


def test_move_onto_blocked_cell_stays():
    blocked = np.zeros((3, 3), bool)
    blocked[1, 2] = True
    b = one(3, 3, [(1, 1)], [(0, 0)], blocked)
    b.move(np.array([RIGHT]))
    assert tuple(b.agents[0, 0]) == (1, 1)
    b.move(np.array([UP]))
    assert tuple(b.agents[0, 0]) == (0, 1)


def test_point_under_an_agent_is_visited_at_t0():
    b = one(4, 4, [(1, 1), (3, 3)], [(1, 1), (0, 3)])
    assert b.visited[0].tolist() == [True, False]
    assert not b.done[0]
    done = one(4, 4, [(1, 1), (0, 3)], [(1, 1), (0, 3)])
    assert done.terminated[0] and done.completion[0] == 0


def test_completion_time_is_the_step_number():
    b = one(1, 6, [(0, 0), (0, 5)], [(0, 3)])
    for _ in range(3):
        assert not b.done[0]
        b.step(np.array([[RIGHT, RIGHT]]))
    assert b.terminated[0] and b.completion[0] == 3 and b.t[0] == 3


def test_turn_order_agent1_sees_agent0_move_and_rewards():
    b = one(3, 3, [(0, 0), (0, 2)], [(0, 1), (2, 2)], r_p=2.0, r_n=0.5)
    r0 = b.move(np.array([RIGHT]))  # agent 0 lands on the point (0, 1)
    assert r0[0] == 2.0 and b.visited[0, 0] and b.turn == 1
    local, glob = observe(b, ObservationSpec(local_size=3))
    # agent 1 at (0, 2) sees agent 0 one column to its left, already moved
    assert local[0, 0, 1, 0] == 1.0
    assert local[0, 1].sum() == 0.0  # the point (0, 1) is visited: no unvisited mark there
    r1 = b.move(np.array([LEFT]))  # agent 1 lands on the same, already visited point
    assert r1[0] == -0.5
    assert b.t[0] == 1 and b.turn == 0
    assert b.step_reward[0] == 1.5


def test_step_reward_is_the_sum_of_moves():
    b = one(3, 3, [(0, 0), (2, 2)], [(0, 1), (2, 1)])
    reward, done = b.step(np.array([[RIGHT, LEFT]]))
    assert reward[0] == pytest.approx(2.0) and done[0]


def test_truncation_at_the_step_limit():
    spec = WorldSpec(4, 4, 1, 1, max_steps=6)
    b = CoverageBatch(spec, np.array([[[0, 0]]]), np.array([[[3, 3]]]))
    for _ in range(6):
        assert not b.done[0]
        b.step(np.array([[UP]]))
    assert b.truncated[0] and not b.terminated[0] and b.completion[0] == -1 and b.t[0] == 6


def test_finished_episodes_do_not_move_or_earn():
    b = one(1, 4, [(0, 0)], [(0, 1)])
    b.step(np.array([[RIGHT]]))
    assert b.done[0]
    reward, _ = b.step(np.array([[RIGHT]]))
    assert reward[0] == 0.0 and tuple(b.agents[0, 0]) == (0, 1) and b.t[0] == 1


def test_batched_episodes_are_independent():
    spec = WorldSpec(3, 3, 1, 1)
    b = CoverageBatch(spec, np.array([[[0, 0]], [[2, 2]]]), np.array([[[0, 1]], [[0, 0]]]))
    b.step(np.array([[RIGHT], [UP]]))
    assert b.agents[:, 0].tolist() == [[0, 1], [1, 2]]
    assert b.done.tolist() == [True, False]


def test_bad_actions_rejected():
    b = one(3, 3, [(0, 0)], [(2, 2)])
    with pytest.raises(ValueError):
        b.move(np.array([4]))
    with pytest.raises(ValueError):
        b.move(np.array([0, 1]))


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(rows=0, cols=5, n_agents=1, n_points=1),
        dict(rows=1, cols=1, n_agents=1, n_points=1),
        dict(rows=3, cols=3, n_agents=5, n_points=5),
        dict(rows=5, cols=5, n_agents=0, n_points=1),
        dict(rows=5, cols=5, n_agents=1, n_points=1, max_steps=7),
    ],
)
def test_impossible_specs_raise(kwargs):
    with pytest.raises(WorldError):
        WorldSpec(**kwargs)


def test_instance_validation():
    with pytest.raises(WorldError):
        Instance(3, 3, ((0, 3),), ((1, 1),))
    blocked = np.zeros((3, 3), bool)
    blocked[1, 1] = True
    with pytest.raises(WorldError):
        Instance(3, 3, ((0, 0),), ((1, 1),), blocked)


def test_random_instances_use_distinct_free_cells():
    blocked = np.zeros((4, 4), bool)
    blocked[0] = True
    spec = WorldSpec(4, 4, 5, 7)
    agents, points = random_instances(spec, 200, np.random.default_rng(0), blocked)
    cells = np.concatenate([agents, points], axis=1)
    flat = cells[..., 0] * 4 + cells[..., 1]
    assert all(len(set(row)) == 12 for row in flat.tolist())
    assert not blocked[cells[..., 0], cells[..., 1]].any()


def test_reset_replaces_only_masked_episodes():
    spec = WorldSpec(5, 5, 2, 2)
    rng = np.random.default_rng(3)
    b = CoverageBatch.random(spec, 4, rng)
    b.step(np.zeros((4, 2), int))
    keep = b.agents[[1, 3]].copy()
    b.reset(np.array([True, False, True, False]), rng)
    assert b.t.tolist() == [0, 1, 0, 1]
    assert (b.agents[[1, 3]] == keep).all()


def reference_bfs(rows, cols, source, blocked):
    """Plain breadth-first search over the legal moves (the rules' definition)."""
    from world.core import UNREACHABLE

    far = UNREACHABLE
    dist = np.full((rows, cols), far, dtype=np.int64)
    dist[source] = 0
    frontier = [source]
    while frontier:
        nxt = []
        for r, c in frontier:
            for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                rr, cc = r + dr, c + dc
                if (
                    0 <= rr < rows
                    and 0 <= cc < cols
                    and not blocked[rr, cc]
                    and dist[rr, cc] == far
                ):
                    dist[rr, cc] = dist[r, c] + 1
                    nxt.append((rr, cc))
        frontier = nxt
    return dist


def test_cell_distances_match_breadth_first_search():
    from world.core import cell_distances, manhattan

    rng = np.random.default_rng(8)
    for rows, cols in ((5, 7), (8, 3), (6, 6)):
        blocked = rng.random((rows, cols)) < 0.3
        cells = np.stack(np.divmod(np.arange(rows * cols), cols), -1)
        got = cell_distances(rows, cols, cells, cells, blocked)
        for i, (r, c) in enumerate(cells.tolist()):
            assert (got[i] == reference_bfs(rows, cols, (r, c), blocked).ravel()).all()
        assert (cell_distances(rows, cols, cells, cells) == manhattan(cells, cells)).all()
        assert cell_distances(rows, cols, cells[:0], cells, blocked).shape == (0, rows * cols)
        # batched (..., n, 2) x (..., m, 2) -> (..., n, m), the same fields
        batched = cell_distances(
            rows, cols, np.stack([cells[:3], cells[3:6]]), np.stack([cells, cells]), blocked
        )
        assert (batched == np.stack([got[:3], got[3:6]])).all()
