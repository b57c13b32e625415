"""Observation channels, centring, zero/blocked padding, local crop and downsampling."""

import numpy as np
import pytest

from world.core import CoverageBatch, WorldError, WorldSpec
from world.observation import ObservationSpec, observe


def batch(rows, cols, agents, points, blocked=None):
    spec = WorldSpec(rows, cols, len(agents), len(points))
    return CoverageBatch(spec, np.array([agents]), np.array([points]), blocked)


def test_global_map_is_centred_and_padded():
    b = batch(3, 4, [(0, 0), (1, 2)], [(2, 3)])
    local, glob = observe(b, ObservationSpec(local_size=3), observer=0)
    assert glob.shape == (1, 3, 5, 7) and glob.dtype == np.float32
    centre = (2, 3)
    others, unvisited, blocked = glob[0]
    # the other agent at (+1, +2), the point at (+2, +3) from the observer at (0, 0)
    assert others[centre[0] + 1, centre[1] + 2] == 1.0 and others.sum() == 1.0
    assert unvisited[centre[0] + 2, centre[1] + 3] == 1.0 and unvisited.sum() == 1.0
    # blocked: everything above row 0 and left of col 0 of the grid
    grid = np.zeros((5, 7), bool)
    grid[2:5, 3:7] = True
    assert (blocked == ~grid).all()
    # local window: the central 3 x 3 of the global map
    assert (local[0] == glob[0, :, 1:4, 2:5]).all()


def test_observer_is_not_drawn_but_coincident_agents_are():
    b = batch(3, 3, [(1, 1), (1, 1), (0, 0)], [(2, 2)])
    _, glob = observe(b, ObservationSpec(), observer=0)
    assert glob[0, 0, 2, 2] == 1.0 and glob[0, 0, 1, 1] == 1.0 and glob[0, 0].sum() == 2.0


def test_visited_points_vanish_and_no_go_cells_show():
    blocked = np.zeros((3, 3), bool)
    blocked[0, 2] = True
    b = batch(3, 3, [(1, 1)], [(1, 2), (2, 0)], blocked)
    b.move(np.array([3]))  # right: visits (1, 2)
    _, glob = observe(b, ObservationSpec(), observer=0)
    assert glob[0, 1].sum() == 1.0 and glob[0, 1, 2 + 1, 2 - 2] == 1.0
    assert glob[0, 2, 2 - 1, 2 + 0] == 1.0  # the no-go cell (0, 2) seen from (1, 2)


def test_local_window_past_the_map_is_blocked_padding():
    b = batch(2, 2, [(0, 0)], [(1, 1)])
    local, _ = observe(b, ObservationSpec(local_size=7))
    assert local.shape == (1, 3, 7, 7)
    assert local[0, 2, 0, 0] == 1.0 and local[0, 2, 3, 3] == 0.0
    assert local[0, 1, 4, 4] == 1.0


def test_downsampling_averages_k_by_k_blocks():
    b = batch(4, 4, [(0, 0), (0, 1)], [(3, 3), (2, 2)])
    spec1, spec2 = ObservationSpec(), ObservationSpec(downsample=2)
    _, full = observe(b, spec1, observer=0)
    _, down = observe(b, spec2, observer=0)
    assert full.shape == (1, 3, 7, 7) and down.shape == (1, 3, 4, 4)
    assert spec2.shapes(4, 4)[1] == (3, 4, 4)
    padded = np.zeros((3, 8, 8), np.float32)
    padded[2] = 1.0  # the far-side padding counts as blocked
    padded[:, :7, :7] = full[0]
    expected = padded.reshape(3, 4, 2, 4, 2).mean(axis=(2, 4))
    assert np.allclose(down[0], expected)
    # totals of agents and points are kept up to the 1/k^2 factor
    assert down[0, 0].sum() * 4 == pytest.approx(full[0, 0].sum())
    assert down[0, 1].sum() * 4 == pytest.approx(full[0, 1].sum())


def test_turn_channel_marks_agents_yet_to_move():
    b = batch(3, 3, [(0, 0), (1, 1), (2, 2)], [(0, 2)])
    spec = ObservationSpec(turn_channel=True)
    b.move(np.array([1]))  # agent 0 moved; now agent 1's turn
    _, glob = observe(b, spec)
    assert spec.channels[3] == "pending"
    pending = glob[0, 3]
    assert pending.sum() == 1.0 and pending[2 + 1, 2 + 1] == 1.0  # agent 2 at (+1, +1) of agent 1


def test_fixed_extent_serves_smaller_grids():
    spec = ObservationSpec(extent=6)
    b = batch(4, 5, [(3, 4)], [(0, 0)])
    _, glob = observe(b, spec)
    assert glob.shape == (1, 3, 11, 11)
    assert glob[0, 1, 5 - 3, 5 - 4] == 1.0
    with pytest.raises(WorldError):
        spec.window(7, 3)


