"""Simulated downward camera: geometry against geo.Camera, ground truth, effects."""

import math

import cv2
import numpy as np
import pytest

from geo import Camera, Pose
from sitl_harness.camera import SimCamera
from sitl_harness.scene import generate_scene

CLEAN = {"blur": False, "noise": False, "exposure": False, "jpeg_quality": None, "drop_prob": 0.0}


@pytest.fixture(scope="module")
def scene():
    return generate_scene(21, size_m=(80.0, 80.0))


def nadir_camera(w: int, h: int, height: float, gsd: float) -> Camera:
    """A camera whose ground resolution at ``height`` equals ``gsd``."""
    return Camera.from_fov(w, h, math.degrees(2 * math.atan(0.5 * w * gsd / height)))


def pose_over_pixel(scene, x: float, y: float, height: float, **att) -> Pose:
    e, n = scene.pixel_to_local(x, y)
    lat, lon = scene.to_latlon(float(e), float(n))
    return Pose(lat, lon, height, **att)


def test_zero_attitude_render_is_the_orthophoto_crop(scene):
    w, h, x0, y0 = 160, 120, 300, 250
    cam = nadir_camera(w, h, 30.0, scene.gsd)
    sim = SimCamera(scene, cam, **CLEAN)
    # the principal point (w-1)/2, (h-1)/2 looks straight down at this scene pixel
    frame = sim.render(pose_over_pixel(scene, x0 + (w - 1) / 2, y0 + (h - 1) / 2, 30.0))
    crop = scene.image[y0 : y0 + h, x0 : x0 + w].astype(int)
    diff = np.abs(frame.image.astype(int) - crop)
    assert diff.mean() < 1.0 and np.percentile(diff, 99) <= 3


def test_yaw_turns_the_view(scene):
    """Nose east (yaw +90 deg): the image top shows the east, i.e. the crop turned left."""
    s, x0, y0 = 120, 280, 300
    cam = nadir_camera(s, s, 30.0, scene.gsd)
    sim = SimCamera(scene, cam, **CLEAN)
    frame = sim.render(
        pose_over_pixel(scene, x0 + (s - 1) / 2, y0 + (s - 1) / 2, 30.0, yaw=math.pi / 2)
    )
    crop = np.rot90(scene.image[y0 : y0 + s, x0 : x0 + s], 1).astype(int)
    diff = np.abs(frame.image.astype(int) - crop)
    assert diff.mean() < 1.5


def test_tilted_views_sample_the_ground_geo_says_they_see(scene):
    """For roll/pitch/yaw, the colour at a pixel is the orthophoto colour at the ground point
    geo.Camera.pixel_to_ground gives for that pixel (an independent path: geodesics)."""
    cam = Camera.from_fov(200, 150, 60.0)
    sim = SimCamera(scene, cam, **CLEAN)
    rng = np.random.default_rng(0)
    errs = []
    for _ in range(6):
        pose = pose_over_pixel(
            scene,
            *rng.uniform(300, 500, 2),
            25.0,
            roll=rng.uniform(-0.25, 0.25),
            pitch=rng.uniform(-0.25, 0.25),
            yaw=rng.uniform(-math.pi, math.pi),
        )
        img = sim.render(pose).image.astype(np.float32)
        for u, v in rng.uniform([10, 10], [190, 140], (30, 2)):
            lat, lon = cam.pixel_to_ground(u, v, pose)
            x, y = scene.local_to_pixel(*scene.to_local(lat, lon))
            ref = cv2.getRectSubPix(scene.image, (1, 1), (float(x), float(y)))[0, 0].astype(
                np.float32
            )
            got = cv2.getRectSubPix(img, (1, 1), (float(u), float(v)))[0, 0]
            errs.append(np.abs(ref - got).mean())
    assert np.median(errs) < 4.0


def test_gt_boxes_contain_projected_centres_and_stay_in_the_image(scene):
    cam = Camera.from_fov(320, 240, 70.0)
    sim = SimCamera(scene, cam, **CLEAN, min_visibility=0.3)
    rng = np.random.default_rng(1)
    seen = 0
    for _ in range(20):
        pose = pose_over_pixel(
            scene,
            *rng.uniform(150, 650, 2),
            rng.uniform(20, 45),
            roll=rng.normal(0, 0.08),
            pitch=rng.normal(0, 0.08),
            yaw=rng.uniform(-math.pi, math.pi),
        )
        gt = sim.render(pose).gt
        assert gt == sim.ground_truth(pose)
        for g in gt:
            assert 0 <= g.x and 0 <= g.y and g.x + g.w <= 320 + 1e-6 and g.y + g.h <= 240 + 1e-6
            assert 0.3 <= g.visibility <= 1.0
            b = scene.building(g.id)
            assert g.cls == b.cls
            if g.visibility == 1.0:
                seen += 1
                uv = cam.ground_to_pixel(*scene.to_latlon(*b.centre), pose)
                assert uv is not None
                cx, cy = uv[0] + 0.5, uv[1] + 0.5  # OpenCV pixel centres -> box coordinates
                assert g.x <= cx <= g.x + g.w and g.y <= cy <= g.y + g.h
                # a fully visible box is the footprint's bounding box
                u, v = cam.offsets_to_pixels(
                    *(b.footprint - np.array(scene.to_local(pose.lat, pose.lon))).T,
                    pose.roll,
                    pose.pitch,
                    pose.yaw,
                    pose.height,
                )
                assert g.x == pytest.approx(u.min() + 0.5, abs=0.05)
                assert g.w == pytest.approx(u.max() - u.min(), abs=0.05)
                assert g.h == pytest.approx(v.max() - v.min(), abs=0.05)
    assert seen >= 10


