"""Perception runtime: file and HTTP sources, latest-frame dropping, camera failures retried,
the event loop kept free, geolocated interest points from the shipped weights."""

import asyncio
import math
import time
from types import SimpleNamespace as NS

import cv2
import numpy as np
import pytest

from companion.perception import FrameReader, InterestPoint, Perception, PerceptionStats
from geo import Camera, CoverageGrid

pytestmark = pytest.mark.timeout(120)


def write_video(path, frames, fps: float) -> str:
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()
    return str(path)


class SlowPipeline:
    """Stands in for the network: takes 50 ms a frame, finds nothing."""

    def __init__(self) -> None:
        self.calls = 0

    def step(self, image, mpp=None):
        self.calls += 1
        time.sleep(0.05)
        return []


def grid_around(lat: float, lon: float) -> CoverageGrid:
    return CoverageGrid.from_origin(lat - 0.001, lon - 0.001, 12, 12, 20.0)


async def test_file_source_drops_what_the_worker_cannot_take(tmp_path):
    frames = [np.full((48, 64, 3), i, np.uint8) for i in range(60)]
    src = write_video(tmp_path / "v.avi", frames, fps=200.0)
    slow = SlowPipeline()
    p = Perception(
        src, Camera.from_fov(64, 48, 70.0), grid_around(37.0, 37.0), lambda s: None, pipeline=slow
    )
    ticks = 0

    async def ticker():
        nonlocal ticks
        while True:
            await asyncio.sleep(0.01)
            ticks += 1

    t = asyncio.create_task(ticker())
    points = [ip async for ip in p.points()]  # a file source ends at EOF
    t.cancel()
    assert points == []
    s = p.stats
    assert s.frames == 60 and s.camera_errors == 0
    assert s.processed == slow.calls and 0 < s.processed < 60
    assert s.dropped > 0 and s.processed + s.dropped <= s.frames
    # the loop kept running while the worker thread slept through the frames
    assert ticks >= 0.5 * s.processed * 5


async def test_unreachable_camera_is_counted_and_retried_not_fatal():
    import socket

    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    p = Perception(
        f"http://127.0.0.1:{port}/stream.mjpg",
        Camera.from_fov(64, 48, 70.0),
        grid_around(37.0, 37.0),
        lambda s: None,
        pipeline=SlowPipeline(),
        stall_s=0.5,
        backoff_s=(0.05, 0.2),
    )

    async def consume():
        async for _ in p.points():
            pass

    task = asyncio.create_task(consume())
    deadline = time.monotonic() + 20
    while p.stats.camera_errors < 3 and time.monotonic() < deadline:
        await asyncio.sleep(0.05)
    assert p.stats.camera_errors >= 3 and not task.done()
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


def test_reader_keeps_only_the_latest_frame():
    stats = PerceptionStats()
    r = FrameReader("unused", stats)
    for i in range(5):
        r._put(np.full((2, 2, 3), i, np.uint8))
    frame, stamp = r.take(0.1)
    assert frame[0, 0, 0] == 4 and stats.frames == 5 and stats.dropped == 4
    assert r.take(0.01) is None


def _track(tid, box, cls=1, hits=5):
    return NS(
        id=tid,
        box=np.array(box, np.float32),
        cls=cls,
        hits=hits,
        confidence=0.8,
        centre=(box[0] + box[2] / 2, box[1] + box[3] / 2),
    )


