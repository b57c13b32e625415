"""Downward camera model: pixel <-> ground point on flat ground, and the frame's footprint.

Frames and conventions
----------------------
* World: local NED at the point on the ground below the vehicle; results are given as
  (east, north) metres from that point, or as (lat, lon) through a geodesic from it.
* Vehicle body: FRD (x nose, y right wing, z down). Attitude (roll, pitch, yaw) in radians,
  ZYX order, yaw clockwise from true north: the MAVLink ATTITUDE convention.
* Camera: OpenCV (x = +u right, y = +v down, z = optical axis). With the default mount the
  optical axis points straight down, image top (v = 0) towards the nose and image right
  (+u) towards the right wing. ``mount_rpy`` rotates the camera in the body frame on top
  of that (e.g. a positive mount pitch tilts the view forward); ``offset_m`` is the
  camera's position in the body frame (FRD metres) relative to the point the pose names.
* Pixels: OpenCV convention, the centre of pixel (i, j) is at u = i, v = j; the image spans
  u in [-0.5, width - 0.5]. Intrinsics K and distortion (k1, k2, p1, p2[, k3[, k4, k5, k6]])
  are OpenCV's.

A pixel whose ray is at or above the horizon misses the ground: the scalar methods return
None, the vectorised ones NaN. Ground points behind the camera give None / NaN pixels;
points in front of it but outside the image give pixel coordinates outside the image
(see ``in_image``), since the distortion model is only valid near the image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pyproj import Geod

from geo.errors import GeoError

_GEOD = Geod(ellps="WGS84")
_EPS = 1e-9
# Columns: the camera's x, y, z axes in the body frame (nadir mount, top of image = nose).
_BODY_FROM_CAM_NADIR = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
# (e, n, 1) -> (north, east, down) of a ground point in the world frame.
_GROUND_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])


def rotation_ned_from_body(roll, pitch, yaw) -> np.ndarray:
    """3x3 rotation taking body FRD vectors to NED (ZYX Euler angles, radians); arrays of
    angles give a (..., 3, 3) stack."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rows = (
        (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        (-sp, cp * sr, cp * cr),
    )
    return np.stack([np.stack(np.broadcast_arrays(*r), axis=-1) for r in rows], axis=-2)


@dataclass(frozen=True)
class Pose:
    """Where the camera's vehicle is: lat/lon degrees, height metres above the ground,
    attitude radians (yaw clockwise from true north, MAVLink ATTITUDE convention)."""

    lat: float
    lon: float
    height: float
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0


