"""The camera delay: geolocation at the exposure's pose, and its online estimate from
static buildings (companion.perception.DelayEstimator), against synthetic flights whose
frames arrive a known time after they were exposed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.perception import DelayEstimator
from companion.service import PoseHistory
from geo import Camera, Pose

LAT0, LON0 = 47.0, 8.0
M_PER_DEG = 6_371_000.0 * math.pi / 180.0
CAM = Camera.from_fov(640, 480, 90.0)


def _pose(east: float, north: float, yaw: float = 0.0) -> Pose:
    return Pose(
        LAT0 + north / M_PER_DEG, LON0 + east / (M_PER_DEG * math.cos(math.radians(LAT0))), 36.0,
        0.0, 0.0, yaw,
    )  # fmt: skip


def _stop_and_go(t: float) -> tuple[float, float]:
    """North at 5 m/s, a stop of 2 s, then east at 5 m/s (east, north metres)."""
    if t < 4.0:
        return 0.0, 5.0 * t
    if t < 6.0:
        return 0.0, 20.0
    return 5.0 * (t - 6.0), 20.0


def _straight(t: float) -> tuple[float, float]:
    return 0.0, 5.0 * t


BUILDINGS = [(e, n) for e in (-12.0, 0.0, 12.0, 24.0) for n in (-6.0, 8.0, 20.0, 32.0)]


def _fly(path, delay: float, seconds: float = 10.0, fps: float = 4.0):
    """(pose history sampled at 20 Hz, sightings (building, arrival stamp, u, v))."""
    history = PoseHistory()
    for k in range(int(seconds * 20) + 1):
        t = k / 20
        history.add(t, _pose(*path(t)))
    sightings = []
    for k in range(int(delay * fps) + 1, int(seconds * fps)):
        t = k / fps
        exposed = _pose(*path(t - delay))
        for b, (e, n) in enumerate(BUILDINGS):
            lat = LAT0 + n / M_PER_DEG
            lon = LON0 + e / (M_PER_DEG * math.cos(math.radians(LAT0)))
            uv = CAM.ground_to_pixel(lat, lon, exposed)
            if uv is not None and CAM.in_image(*uv):
                sightings.append((b, t, *uv))
    return history, sightings


def test_pose_history_interpolates_between_samples():
    h = PoseHistory()
    h.add(0.0, Pose(47.0, 8.0, 30.0, 0.0, 0.0, math.radians(350)))
    h.add(1.0, Pose(47.001, 8.002, 40.0, 0.2, 0.0, math.radians(10)))
    p = h.at(0.25)
    assert p.lat == pytest.approx(47.00025) and p.lon == pytest.approx(8.0005)
    assert p.height == pytest.approx(32.5) and p.roll == pytest.approx(0.05)
    assert math.degrees(p.yaw) % 360 == pytest.approx(355.0)  # the short way round north
    assert h.at(1.5).lat == 47.001 and h.at(2.5) is None  # nearest within max_gap, then none


@pytest.mark.parametrize("true_delay", [0.3, 0.8])
def test_delay_is_found_where_the_velocity_changes(true_delay):
    history, sightings = _fly(_stop_and_go, true_delay)
    est = DelayEstimator(CAM, history.at, delay_s=0.0, window=2000)
    for s in sightings:
        est.add(*s)
    for _ in range(3):
        est.update()
    assert est.excitation >= est.min_excitation
    assert est.delay_s == pytest.approx(true_delay, abs=0.03)


def test_delay_stays_where_it_is_not_observable():
    """At a constant velocity every sighting moves alike: no information, no change."""
    history, sightings = _fly(_straight, 0.5)
    est = DelayEstimator(CAM, history.at, delay_s=0.2, window=2000)
    for s in sightings:
        est.add(*s)
    assert est.update() is False and est.delay_s == 0.2
    assert est.excitation < est.min_excitation


def test_a_track_that_jumps_between_buildings_is_left_out():
    history, sightings = _fly(_stop_and_go, 0.5)
    est = DelayEstimator(CAM, history.at, window=4000)
    for s in sightings:
        est.add(*s)
    far = [(99, t, u + (300 if k % 2 else 0), v) for k, (_, t, u, v) in enumerate(sightings[:40])]
    for s in far:
        est.add(*s)
    for _ in range(3):
        est.update()
    assert est.delay_s == pytest.approx(0.5, abs=0.03)


def test_perception_geolocates_at_the_estimated_delay():
    """The runtime end to end: a damaged building seen while stopping is placed where it is
    once the delay is estimated, and a metre per 0.2 s of delay off without the estimate."""
    from types import SimpleNamespace as NS

    from companion.perception import Perception
    from geo.grid import CoverageGrid

    history, sightings = _fly(_stop_and_go, 0.6)
    grid = CoverageGrid.from_origin(LAT0 - 0.001, LON0 - 0.001, 12, 12, 20.0)
    errors = {}
    for estimate in (False, True):
        p = Perception("unused", CAM, grid, history.at, estimate_delay=estimate, estimate_every=4)
        by_stamp: dict[float, list] = {}
        for b, t, u, v in sightings:
            by_stamp.setdefault(t, []).append((b, u, v))
        for t, seen in sorted(by_stamp.items()):
            tracks = [
                NS(id=b, box=np.array([u - 10, v - 10, 20, 20], np.float32), cls=1, hits=9,
                   confidence=0.9, centre=(u, v))
                for b, u, v in seen
            ]  # fmt: skip
            p.geolocate(tracks, 640, 480, t)
        err = []
        for b, (lat, lon) in p.positions().items():
            e = (lon - LON0) * M_PER_DEG * math.cos(math.radians(LAT0))
            n = (lat - LAT0) * M_PER_DEG
            err.append(math.hypot(e - BUILDINGS[b][0], n - BUILDINGS[b][1]))
        errors[estimate] = max(err)
        if estimate:
            assert p.stats.delay_s == pytest.approx(0.6, abs=0.05)
    assert errors[False] > 2.0  # 5 m/s x 0.6 s while moving
    assert errors[True] < 0.6


def test_a_point_near_a_found_neighbour_is_that_building():
    from companion.perception import same_building
    from geo.grid import CoverageGrid

    grid = CoverageGrid.from_origin(LAT0, LON0, 10, 10, 20.0)

    def at(x: float, y: float) -> tuple[float, float]:
        lat, lon = grid.from_grid_xy(x, y)
        return float(lat), float(lon)

    found = {(2, 3): None, (5, 5): None}
    # 3 m east of cell (2, 3)'s edge, in (2, 4): the same building
    assert same_building(grid, *at(83.0, 50.0), found, 5.0) == (2, 3)
    assert same_building(grid, *at(88.0, 50.0), found, 5.0) is None  # 8 m: another one
    # diagonal neighbour: the distance to its corner counts
    assert same_building(grid, *at(122.0, 122.0), found, 5.0) == (5, 5)
    assert same_building(grid, *at(124.0, 124.0), found, 5.0) is None
    assert same_building(grid, *at(83.0, 50.0), found, 0.0) is None  # merging off
    assert same_building(grid, *at(70.0, 50.0), found, 5.0) is None  # its own cell: not a merge


def test_a_first_point_waits_for_the_delay_estimate_a_while():
    """Hovering (nothing to estimate from): a settled track is held HOLD_S, then emitted."""
    from types import SimpleNamespace as NS

    from companion.perception import HOLD_S, Perception
    from geo.grid import CoverageGrid

    grid = CoverageGrid.from_origin(LAT0 - 0.001, LON0 - 0.001, 12, 12, 20.0)
    pose = _pose(0.0, 0.0)
    p = Perception("unused", CAM, grid, lambda s: pose, estimate_delay=True)
    track = NS(id=1, box=np.array([300, 220, 40, 40], np.float32), cls=1, hits=5,
               confidence=0.9, centre=(320.0, 240.0))  # fmt: skip
    stamps = [k * 0.5 for k in range(int(2 * HOLD_S) + 2)]
    emitted = [t for t in stamps if p.geolocate([track], 640, 480, t)]
    assert emitted == [HOLD_S] and not p.delay.calibrated


def test_a_second_track_of_a_building_is_merged_into_the_first():
    from companion.perception import same_building
    from geo.grid import CoverageGrid

    grid = CoverageGrid.from_origin(LAT0, LON0, 10, 10, 20.0)

    def at(x: float, y: float) -> tuple[float, float]:
        lat, lon = grid.from_grid_xy(x, y)
        return float(lat), float(lon)

    seen = [(*at(57.0, 45.0), (2, 2))]  # own earlier point, cell (2, 2)
    found = {(2, 2): None}
    assert same_building(grid, *at(66.0, 45.0), found, 5.0) is None  # 6 m from the edge
    assert same_building(grid, *at(66.0, 45.0), found, 5.0, seen) == (2, 2)  # 9 m: its twin
    assert same_building(grid, *at(69.0, 45.0), found, 5.0, seen) is None  # 12 m: another
