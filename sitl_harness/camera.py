"""Simulated downward camera over a generated scene, with per-frame ground truth.

``SimCamera(scene, camera).render(pose)`` returns a :class:`Frame`: what ``camera`` (a
``geo.Camera``) sees from ``pose`` (a ``geo.Pose``), plus the ground-truth box of every
building in view. The view is the ground plane seen through the camera, so it is a
homography: geo's ``Camera.ground_homography`` (ground offsets -> pixels), composed with
the scene's pixel <-> metre map, and ``cv2.warpPerspective`` resamples the orthophoto (from a pyramid level close to the frame's
ground resolution, so high altitudes do not alias). Roll, pitch, yaw and height are all
honoured through the camera model; a camera with lens distortion (``Camera.from_calibration``)
gets the ideal view bent by ``cv2.remap`` through its distortion model.

Effects, each optional: motion blur (the exposure is integrated over sub-poses moved by the
velocity and yaw rate), exposure drift and jumps with vignetting, shot + read noise, JPEG
compression (the frame keeps its JPEG bytes) and dropped frames (``image`` is None and
``gt`` is empty: a frame that never arrived has nothing to score).

Ground truth: for each building, its footprint polygon is projected with the same
homography (and the lens distortion, for calibrated cameras) and clipped to the image; ``GtBox`` is the axis-aligned box of the clipped
polygon in pixels, x right and y down from the image's top-left corner (pixel column i
spans [i, i + 1), so x = u + 0.5 for geo.Camera's OpenCV u, and a box never leaves
[0, width] x [0, height]); ``visibility`` is the fraction of the projected footprint's area
inside the image. Buildings less visible than ``min_visibility`` are left out.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from geo import Camera
from models.labels import GtBox
from sitl_harness.scene import Scene

log = logging.getLogger(__name__)

_NOISE_PAD = 64  # the noise field is this much larger than the frame: random windows
_SKY = (228, 214, 196)  # BGR, a hazy sky above the horizon (steep attitudes only)


@dataclass
class Frame:
    """One rendered frame. ``image`` is BGR uint8, or None when the frame was dropped."""

    index: int
    image: np.ndarray | None
    gt: list[GtBox]
    pose: Any = None
    stamp: float = 0.0
    jpeg: bytes | None = field(default=None, repr=False)

    @property
    def dropped(self) -> bool:
        return self.image is None


def default_camera(width: int = 640, height: int = 480, hfov_deg: float = 70.0) -> Camera:
    """The harness's default downward camera: 640 x 480, 70 degrees horizontal field of view."""
    return Camera.from_fov(width, height, hfov_deg)


def camera_size(camera: Camera) -> tuple[int, int]:
    """(width, height) in pixels of a camera model."""
    return int(camera.width), int(camera.height)


def offset_homography(
    camera: Camera, roll: float, pitch: float, yaw: float, height: float
) -> np.ndarray:
    """3x3 homography mapping ground offsets (east, north, 1) in metres to pixels (u, v, 1)
    (OpenCV pixel centres), lens distortion aside: geo's ``ground_homography``."""
    return np.asarray(camera.ground_homography(roll, pitch, yaw, height), float)