@dataclass(frozen=True, eq=False)
class Camera:
    """Pinhole camera with OpenCV distortion, mounted on a vehicle (see module docstring).

    Build with ``Camera.from_fov`` or ``Camera.from_calibration``."""

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    mount_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    _body_from_cam: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=float)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise GeoError(f"camera: K must be a finite 3x3 matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
            raise GeoError(
                "camera: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"
            )
        dist = np.array(self.dist if self.dist is not None else (), dtype=float).ravel()
        if dist.size not in (0, 4, 5, 8) or not np.all(np.isfinite(dist)):
            raise GeoError(
                "camera: distortion must have 0, 4, 5 or 8 finite coefficients "
                f"(k1, k2, p1, p2[, k3[, k4, k5, k6]]), got {dist.size}"
            )
        for name, v in (("width", self.width), ("height", self.height)):
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise GeoError(f"camera: {name} must be an integer >= 1 pixels, got {v!r}")
        mount = tuple(float(a) for a in self.mount_rpy)
        offset = tuple(float(a) for a in self.offset_m)
        if len(mount) != 3 or len(offset) != 3 or not all(map(math.isfinite, mount + offset)):
            raise GeoError("camera: mount_rpy and offset_m must be three finite numbers each")
        K.setflags(write=False)
        dist = np.pad(dist, (0, 8 - dist.size))
        dist.setflags(write=False)
        set_ = object.__setattr__
        set_(self, "K", K)
        set_(self, "dist", dist)
        set_(self, "width", int(self.width))
        set_(self, "height", int(self.height))
        set_(self, "mount_rpy", mount)
        set_(self, "offset_m", offset)
        set_(self, "_body_from_cam", rotation_ned_from_body(*mount) @ _BODY_FROM_CAM_NADIR)

    # -- constructors -----------------------------------------------------------------

    @classmethod
    def from_fov(
        cls,
        width_px: int,
        height_px: int,
        hfov_deg: float,
        *,
        mount_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0),
        offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> Camera:
        """Ideal camera: square pixels, principal point at the image centre, no distortion;
        ``hfov_deg`` is the angle between the left and right image edges."""
        if not (isinstance(hfov_deg, int | float) and 0.0 < hfov_deg < 180.0):
            raise GeoError(f"camera: hfov_deg must be in (0, 180), got {hfov_deg!r}")
        for name, v in (("width", width_px), ("height", height_px)):
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise GeoError(f"camera: {name} must be an integer >= 1 pixels, got {v!r}")
        f = 0.5 * width_px / math.tan(math.radians(hfov_deg) / 2.0)
        K = np.array([[f, 0.0, (width_px - 1) / 2.0], [0.0, f, (height_px - 1) / 2.0], [0, 0, 1]])
        return cls(K, np.zeros(0), width_px, height_px, mount_rpy, offset_m)

    @classmethod
    def from_calibration(
        cls,
        K,
        dist,
        width: int,
        height: int,
        *,
        mount_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0),
        offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> Camera:
        """Camera from OpenCV calibration output (``cv2.calibrateCamera``'s K and dist)."""
        return cls(
            np.asarray(K, float), np.asarray(dist, float), width, height, mount_rpy, offset_m
        )

    # -- intrinsics -------------------------------------------------------------------

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view between the image edges (ignoring distortion)."""
        fx, cx = self.K[0, 0], self.K[0, 2]
        return math.degrees(math.atan((cx + 0.5) / fx) + math.atan((self.width - 0.5 - cx) / fx))

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view between the image edges (ignoring distortion)."""
        fy, cy = self.K[1, 1], self.K[1, 2]
        return math.degrees(math.atan((cy + 0.5) / fy) + math.atan((self.height - 0.5 - cy) / fy))

    def gsd(self, height: float) -> float:
        """Ground sample distance (metres per pixel) at the image centre, nadir, ``height``."""
        return height / self.K[0, 0]

    def in_image(self, u, v):
        """True where (u, v) lies inside the image (arrays or floats)."""
        u, v = np.asarray(u, float), np.asarray(v, float)
        ok = (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5) & (v <= self.height - 0.5)
        return bool(ok) if ok.ndim == 0 else ok

    def distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised undistorted image coordinates -> distorted (OpenCV model)."""
        k1, k2, p1, p2, k3, k4, k5, k6 = self.dist
        r2 = x * x + y * y
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return xd, yd

    def undistort(self, xd: np.ndarray, yd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of ``distort`` by fixed-point iteration (as cv2.undistortPoints does)."""
        if not self.dist.any():
            return xd, yd
        k1, k2, p1, p2, k3, k4, k5, k6 = self.dist
        x, y = xd.copy(), yd.copy()
        for _ in range(100):
            r2 = x * x + y * y
            icdist = (1 + r2 * (k4 + r2 * (k5 + r2 * k6))) / (1 + r2 * (k1 + r2 * (k2 + r2 * k3)))
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            xn, yn = (xd - dx) * icdist, (yd - dy) * icdist
            moving = np.any(np.abs(xn - x) + np.abs(yn - y) > 1e-14)  # NaN compares False
            x, y = xn, yn
            if not moving:
                break
        return x, y

    # -- geometry ---------------------------------------------------------------------

    def _rotation_and_centre(self, roll, pitch, yaw, height) -> tuple[np.ndarray, np.ndarray]:
        """Camera-to-world rotation and the camera centre in world NED (ground at d = 0)."""
        R_nb = rotation_ned_from_body(roll, pitch, yaw)
        c = R_nb @ np.asarray(self.offset_m)
        c[..., 2] -= height
        return R_nb @ self._body_from_cam, c

    def _world_rays(self, u, v, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(north, east, down) components of the world rays through pixels (u, v)."""
        K = self.K
        yd = (np.asarray(v, dtype=float) - K[1, 2]) / K[1, 1]
        xd = (np.asarray(u, dtype=float) - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        x, y = self.undistort(xd, yd)
        return (
            R[..., 0, 0] * x + R[..., 0, 1] * y + R[..., 0, 2],
            R[..., 1, 0] * x + R[..., 1, 1] * y + R[..., 1, 2],
            R[..., 2, 0] * x + R[..., 2, 1] * y + R[..., 2, 2],
        )

    def pixels_to_offsets(self, u, v, roll, pitch, yaw, height) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised ``pixel_to_offset``: (east, north) arrays, NaN where the ray misses.
        The attitude and height may be arrays too (one pose per pixel, broadcast)."""
        R, c = self._rotation_and_centre(roll, pitch, yaw, height)
        dn, de, dd = self._world_rays(u, v, R)
        h = -c[..., 2]  # camera height above the ground
        hit = (dd > _EPS) & (h > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(hit, h / np.where(hit, dd, 1.0), np.nan)
        return c[..., 1] + t * de, c[..., 0] + t * dn

    def pixel_to_offset(
        self, u: float, v: float, roll: float, pitch: float, yaw: float, height: float
    ) -> tuple[float, float] | None:
        """Ground point seen at pixel (u, v), as (east, north) metres from the point below
        the vehicle; None when the ray misses the ground (at or above the horizon)."""
        east, north = self.pixels_to_offsets(u, v, roll, pitch, yaw, height)
        e, n = float(east), float(north)
        return None if math.isnan(e) else (e, n)

    def offsets_to_pixels(
        self, east, north, roll, pitch, yaw, height
    ) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised ``offset_to_pixel``: (u, v) arrays, NaN behind the camera."""
        east = np.asarray(east, dtype=float)
        north = np.asarray(north, dtype=float)
        R, c = self._rotation_and_centre(roll, pitch, yaw, height)
        wn, we, wd = north - c[0], east - c[1], -c[2]
        xc = R[0, 0] * wn + R[1, 0] * we + R[2, 0] * wd
        yc = R[0, 1] * wn + R[1, 1] * we + R[2, 1] * wd
        zc = R[0, 2] * wn + R[1, 2] * we + R[2, 2] * wd
        front = (zc > _EPS) & (wd > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(front, zc, np.nan)
            xd, yd = self.distort(xc / z, yc / z)
        K = self.K
        return K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]

    def offset_to_pixel(
        self, east_m: float, north_m: float, roll: float, pitch: float, yaw: float, height: float
    ) -> tuple[float, float] | None:
        """Pixel (u, v) where the ground point (east, north) metres from the point below the
        vehicle appears; None when it is behind the camera. It may be outside the image."""
        us, vs = self.offsets_to_pixels(east_m, north_m, roll, pitch, yaw, height)
        u, v = float(us), float(vs)
        return None if math.isnan(u) else (u, v)

    def ground_homography(self, roll: float, pitch: float, yaw: float, height: float) -> np.ndarray:
        """3x3 H with (u, v, 1) ~ H (east, north, 1) for ground offsets, ignoring lens
        distortion (e.g. for cv2.warpPerspective). Points behind the camera get w <= 0."""
        R, c = self._rotation_and_centre(roll, pitch, yaw, height)
        M = _GROUND_TO_NED - np.outer(c, [0.0, 0.0, 1.0])
        return self.K @ R.T @ M

    def pixels_to_ground(self, u, v, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised ``pixel_to_ground``: (lats, lons) arrays, NaN where the ray misses."""
        e, n = self.pixels_to_offsets(u, v, pose.roll, pose.pitch, pose.yaw, pose.height)
        e, n = np.atleast_1d(e), np.atleast_1d(n)
        lat = np.full(e.shape, np.nan)
        lon = np.full(e.shape, np.nan)
        ok = ~np.isnan(e)
        if ok.any():
            az = np.degrees(np.arctan2(e[ok], n[ok]))
            lo, la, _ = _GEOD.fwd(
                np.full(az.shape, pose.lon), np.full(az.shape, pose.lat), az, np.hypot(e[ok], n[ok])
            )
            lat[ok], lon[ok] = la, lo
        shape = np.broadcast(np.asarray(u), np.asarray(v)).shape
        return lat.reshape(shape), lon.reshape(shape)

    def pixels_to_ground_at(self, u, v, poses) -> tuple[np.ndarray, np.ndarray]:
        """``pixels_to_ground`` with one pose per pixel: ``poses`` a sequence of Pose (None
        for unknown) as long as ``u`` and ``v``; (lats, lons), NaN where unknown or missed."""
        a = np.array(
            [(p.lat, p.lon, p.height, p.roll, p.pitch, p.yaw) if p is not None else (np.nan,) * 6
             for p in poses], float,
        ).reshape(-1, 6)  # fmt: skip
        e, n = self.pixels_to_offsets(u, v, a[:, 3], a[:, 4], a[:, 5], a[:, 2])
        lat = np.full(e.shape, np.nan)
        lon = np.full(e.shape, np.nan)
        ok = ~np.isnan(e)
        if ok.any():
            az = np.degrees(np.arctan2(e[ok], n[ok]))
            lo, la, _ = _GEOD.fwd(a[ok, 1], a[ok, 0], az, np.hypot(e[ok], n[ok]))
            lat[ok], lon[ok] = la, lo
        return lat, lon

    def pixel_to_ground(self, u: float, v: float, pose: Pose) -> tuple[float, float] | None:
        """(lat, lon) of the flat-ground point seen at pixel (u, v); None when the ray
        misses the ground. The offset is carried along the geodesic from below the vehicle."""
        lats, lons = self.pixels_to_ground(u, v, pose)
        lat, lon = float(lats), float(lons)
        return None if math.isnan(lat) else (lat, lon)

    def ground_to_offsets(self, lats, lons, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """(east, north) metres of (lat, lon) points from the point below the vehicle
        (geodesic distance and azimuth: the inverse of the mapping pixels_to_ground uses)."""
        lats = np.atleast_1d(np.asarray(lats, float))
        lons = np.atleast_1d(np.asarray(lons, float))
        lats, lons = np.broadcast_arrays(lats, lons)
        az, _, d = _GEOD.inv(
            np.full(lats.shape, pose.lon), np.full(lats.shape, pose.lat), lons, lats
        )
        az = np.radians(az)
        return d * np.sin(az), d * np.cos(az)

    def ground_to_pixel(self, lat: float, lon: float, pose: Pose) -> tuple[float, float] | None:
        """Pixel (u, v) where the ground point (lat, lon) appears, or None behind the camera."""
        e, n = self.ground_to_offsets(lat, lon, pose)
        return self.offset_to_pixel(
            float(e[0]), float(n[0]), pose.roll, pose.pitch, pose.yaw, pose.height
        )

    def footprint(
        self, pose: Pose, max_range_m: float | None = None, samples_per_edge: int = 1
    ) -> list[tuple[float, float]]:
        """The frame's ground footprint as (lat, lon) vertices, clockwise on the image from
        its top-left corner (at zero attitude: NW, NE, SE, SW).

        ``samples_per_edge`` > 1 adds points along each edge (a distorted image's edges are
        curved on the ground). When part of the image is at or above the horizon the
        footprint is unbounded: without ``max_range_m`` it is empty; with it, rays that miss
        the ground or land farther than ``max_range_m`` are cut at that horizontal range."""
        if samples_per_edge < 1:
            raise GeoError(f"camera: samples_per_edge must be >= 1, got {samples_per_edge}")
        w, h = self.width - 0.5, self.height - 0.5
        t = np.arange(samples_per_edge) / samples_per_edge
        u = np.concatenate(
            [-0.5 + t * self.width, np.full_like(t, w), w - t * self.width, np.full_like(t, -0.5)]
        )
        v = np.concatenate(
            [np.full_like(t, -0.5), -0.5 + t * self.height, np.full_like(t, h), h - t * self.height]
        )
        e, n = self.pixels_to_offsets(u, v, pose.roll, pose.pitch, pose.yaw, pose.height)
        miss = np.isnan(e)
        if max_range_m is None:
            if miss.any():
                return []
        else:
            if not max_range_m > 0:
                raise GeoError(f"camera: max_range_m must be > 0, got {max_range_m}")
            rng = np.hypot(e, n)
            far = miss | (rng > max_range_m)
            if far.any():
                R, _ = self._rotation_and_centre(pose.roll, pose.pitch, pose.yaw, pose.height)
                dn, de, _ = self._world_rays(u[far], v[far], R)
                norm = np.hypot(de, dn)
                keep = norm > _EPS
                idx = np.flatnonzero(far)
                e[idx[keep]] = de[keep] / norm[keep] * max_range_m
                n[idx[keep]] = dn[keep] / norm[keep] * max_range_m
                e[idx[~keep]] = np.nan
        ok = ~np.isnan(e)
        if not ok.any():
            return []
        e, n = e[ok], n[ok]
        az = np.degrees(np.arctan2(e, n))
        lo, la, _ = _GEOD.fwd(
            np.full(az.shape, pose.lon), np.full(az.shape, pose.lat), az, np.hypot(e, n)
        )
        return [(float(a), float(b)) for a, b in zip(la, lo, strict=True)]
