"""Downward camera: conventions, footprints at known altitude and FOV, horizon, mounting,
OpenCV distortion, and pixel -> ground -> pixel round trips (hypothesis)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from pyproj import Geod

from geo import Camera, GeoError, Pose

GEOD = Geod(ellps="WGS84")
CAM = Camera.from_fov(640, 480, 90.0)
# a real-looking calibration (barrel distortion, off-centre principal point, slight skew-free)
K = np.array([[610.0, 0.0, 322.5], [0.0, 605.0, 236.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.21, 0.05, 0.0012, -0.0008, -0.004])
CAL = Camera.from_calibration(K, DIST, 640, 480)
CENTRE = (319.5, 239.5)


def test_nadir_footprint_matches_fov_and_height() -> None:
    h = 50.0
    half_w = h * math.tan(math.radians(45.0))
    half_h = h * 240.0 / CAM.K[0, 0]
    corners = [(-0.5, -0.5), (639.5, -0.5), (639.5, 479.5), (-0.5, 479.5)]
    expected = [
        (-half_w, half_h),
        (half_w, half_h),
        (half_w, -half_h),
        (-half_w, -half_h),
    ]  # NW NE SE SW
    for (u, v), (e, n) in zip(corners, expected, strict=True):
        assert CAM.pixel_to_offset(u, v, 0.0, 0.0, 0.0, h) == pytest.approx((e, n), abs=1e-9)
    assert CAM.pixel_to_offset(*CENTRE, 0.0, 0.0, 0.0, h) == pytest.approx((0.0, 0.0), abs=1e-12)
    assert CAM.hfov_deg == pytest.approx(90.0)
    assert CAM.vfov_deg == pytest.approx(2 * math.degrees(math.atan(0.75)))
    assert CAM.gsd(h) == pytest.approx(2 * half_w / 640)

    pose = Pose(42.6294, 13.2893, h)
    fp = CAM.footprint(pose)
    assert len(fp) == 4
    for (lat, lon), (e, n) in zip(fp, expected, strict=True):
        az, _, d = GEOD.inv(pose.lon, pose.lat, lon, lat)
        assert d == pytest.approx(math.hypot(e, n), rel=1e-9)
        assert az == pytest.approx(math.degrees(math.atan2(e, n)), abs=1e-6)
    # footprint width on the ground, independently from the geodesic between corners
    _, _, top = GEOD.inv(fp[0][1], fp[0][0], fp[1][1], fp[1][0])
    assert top == pytest.approx(2 * h * math.tan(math.radians(45.0)), rel=1e-6)


def test_attitude_conventions() -> None:
    h = 40.0
    # image top towards the nose: with yaw 0 the top edge centre is north, yaw 90 east
    top = (319.5, 0.0)
    e, n = CAM.pixel_to_offset(*top, 0.0, 0.0, 0.0, h)
    assert n > 25 and abs(e) < 1e-9
    e, n = CAM.pixel_to_offset(*top, 0.0, 0.0, math.pi / 2, h)
    assert e > 25 and abs(n) < 1e-9
    # +u towards the right wing: east at yaw 0
    e, n = CAM.pixel_to_offset(639.0, 239.5, 0.0, 0.0, 0.0, h)
    assert e > 25 and abs(n) < 1e-9
    # nose up (pitch > 0) makes a belly camera look forward; right wing down, to the left
    assert CAM.pixel_to_offset(*CENTRE, 0.0, 0.2, 0.0, h) == pytest.approx((0.0, h * math.tan(0.2)))
    assert CAM.pixel_to_offset(*CENTRE, 0.2, 0.0, 0.0, h) == pytest.approx(
        (-h * math.tan(0.2), 0.0)
    )
    # yaw is clockwise from north: yaw 90 + pitch up looks east
    assert CAM.pixel_to_offset(*CENTRE, 0.0, 0.2, math.pi / 2, h) == pytest.approx(
        (h * math.tan(0.2), 0.0)
    )


def test_rays_at_or_above_the_horizon_miss() -> None:
    h = 30.0
    pose = Pose(-33.0, 151.0, h, 0.0, math.radians(80.0), 0.0)  # steep nose-up: horizon in view
    assert CAM.pixel_to_offset(319.5, 0.0, pose.roll, pose.pitch, pose.yaw, h) is None
    assert CAM.pixel_to_ground(319.5, 0.0, pose) is None
    assert CAM.pixel_to_offset(319.5, 479.0, pose.roll, pose.pitch, pose.yaw, h) is not None
    e, _ = CAM.pixels_to_offsets(
        np.array([319.5, 319.5]), np.array([0.0, 479.0]), 0, pose.pitch, 0, h
    )
    assert np.isnan(e[0]) and np.isfinite(e[1])
    assert CAM.footprint(pose) == []  # unbounded without a range limit
    fp = CAM.footprint(pose, max_range_m=500.0, samples_per_edge=8)
    assert len(fp) == 32
    d = [GEOD.inv(pose.lon, pose.lat, lon, lat)[2] for lat, lon in fp]
    assert max(d) == pytest.approx(500.0, rel=1e-6) and min(d) < 500.0
    # exactly horizontal optical axis: the centre ray misses
    assert CAM.pixel_to_offset(*CENTRE, 0.0, math.pi / 2, 0.0, h) is None
    # no height above the ground: nothing is seen
    assert CAM.pixel_to_offset(*CENTRE, 0.0, 0.0, 0.0, 0.0) is None


def test_ground_behind_the_camera_has_no_pixel() -> None:
    # looking 60 degrees forward, a point 100 m behind is behind the image plane
    assert CAM.offset_to_pixel(0.0, -100.0, 0.0, math.radians(60.0), 0.0, 20.0) is None
    # a point in front but outside the image still projects, outside the image
    uv = CAM.offset_to_pixel(500.0, 0.0, 0.0, 0.0, 0.0, 20.0)
    assert uv is not None and not CAM.in_image(*uv)
    assert CAM.in_image(*CENTRE)


def test_mounting_orientation_and_offset() -> None:
    h = 25.0
    fwd45 = Camera.from_fov(640, 480, 90.0, mount_rpy=(0.0, math.radians(45.0), 0.0))
    assert fwd45.pixel_to_offset(*CENTRE, 0.0, 0.0, 0.0, h) == pytest.approx((0.0, h))
    # a forward-looking camera (mount pitch 90) sees the horizon at its centre
    fwd = Camera.from_fov(640, 480, 90.0, mount_rpy=(0.0, math.pi / 2, 0.0))
    assert fwd.pixel_to_offset(*CENTRE, 0.0, 0.0, 0.0, h) is None
    assert fwd.pixel_to_offset(319.5, 479.0, 0.0, 0.0, 0.0, h) is not None
    # lever arm: 1 m forward, 0.5 m right, 0.2 m below the pose point
    arm = Camera.from_fov(640, 480, 90.0, offset_m=(1.0, 0.5, 0.2))
    assert arm.pixel_to_offset(*CENTRE, 0.0, 0.0, 0.0, h) == pytest.approx((0.5, 1.0))
    assert arm.pixel_to_offset(*CENTRE, 0.0, 0.0, math.pi, h) == pytest.approx((-0.5, -1.0))
    # the lower camera sees a smaller footprint: height 24.8 above the ground
    e, _ = arm.pixel_to_offset(639.5, 239.5, 0.0, 0.0, 0.0, h)
    assert e - 0.5 == pytest.approx((h - 0.2) * math.tan(math.radians(45.0)))


def test_distortion_matches_opencv() -> None:
    rng = np.random.default_rng(0)
    pts = np.column_stack(
        [rng.uniform(-8, 8, 200), rng.uniform(-6, 6, 200), rng.uniform(15, 30, 200)]
    )
    uv_cv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, DIST)
    xd, yd = CAL.distort(pts[:, 0] / pts[:, 2], pts[:, 1] / pts[:, 2])
    u = K[0, 0] * xd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    assert np.allclose(np.column_stack([u, v]), uv_cv.reshape(-1, 2), atol=1e-6)
    # undistortion agrees with OpenCV's iterative solver run to convergence
    pix = np.column_stack([rng.uniform(0, 639, 200), rng.uniform(0, 479, 200)])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    und = cv2.undistortPoints(pix.reshape(-1, 1, 2), K, DIST, criteria=crit).reshape(-1, 2)
    x, y = CAL.undistort((pix[:, 0] - K[0, 2]) / K[0, 0], (pix[:, 1] - K[1, 2]) / K[1, 1])
    assert np.allclose(np.column_stack([x, y]), und, atol=1e-9)


def test_ground_homography_agrees_with_the_pinhole_model() -> None:
    roll, pitch, yaw, h = 0.1, -0.15, 2.0, 60.0
    H = CAM.ground_homography(roll, pitch, yaw, h)
    rng = np.random.default_rng(1)
    e, n = rng.uniform(-40, 40, (2, 50))
    q = H @ np.vstack([e, n, np.ones_like(e)])
    u, v = CAM.offsets_to_pixels(e, n, roll, pitch, yaw, h)
    assert np.allclose(q[0] / q[2], u) and np.allclose(q[1] / q[2], v)


def test_vectorised_forms_match_scalars() -> None:
    pose = Pose(51.5, -0.12, 45.0, 0.05, -0.08, 1.2)
    u = np.array([0.0, 100.0, 320.0, 639.0])
    v = np.array([0.0, 400.0, 240.0, 479.0])
    lats, lons = CAL.pixels_to_ground(u, v, pose)
    for k in range(4):
        assert CAL.pixel_to_ground(u[k], v[k], pose) == pytest.approx((lats[k], lons[k]))


def test_bad_camera_parameters_are_refused() -> None:
    with pytest.raises(GeoError, match="hfov"):
        Camera.from_fov(640, 480, 180.0)
    with pytest.raises(GeoError, match="width"):
        Camera.from_fov(0, 480, 60.0)
    with pytest.raises(GeoError, match="height"):
        Camera.from_fov(640, "480", 60.0)
    with pytest.raises(GeoError, match="3x3"):
        Camera.from_calibration(np.eye(2), [], 640, 480)
    with pytest.raises(GeoError, match="fx, fy > 0"):
        Camera.from_calibration(np.diag([-1.0, 1.0, 1.0]), [], 640, 480)
    with pytest.raises(GeoError, match="distortion"):
        Camera.from_calibration(K, [0.1, 0.2, 0.3], 640, 480)
    with pytest.raises(GeoError, match="samples_per_edge"):
        CAM.footprint(Pose(0.0, 0.0, 10.0), samples_per_edge=0)


# -- properties --------------------------------------------------------------------------

attitude = st.tuples(
    st.floats(-0.6, 0.6),
    st.floats(-0.6, 0.6),
    st.floats(-math.pi, math.pi),
    st.floats(2.0, 300.0),
)


@settings(max_examples=300, deadline=None)
@given(
    att=attitude,
    fu=st.floats(0.0, 1.0),
    fv=st.floats(0.0, 1.0),
    calibrated=st.booleans(),
    lat=st.floats(-80.0, 80.0),
    lon=st.floats(-180.0, 179.999),
)
def test_property_pixel_ground_pixel_round_trip(att, fu, fv, calibrated, lat, lon) -> None:
    cam = CAL if calibrated else CAM
    roll, pitch, yaw, h = att
    pose = Pose(lat, lon, h, roll, pitch, yaw)
    u, v = -0.5 + fu * cam.width, -0.5 + fv * cam.height
    ground = cam.pixel_to_ground(u, v, pose)
    if ground is None:  # ray at or above the horizon: it really points upwards
        R = cam._rotation_and_centre(roll, pitch, yaw, h)[0]
        _, _, dd = cam._world_rays(u, v, R)
        assert dd <= 1e-9
        return
    back = cam.ground_to_pixel(*ground, pose)
    assert back is not None
    assert back == pytest.approx((u, v), abs=1e-3)


@settings(max_examples=200, deadline=None)
@given(att=attitude, e=st.floats(-30.0, 30.0), n=st.floats(-30.0, 30.0))
def test_property_offset_pixel_offset_round_trip(att, e, n) -> None:
    roll, pitch, yaw, h = att
    uv = CAM.offset_to_pixel(e, n, roll, pitch, yaw, h)
    assume(uv is not None)  # behind the camera: see test_ground_behind_the_camera_has_no_pixel
    back = CAM.pixel_to_offset(*uv, roll, pitch, yaw, h)
    assert back == pytest.approx((e, n), abs=1e-6 * max(1.0, h))