def _clip_polygon(poly: np.ndarray, w: float, h: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon (K, 2) to the rectangle [0, w] x [0, h]."""
    out = poly
    for axis, bound, keep_less in ((0, 0.0, False), (0, w, True), (1, 0.0, False), (1, h, True)):
        if len(out) == 0:
            break
        inp, res = out, []
        for i in range(len(inp)):
            a, b = inp[i - 1], inp[i]
            a_in = a[axis] <= bound if keep_less else a[axis] >= bound
            b_in = b[axis] <= bound if keep_less else b[axis] >= bound
            if b_in:
                if not a_in:
                    t = (bound - a[axis]) / (b[axis] - a[axis])
                    res.append(a + (b - a) * t)
                res.append(b)
            elif a_in:
                t = (bound - a[axis]) / (b[axis] - a[axis])
                res.append(a + (b - a) * t)
        out = np.array(res).reshape(-1, 2)
    return out


def _area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


# ------------------------------------------------------------------ the camera


class SimCamera:
    """Renders frames of ``scene`` as seen by ``camera`` (see the module docstring).

    Args:
        scene: the generated scene.
        camera: a geo.Camera.
        seed: seeds the effects (noise, exposure, drops); same calls -> same frames.
        blur, noise, exposure: switch the effects on or off.
        jpeg_quality: JPEG quality 1..100 of the emitted frames; 0 or None: no compression.
        drop_prob: probability that a frame is dropped.
        exposure_time: shutter time in seconds (drives motion blur).
        min_visibility: buildings less visible than this are left out of the ground truth.
    """

    def __init__(
        self,
        scene: Scene,
        camera: Camera,
        seed: int = 0,
        blur: bool = True,
        noise: bool = True,
        exposure: bool = True,
        jpeg_quality: int | None = 80,
        drop_prob: float = 0.02,
        exposure_time: float = 1 / 100,
        min_visibility: float = 0.5,
        max_blur_samples: int = 8,
    ):
        self.scene, self.camera = scene, camera
        self.width, self.height = camera_size(camera)
        self.blur, self.noise, self.exposure = blur, noise, exposure
        self.jpeg_quality = jpeg_quality
        self.drop_prob = drop_prob
        self.exposure_time = exposure_time
        self.min_visibility = min_visibility
        self.max_blur_samples = max_blur_samples
        self._rng = np.random.default_rng(seed)
        self._log_gain = 0.0
        self._lock = threading.Lock()
        self._noise: np.ndarray | None = None
        self._index = 0
        self._border = tuple(float(c) for c in scene.image.reshape(-1, 3)[::97].mean(axis=0))
        yy, xx = np.mgrid[0 : self.height, 0 : self.width].astype(np.float32)
        r2 = ((xx - self.width / 2) ** 2 + (yy - self.height / 2) ** 2) / (
            (self.width / 2) ** 2 + (self.height / 2) ** 2
        )
        self._vignette = cv2.merge([1.0 - 0.22 * r2] * 3)
        self._px_from_local = scene.pixel_from_local_matrix()
        self._local_from_px = np.linalg.inv(self._px_from_local)
        dist = getattr(camera, "dist", None)
        self._lens = self._lens_maps() if dist is not None and np.any(dist) else None

    def _lens_maps(self):
        """For a camera with lens distortion: where each output pixel lies in the ideal
        pinhole view (a canvas big enough for the whole distorted frame)."""
        K = np.asarray(self.camera.K, float)
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        yd = (v - K[1, 2]) / K[1, 1]
        xd = (u - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        x, y = self.camera.undistort(xd, yd)
        mu = K[0, 0] * x + K[0, 1] * y + K[0, 2]
        mv = K[1, 1] * y + K[1, 2]
        lim = 3 * max(self.width, self.height)  # a wild fisheye must not explode the canvas
        mu, mv = np.clip(mu, -lim, lim), np.clip(mv, -lim, lim)
        ox, oy = math.floor(np.nanmin(mu)) - 1, math.floor(np.nanmin(mv)) - 1
        size = (math.ceil(np.nanmax(mu)) - ox + 2, math.ceil(np.nanmax(mv)) - oy + 2)
        return (
            (mu - ox).astype(np.float32),
            (mv - oy).astype(np.float32),
            np.array([[1.0, 0, -ox], [0, 1.0, -oy], [0, 0, 1]]),
            size,
        )

    def _distort_px(self, uv: np.ndarray) -> np.ndarray:
        """Ideal pinhole pixels (N, 2) -> the camera's distorted pixels."""
        K = np.asarray(self.camera.K, float)
        y = (uv[:, 1] - K[1, 2]) / K[1, 1]
        x = (uv[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        xd, yd = self.camera.distort(x, y)
        return np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1)

    # -- geometry ----------------------------------------------------------------------

    def _pose_local(self, pose) -> tuple[float, float]:
        e, n = self.scene.to_local(pose.lat, pose.lon)
        return float(e), float(n)

    def image_from_local(
        self, east: float, north: float, roll: float, pitch: float, yaw: float, height: float
    ) -> np.ndarray:
        """3x3 homography: scene-local (east, north, 1) metres -> image (u, v, 1), camera at
        (east, north) with this attitude and height."""
        hom = offset_homography(self.camera, roll, pitch, yaw, height)
        shift = np.array([[1.0, 0, -east], [0, 1.0, -north], [0, 0, 1]])
        return hom @ shift

    def ground_truth(self, pose) -> list[GtBox]:
        """Ground-truth boxes of the buildings visible from ``pose`` (no rendering)."""
        e, n = self._pose_local(pose)
        hom = self.image_from_local(e, n, pose.roll, pose.pitch, pose.yaw, pose.height)
        return self._boxes(hom)

    def _boxes(self, hom: np.ndarray) -> list[GtBox]:
        w, h = self.width, self.height
        out: list[GtBox] = []
        for b in self.scene.buildings:
            fp = b.footprint
            if self._lens is not None:  # straight walls bend: follow each edge
                t = np.arange(8)[:, None, None] / 8
                fp = (
                    (fp[None] + (np.roll(fp, -1, axis=0) - fp)[None] * t)
                    .transpose(1, 0, 2)
                    .reshape(-1, 2)
                )
            pts = np.c_[fp, np.ones(len(fp))] @ hom.T
            if (pts[:, 2] <= 1e-9).any():
                continue
            uv = pts[:, :2] / pts[:, 2:3]
            if self._lens is not None:
                uv = self._distort_px(uv)
            uv = uv + 0.5  # OpenCV pixel centres at integers -> box edges at 0 and w
            if uv[:, 0].max() < 0 or uv[:, 1].max() < 0 or uv[:, 0].min() > w or uv[:, 1].min() > h:
                continue
            full = _area(uv)
            if full <= 0:
                continue
            clipped = _clip_polygon(uv, w, h)
            vis = min(1.0, _area(clipped) / full)
            if vis < self.min_visibility or len(clipped) < 3:
                continue
            x0, y0 = np.maximum(clipped.min(axis=0), 0.0)  # exact 0 despite rounding
            x1, y1 = np.minimum(clipped.max(axis=0), (w, h))
            if x1 - x0 < 1 or y1 - y0 < 1:
                continue
            out.append(
                GtBox(
                    b.id, b.cls, float(x0), float(y0), float(x1 - x0), float(y1 - y0), round(vis, 4)
                )
            )
        return out

    def _warp(self, hom_local: np.ndarray) -> np.ndarray:
        """Resample the orthophoto through image<-local homography; float32 BGR."""
        hom_px = hom_local @ self._local_from_px  # image <- scene pixel
        inv = np.linalg.inv(hom_px)
        c = np.array([self.width / 2, self.height / 2, 1.0])
        p0, pu, pv = (inv @ c), (inv @ (c + [1, 0, 0])), (inv @ (c + [0, 1, 0]))
        p0, pu, pv = p0[:2] / p0[2], pu[:2] / pu[2], pv[:2] / pv[2]
        a, b = pu - p0, pv - p0
        ratio = math.sqrt(abs(a[0] * b[1] - a[1] * b[0]))  # scene px per image px
        level = min(6, max(0, int(math.floor(math.log2(ratio))))) if ratio > 1 else 0
        s = 2.0**level
        up = np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1]])  # level -> level 0
        src = self.scene.level(level)
        if self._lens is None:
            img = cv2.warpPerspective(
                src,
                hom_px @ up,
                (self.width, self.height),
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=self._border,
            )
        else:  # the ideal pinhole view on a larger canvas, then bent by the lens
            map_u, map_v, shift, size = self._lens
            canvas = cv2.warpPerspective(
                src,
                shift @ hom_px @ up,
                size,
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=self._border,
            )
            img = cv2.remap(
                canvas,
                map_u,
                map_v,
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=self._border,
            )
        return img.astype(np.float32)

    # -- rendering ---------------------------------------------------------------------

    def render(
        self,
        pose,
        velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
        yaw_rate: float = 0.0,
        stamp: float | None = None,
    ) -> Frame:
        """Render the frame seen from ``pose``.

        Args:
            pose: geo.Pose (lat, lon, height above ground, roll, pitch, yaw; radians).
            velocity: (north, east, down) m/s during the exposure (motion blur).
            yaw_rate: rad/s during the exposure (motion blur).
            stamp: the frame's time in seconds (kept on the Frame; defaults to the index).
        """
        with self._lock:  # several threads (MJPEG clients) may share one camera
            return self._render(pose, velocity, yaw_rate, stamp)

    def _render(self, pose, velocity, yaw_rate: float, stamp: float | None) -> Frame:
        index = self._index
        self._index += 1
        stamp = float(index) if stamp is None else float(stamp)
        if self.drop_prob > 0 and self._rng.random() < self.drop_prob:
            return Frame(index, None, [], pose, stamp)
        if not pose.height > 0:
            raise ValueError(
                f"SimCamera: the camera must be above the ground, got height {pose.height} m"
            )
        e, n = self._pose_local(pose)
        hom = self.image_from_local(e, n, pose.roll, pose.pitch, pose.yaw, pose.height)
        gt = self._boxes(hom)
        img = self._expose(pose, e, n, velocity, yaw_rate, hom)
        sky = self._sky(pose)
        if sky is not None:
            img[sky] = _SKY
        if self.exposure:
            self._log_gain = 0.92 * self._log_gain + self._rng.normal(0, 0.03)
            if self._rng.random() < 0.03:
                self._log_gain += self._rng.choice([-1, 1]) * self._rng.uniform(0.2, 0.45)
            cv2.multiply(img, self._vignette, dst=img, scale=math.exp(self._log_gain))
        if self.noise:
            # shot + read noise, sigma ~ 1.4 + 0.02 * level (about sqrt(0.25 * level + 2));
            # the unit noise is a random window of a pre-drawn field: cheap and uncorrelated
            # enough between frames
            dy, dx = self._rng.integers(0, _NOISE_PAD, 2)
            unit = self._noise_field()[dy : dy + self.height, dx : dx + self.width]
            img += unit * (1.4 + 0.02 * img)
        np.clip(img, 0, 255, out=img)
        out = cv2.convertScaleAbs(img)  # rounds to uint8
        jpeg = None
        if self.jpeg_quality:
            q = int(np.clip(self.jpeg_quality + self._rng.integers(-5, 6), 5, 100))
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, q])
            jpeg = buf.tobytes()
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        return Frame(index, out, gt, pose, stamp, jpeg)

    def _expose(
        self, pose, e: float, n: float, velocity, yaw_rate: float, hom: np.ndarray
    ) -> np.ndarray:
        """The (motion-blurred) view: the exposure integrated over sub-poses."""
        vn, ve, vd = (float(v) for v in velocity)
        t_exp = self.exposure_time
        if self.blur and t_exp > 0:
            m_per_px = self.metres_per_px(hom)
            diag = math.hypot(self.width, self.height) / 2
            disp = (
                math.hypot(vn, ve) * t_exp / m_per_px
                + abs(yaw_rate) * t_exp * diag
                + abs(vd) * t_exp / max(pose.height, 1e-3) * diag
            )
            k = int(min(self.max_blur_samples, math.ceil(disp))) if disp > 0.7 else 1
        else:
            k = 1
        if k == 1:
            return self._warp(hom)
        acc = np.zeros((self.height, self.width, 3), np.float32)
        for t in (np.arange(k) + 0.5) / k - 0.5:
            t *= t_exp
            sub = self.image_from_local(
                e + ve * t,
                n + vn * t,
                pose.roll,
                pose.pitch,
                pose.yaw + yaw_rate * t,
                max(0.5, pose.height - vd * t),
            )
            acc += self._warp(sub)
        return acc / k

    def _sky(self, pose) -> np.ndarray | None:
        """Mask of the pixels whose rays miss the ground (steep attitudes), else None."""
        w, h = self.width - 0.5, self.height - 0.5
        att = (pose.roll, pose.pitch, pose.yaw, pose.height)
        e, _ = self.camera.pixels_to_offsets(
            np.array([-0.5, w, w, -0.5]), np.array([-0.5, -0.5, h, h]), *att
        )
        if np.all(np.isfinite(e)):
            return None  # for a pinhole the ground is convex in the image: corners suffice
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        e, n = self.camera.pixels_to_offsets(u, v, *att)
        return ~np.isfinite(e) | (np.hypot(e, n) > 1e4)

    def _noise_field(self) -> np.ndarray:
        if self._noise is None:
            shape = (self.height + _NOISE_PAD, self.width + _NOISE_PAD, 3)
            self._noise = self._rng.standard_normal(shape, dtype=np.float32)
        return self._noise

    def metres_per_px(self, hom: np.ndarray) -> float:
        """Ground metres covered by one pixel at the image centre."""
        inv = np.linalg.inv(hom)
        c = np.array([self.width / 2, self.height / 2, 1.0])
        a, b = inv @ c, inv @ (c + [1, 0, 0])
        return max(float(np.linalg.norm(a[:2] / a[2] - b[:2] / b[2])), 1e-9)