def test_partly_visible_buildings_are_clipped_or_skipped(scene):
    cam = Camera.from_fov(200, 150, 70.0)
    b = max(scene.buildings, key=lambda b: np.ptp(b.footprint[:, 0]) * np.ptp(b.footprint[:, 1]))
    e, n = b.centre
    sim = SimCamera(scene, cam, **CLEAN, min_visibility=0.0)
    # put the building's centre on the left image edge: about half of it is in view
    half_w = 25.0 * math.tan(math.radians(35))
    lat, lon = scene.to_latlon(e + half_w, n)
    g = {x.id: x for x in sim.ground_truth(Pose(lat, lon, 25.0))}[b.id]
    assert g.x == 0.0 and 0.3 < g.visibility < 0.7
    sim.min_visibility = 0.75
    assert b.id not in {x.id for x in sim.ground_truth(Pose(lat, lon, 25.0))}


def test_dropped_frames_and_determinism(scene):
    cam = Camera.from_fov(96, 72, 70.0)
    pose = pose_over_pixel(scene, 400, 400, 30.0)
    runs = []
    for _ in range(2):
        sim = SimCamera(scene, cam, seed=4, drop_prob=0.25)
        runs.append([sim.render(pose) for _ in range(120)])
    dropped = [f.dropped for f in runs[0]]
    assert 15 <= sum(dropped) <= 45
    assert dropped == [f.dropped for f in runs[1]]
    for a, b in zip(*runs, strict=True):
        assert a.index == b.index
        if a.dropped:
            assert a.image is None and a.gt == [] and a.jpeg is None
        else:
            assert np.array_equal(a.image, b.image) and a.gt == b.gt
    other = SimCamera(scene, cam, seed=5, drop_prob=0.0).render(pose)
    assert not np.array_equal(other.image, next(f for f in runs[0] if not f.dropped).image)


def sharpness(img: np.ndarray) -> float:
    return float(cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cv2.CV_64F).var())


def test_motion_blur_follows_speed_and_yaw_rate(scene):
    cam = Camera.from_fov(160, 160, 60.0)
    pose = pose_over_pixel(scene, 400, 400, 20.0)
    opts = dict(CLEAN, blur=True, exposure_time=1 / 30)
    still = SimCamera(scene, cam, **opts).render(pose).image
    moving = SimCamera(scene, cam, **opts).render(pose, velocity=(12.0, 0.0, 0.0)).image
    assert sharpness(moving) < 0.6 * sharpness(still)
    # blur along the flight (north = image up) smears rows, not columns
    gy = (
        np.abs(np.diff(moving.astype(float), axis=0)).mean()
        / np.abs(np.diff(still.astype(float), axis=0)).mean()
    )
    gx = (
        np.abs(np.diff(moving.astype(float), axis=1)).mean()
        / np.abs(np.diff(still.astype(float), axis=1)).mean()
    )
    assert gy < gx
    spin = SimCamera(scene, cam, **opts).render(pose, yaw_rate=3.0).image
    c, r = slice(60, 100), slice(0, 30)
    assert sharpness(spin[r, r]) / sharpness(still[r, r]) < sharpness(spin[c, c]) / sharpness(
        still[c, c]
    )


def test_exposure_noise_and_jpeg(scene):
    cam = Camera.from_fov(120, 90, 60.0)
    pose = pose_over_pixel(scene, 400, 400, 30.0)
    sim = SimCamera(scene, cam, seed=2, blur=False, noise=False, jpeg_quality=None, drop_prob=0.0)
    levels = [sim.render(pose).image.mean() for _ in range(150)]
    assert np.std(levels) > 1.0  # exposure drifts and jumps
    fixed = SimCamera(scene, cam, **CLEAN)
    assert len({float(fixed.render(pose).image.mean()) for _ in range(5)}) == 1
    clean = fixed.render(pose).image.astype(float)
    noisy = SimCamera(scene, cam, **dict(CLEAN, noise=True)).render(pose).image.astype(float)
    assert 1.0 < np.abs(noisy - clean).mean() < 12.0
    jp = SimCamera(scene, cam, **dict(CLEAN, jpeg_quality=30)).render(pose)
    assert jp.jpeg[:2] == b"\xff\xd8"
    assert np.array_equal(
        cv2.imdecode(np.frombuffer(jp.jpeg, np.uint8), cv2.IMREAD_COLOR), jp.image
    )
    assert 0.5 < np.abs(jp.image.astype(float) - clean).mean() < 15.0