def test_geolocation_rules():
    from geo import Pose

    cam = Camera.from_fov(640, 480, 70.0)
    pose = Pose(37.0, 37.0, 40.0)
    grid = grid_around(37.0, 37.0)
    p = Perception("unused", cam, grid, lambda s: pose)
    centre_box = [300, 220, 40, 40]  # centre pixel (320, 240): right below the drone
    tracks = [
        _track(1, centre_box),
        _track(2, centre_box, cls=0),
        _track(3, centre_box, hits=1),
        _track(4, [0, 100, 50, 50]),
    ]
    assert p.geolocate(tracks, 640, 480, 1.0) == []  # not settled yet: one sighting
    out = p.geolocate([], 640, 480, 1.25)  # out of view before it settled: emitted now
    assert [ip.track_id for ip in out] == [1]  # healthy, too young, cut by the edge: no
    ip = out[0]
    assert isinstance(ip, InterestPoint) and ip.cell == grid.to_cell(ip.lat, ip.lon)
    assert ip.stamp == 1.0  # its last sighting
    assert math.isclose(ip.lat, 37.0, abs_tol=1e-6) and math.isclose(ip.lon, 37.0, abs_tol=1e-6)
    # a track in view: emitted once settled (6 sightings); again (an update) only when the
    # estimate rests on 4x the sightings
    counts = [len(p.geolocate([_track(7, centre_box)], 640, 480, 2.0 + k)) for k in range(25)]
    assert [k for k, n in enumerate(counts) if n] == [5, 23]
    assert p.geolocate([], 640, 480, 30.0) == []  # emitted already: nothing when it goes
    p.pose_at = lambda s: None
    assert p.geolocate([_track(5, centre_box)], 640, 480, 3.0) == [] and p.stats.no_pose == 1


async def test_hovering_over_damage_yields_accurate_points(tmp_path):
    """The shipped weights, hovering 40 m over a damaged building of a held-out scene."""
    from companion.perception import Pipeline
    from geo import Pose
    from sitl_harness.camera import SimCamera
    from sitl_harness.scene import generate_scene

    scene = generate_scene(1005)
    target = next(b for b in scene.buildings if b.cls == "damaged")
    lat, lon = scene.to_latlon(target.centre[0] + 4.0, target.centre[1] - 3.0)
    pose = Pose(float(lat), float(lon), 40.0, 0.01, -0.02, 0.3)
    cam = Camera.from_fov(640, 480, 70.0)
    sim = SimCamera(scene, cam, seed=3, drop_prob=0.0)
    frames = [sim.render(pose) for _ in range(10)]
    src = write_video(tmp_path / "hover.avi", [f.image for f in frames], fps=10.0)
    p = Perception(
        src,
        cam,
        grid_around(pose.lat, pose.lon),
        lambda s: pose,
        pipeline=Pipeline(threads=1),
        emit_hits=2,
    )
    points = [ip async for ip in p.points()]
    assert target.id in {g.id for g in frames[0].gt}
    assert points, "no interest points"
    near = []
    for ip in points:
        e, n = scene.to_local(ip.lat, ip.lon)
        near.append(
            min(
                math.hypot(e - b.centre[0], n - b.centre[1])
                for b in scene.buildings
                if b.cls == "damaged"
            )
        )
        assert ip.cell is not None and 0 < ip.confidence <= 1
    assert max(near) < 6.0
    local = [scene.to_local(ip.lat, ip.lon) for ip in points]
    assert min(math.hypot(e - target.centre[0], n - target.centre[1]) for e, n in local) < 3.0


async def test_mjpeg_stream_survives_a_camera_outage():
    """HTTP MJPEG (the harness's camera server): read, lose the server, get it back."""
    from sitl_harness.mjpeg import MjpegServer

    rng = np.random.default_rng(0)
    server = MjpegServer(lambda: rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), fps=20).start()
    p = Perception(
        server.url,
        Camera.from_fov(64, 48, 70.0),
        grid_around(37.0, 37.0),
        lambda s: None,
        pipeline=SlowPipeline(),
        stall_s=1.0,
        backoff_s=(0.1, 0.4),
    )

    async def consume():
        async for _ in p.points():
            pass

    async def until(cond, timeout=30.0):
        deadline = time.monotonic() + timeout
        while not cond() and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        return cond()

    task = asyncio.create_task(consume())
    try:
        assert await until(lambda: p.stats.processed >= 3)
        server.stop()
        assert await until(lambda: p.stats.camera_errors >= 1)
        before = p.stats.frames
        server.start()  # same port
        assert await until(lambda: p.stats.reconnects >= 1 and p.stats.frames > before + 3)
        assert not task.done()
    finally:
        task.cancel()
        server.stop()
    with pytest.raises(asyncio.CancelledError):
        await task