def test_glimpses_at_scale_one_are_the_global_map():
    b = CoverageBatch.random(WorldSpec(6, 5, 3, 4), 4, np.random.default_rng(3))
    _, full = observe(b, ObservationSpec(extent=6))
    _, g1 = observe(b, ObservationSpec(extent=6, glimpse=11, scales=(1,)))
    assert np.array_equal(full, g1)


def test_glimpses_sum_counts_and_average_blocked_cells_per_scale():
    b = CoverageBatch.random(WorldSpec(9, 7, 4, 6), 6, np.random.default_rng(4))
    spec = ObservationSpec(extent=9, glimpse=5, scales=(3, 9))
    local, glob = observe(b, spec)
    assert glob.shape == (6, 6, 5, 5) == (6, *spec.shapes(9, 7)[1])
    _, full = observe(b, ObservationSpec(extent=9))  # 17 x 17, observer at (8, 8)
    padded = np.zeros((6, 3, 45, 45), np.float32)
    padded[:, 2] = 1.0
    padded[:, :, 14:31, 14:31] = full  # the 45 x 45 region of scale 9, observer at its centre
    for i, s in enumerate((3, 9)):
        lo = 22 - (5 * s) // 2
        region = padded[:, :, lo : lo + 5 * s, lo : lo + 5 * s]
        blocks = region.reshape(6, 3, 5, s, 5, s)
        want = np.concatenate([blocks[:, :2].sum((3, 5)), blocks[:, 2:].mean((3, 5))], axis=1)
        np.testing.assert_allclose(glob[:, 3 * i : 3 * i + 3], want, rtol=1e-6)
    # scale 9 covers the whole grid from anywhere: every point and every other agent is counted
    assert (glob[:, 4].sum((1, 2)) == 6).all() and (glob[:, 3].sum((1, 2)) == 3).all()


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(local_size=4),
        dict(local_size=0),
        dict(downsample=0),
        dict(extent=0),
        dict(glimpse=4),
        dict(glimpse=5, scales=(2,)),
        dict(glimpse=5, scales=()),
        dict(glimpse=5, downsample=2),
    ],
)
def test_bad_observation_specs(kwargs):
    with pytest.raises(WorldError):
        ObservationSpec(**kwargs)


def test_batched_observations_match_single_ones():
    spec = WorldSpec(6, 5, 3, 4)
    b = CoverageBatch.random(spec, 8, np.random.default_rng(2))
    obs = ObservationSpec(local_size=3, downsample=2)
    local, glob = observe(b, obs, observer=1)
    for i in range(8):
        single = CoverageBatch(spec, b.agents[i : i + 1], b.points[i : i + 1])
        l1, g1 = observe(single, obs, observer=1)
        assert (l1[0] == local[i]).all() and (g1[0] == glob[i]).all()


def test_symmetric_copies_are_the_flipped_and_transposed_observations():
    from world.observation import (
        SYMMETRIES,
        observe_symmetric,
        symmetric_actions,
        transform_cells,
    )

    blocked = np.zeros((4, 5), bool)
    blocked[3, 0] = True
    b = batch(4, 5, [(0, 1), (2, 4)], [(1, 3), (3, 4)], blocked)
    spec = ObservationSpec(local_size=3, extent=5)
    local, glob = observe_symmetric(b, spec)
    assert local.shape == (8, 3, 3, 3) and glob.shape == (8, 3, 9, 9)
    identity = observe(b, spec)
    assert (local[0] == identity[0][0]).all() and (glob[0] == identity[1][0]).all()
    # copy 7 transposes and flips both axes: the map turns by 180 degrees and transposes
    t, fr, fc = SYMMETRIES[7]
    assert t and fr and fc
    assert (glob[7] == glob[0][:, ::-1, ::-1].transpose(0, 2, 1)).all()
    assert (glob[1] == glob[0][:, :, ::-1]).all() and (glob[2] == glob[0][:, ::-1, :]).all()
    # the transformed grid's moves: a flip of the rows swaps up/down, a transpose up/left
    assert symmetric_actions(SYMMETRIES[2]).tolist() == [1, 0, 2, 3]
    assert symmetric_actions(SYMMETRIES[4]).tolist() == [2, 3, 0, 1]
    assert transform_cells(np.array([0, 1]), 4, 5, SYMMETRIES[7]).tolist() == [3, 3]
    with pytest.raises(WorldError, match="1..8"):
        observe_symmetric(b, spec, 9)
    with pytest.raises(
        WorldError, match="needs an observation extent"
    ):  # 4 x 5 and 5 x 4 maps differ
        observe_symmetric(b, ObservationSpec(), 8)
    assert observe_symmetric(b, ObservationSpec(), 4)[1].shape == (4, 3, 7, 9)