def test_high_altitude_uses_a_downsampled_level(scene):
    """At 8x the native ground resolution the render matches a box-filtered orthophoto,
    not an aliased point sample."""
    w, h = 80, 60
    cam = nadir_camera(w, h, 80.0, scene.gsd * 8)
    sim = SimCamera(scene, cam, **CLEAN)
    x0, y0 = 160, 200
    frame = sim.render(pose_over_pixel(scene, x0 + (w * 8 - 1) / 2, y0 + (h * 8 - 1) / 2, 80.0))
    ref = cv2.resize(
        scene.image[y0 : y0 + h * 8, x0 : x0 + w * 8], (w, h), interpolation=cv2.INTER_AREA
    )
    assert np.abs(frame.image.astype(int) - ref.astype(int)).mean() < 3.0


def test_lens_distortion_follows_the_calibration(scene):
    """A calibrated camera with barrel distortion: pixels show the ground geo says they see
    (geo undistorts), and ground-truth boxes enclose the distorted footprints."""
    K = np.array([[150.0, 0, 99.5], [0, 150.0, 74.5], [0, 0, 1]])
    cam = Camera.from_calibration(K, [-0.25, 0.06, 0.001, -0.001, 0.0], 200, 150)
    sim = SimCamera(scene, cam, **CLEAN, min_visibility=0.3)
    ideal = SimCamera(scene, Camera.from_calibration(K, np.zeros(5), 200, 150), **CLEAN)
    rng = np.random.default_rng(3)
    errs, moved = [], []
    for _ in range(4):
        pose = pose_over_pixel(
            scene,
            *rng.uniform(300, 500, 2),
            25.0,
            roll=rng.uniform(-0.1, 0.1),
            yaw=rng.uniform(-math.pi, math.pi),
        )
        img = sim.render(pose).image.astype(np.float32)
        moved.append(np.abs(img - ideal.render(pose).image.astype(np.float32)).mean())
        for u, v in rng.uniform([5, 5], [195, 145], (40, 2)):
            lat, lon = cam.pixel_to_ground(u, v, pose)
            x, y = scene.local_to_pixel(*scene.to_local(lat, lon))
            ref = cv2.getRectSubPix(scene.image, (1, 1), (float(x), float(y)))[0, 0].astype(
                np.float32
            )
            errs.append(
                np.abs(ref - cv2.getRectSubPix(img, (1, 1), (float(u), float(v)))[0, 0]).mean()
            )
        for g in sim.ground_truth(pose):
            b = scene.building(g.id)
            e0, n0 = scene.to_local(pose.lat, pose.lon)
            t = np.linspace(0, 1, 20)[:, None]
            edge = np.concatenate(
                [
                    a + (c - a) * t
                    for a, c in zip(b.footprint, np.roll(b.footprint, -1, 0), strict=True)
                ]
            )
            u, v = cam.offsets_to_pixels(
                edge[:, 0] - e0, edge[:, 1] - n0, pose.roll, pose.pitch, pose.yaw, pose.height
            )
            inside = (u >= -0.5) & (u <= 199.5) & (v >= -0.5) & (v <= 149.5)
            assert np.all(u[inside] + 0.5 >= g.x - 0.05) and np.all(
                u[inside] + 0.5 <= g.x + g.w + 0.05
            )
            assert np.all(v[inside] + 0.5 >= g.y - 0.05) and np.all(
                v[inside] + 0.5 <= g.y + g.h + 0.05
            )
    assert np.median(errs) < 4.0
    assert np.mean(moved) > 5.0  # the distortion really changes the picture


def test_horizon_and_bad_heights(scene):
    cam = Camera.from_fov(160, 120, 70.0)
    sim = SimCamera(scene, cam, **CLEAN)
    lat, lon = scene.centre
    img = sim.render(Pose(lat, lon, 20.0, pitch=1.2)).image  # tilted far back: the sky shows
    top, bottom = img[:10].reshape(-1, 3), img[-10:].reshape(-1, 3)
    assert np.all(top == (228, 214, 196))
    assert not np.any(np.all(bottom == (228, 214, 196), axis=1))
    for h in (0.0, -2.0, float("nan")):
        with pytest.raises(ValueError, match="above the ground"):
            sim.render(Pose(lat, lon, h))
