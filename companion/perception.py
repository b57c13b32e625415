"""Perception runtime: camera -> detector + DAN tracker -> geolocated interest points.

```python
p = Perception("http://127.0.0.1:8080/stream.mjpg", camera, grid, pose_at)
async for ip in p.points():      # InterestPoint(lat, lon, cell, confidence, track_id, stamp)
    ...
p.stats                           # frames, dropped, fps, camera_errors, ...
```

* A reader thread owns the OpenCV ``VideoCapture`` (device index, file, RTSP, HTTP MJPEG)
  and keeps only the latest frame: a frame the worker has not taken when the next one
  arrives is dropped (counted), so nothing queues. Open/read failures and stalls (no
  frame for ``stall_s``) are logged, counted and retried with exponential backoff. A
  video file is read at its nominal frame rate like a camera and ends the stream at EOF.
* Inference runs in a worker thread (``asyncio.to_thread``): the event loop never waits
  on the network.
* Each frame is detected at the model's scale: its metres per pixel (``frame_mpp``: the
  camera model at the pose's height; without a pose, the last known) resample it to the
  model's ``mpp`` and large frames are tiled (``models.tiling.detect``, as ``eval
  detector`` does); boxes come back in the frame's pixels, at most ``max_detections``.
  A frame no coarser than the model's scale when squashed whole (``Pipeline.fits_whole``,
  ``SCALE_BAND``) is detected whole, as the network was trained.
* The weights (``pipeline_for(cfg)``: drone.toml's ``[perception]``) are loaded and
  checked when the service starts, before takeoff; bad or mismatched ones are one
  ConfigError line.
* A confirmed track whose voted class is ``damaged``, that has ``emit_hits`` hits and
  whose box does not touch the frame edge is geolocated with ``camera.pixel_to_ground`` at
  the pose ``pose_at(stamp - delay)``: frame stamps are ``time.monotonic()`` when the frame
  arrived (the clock of the autopilot telemetry), and ``delay`` is the camera's latency,
  exposure to arrival (``[camera] delay_s``). Its position is the mean of its per-frame
  estimates (the last ``TRACK_SAMPLES``). It is emitted once it is settled
  (``settle_samples`` sightings) or has gone out of view before that, and again (same
  ``track_id``) when the number of estimates behind it has quadrupled. While the delay
  is being estimated and has not been yet, a first emission waits up to ``HOLD_S``.
* The delay is refined online (``estimate_delay``, :class:`DelayEstimator`): buildings do
  not move, so the delay is the one at which each building's per-frame geolocations agree;
  a wrong one smears them along every change of the drone's velocity. A camera's latency
  is rarely known (an MJPEG or RTSP stream through OpenCV carries no exposure time), and
  at 5 m/s every 0.2 s of it misplaces a building by a metre.

:class:`Pipeline` is the frame -> tracks step alone (used by evaluation and benchmarks).
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

#: Per track, the newest per-frame geolocations its position is the mean of.
TRACK_SAMPLES = 64
#: Damaged tracks remembered (their sightings); beyond, the longest unseen are forgotten.
TRACKS_KEPT = 2048
#: With the delay estimated online, the longest a first emission waits for the estimate (s).
HOLD_S = 10.0
#: The camera delay the online estimate may reach, seconds (exposure to arrival).
MAX_DELAY_S = 2.0

#: A frame whose whole-frame squash is at most this factor coarser than the model's metres per
#: pixel is detected whole (the shipped detector learnt the harness camera's frames so, at every
#: height up to 56 m); resampling those too cost the simulation false cells and CPU.
SCALE_BAND = 1.4


@dataclass(frozen=True)
class InterestPoint:
    """A confirmed damaged building. ``cell`` is (row, col) on the coverage grid, row 0 at
    the grid origin, or None outside it; ``stamp`` is the monotonic time of the frame."""

    lat: float
    lon: float
    cell: tuple[int, int] | None
    confidence: float
    track_id: int
    stamp: float


class Pipeline:
    """Detector + DAN features + tracker on one frame at a time.

    ``detector_path`` / ``dan_path``: weights (None: the shipped ones); the DAN must have
    been trained on this detector's backbone. ``threshold``: in (0, 1) (None: the one stored
    with the detector). Bad or mismatched weights: one ModelError line, here, not at the
    first frame. ``max_detections``: per frame (``models.detector.MAX_DETECTIONS``).
    ``tracker``: "dan" (default) or "sort" (the baseline, same detections). ``threads``:
    torch intra-op threads (process-wide); 1 by default: one camera frame is too small
    a job to split, and on a busy CPU a second thread costs far more than it gains
    (docs/BENCHMARKS.md, Perception). None leaves torch's setting alone."""

    def __init__(
        self,
        detector_path: str | Path | None = None,
        dan_path: str | Path | None = None,
        tracker: str = "dan",
        threshold: float | None = None,
        threads: int | None = 1,
        max_detections: int | None = None,
        **tracker_kw,
    ) -> None:
        import torch

        from models.dan import check_dan_detector, load_dan
        from models.detector import (
            MAX_DETECTIONS,
            WEIGHTS_DIR,
            check_threshold,
            load_detector,
            model_mpp,
        )
        from models.errors import ModelError

        if threads:
            torch.set_num_threads(threads)
        detector_path = Path(detector_path) if detector_path else WEIGHTS_DIR / "detector.pt"
        dan_path = Path(dan_path) if dan_path else WEIGHTS_DIR / "dan.pt"
        self.detector, self.detector_meta = load_detector(detector_path)
        self.dan, self.dan_meta = load_dan(dan_path)
        check_dan_detector(self.dan_meta, dan_path, self.detector, detector_path)
        self.input_size = tuple(self.detector_meta["input_size"])
        self.mpp = model_mpp(self.detector_meta)  # the scale the network works at
        if threshold is None and "threshold" not in self.detector_meta:
            raise ModelError(f"{detector_path}: stores no threshold: give one")
        self.threshold = check_threshold(
            threshold if threshold is not None else self.detector_meta["threshold"]
        )
        self.max_detections = MAX_DETECTIONS if max_detections is None else max_detections
        if not (isinstance(self.max_detections, int) and self.max_detections >= 1):
            raise ModelError(f"max_detections must be an integer >= 1, got {max_detections!r}")
        self.tracker = self.make_tracker(tracker, **tracker_kw)

    def make_tracker(self, kind: str = "dan", **kw):
        """A fresh tracker: "dan" (settings from the DAN metadata, overridable) or "sort"."""
        from models.sort import SortTracker
        from models.tracker import DANTracker

        if kind == "dan":
            return DANTracker(self.dan, **{**self.dan_meta.get("tracker", {}), **kw})
        if kind == "sort":
            return SortTracker(**{**self.dan_meta.get("sort", {}), **kw})
        raise ValueError(f"unknown tracker {kind!r} (dan or sort)")

    def detect(self, image: np.ndarray, mpp: float | None = None):
        """(Detections in the frame's pixels, DAN features (N, D)) of one BGR frame of any
        size at ``mpp`` metres per pixel: resampled to the model's scale and tiled
        (``models.tiling.detect``, as ``eval detector`` does). ``mpp`` None: the frame as a
        whole squashed to the model's ``input_size`` (the generated sequences' frames)."""
        import torch

        from models.tiling import detect

        if mpp is not None and self.fits_whole(image.shape[1], image.shape[0], mpp):
            mpp = None  # within the scales the model was trained on as whole frames
        dets = detect(
            self.detector,
            image,
            mpp,
            self.detector_meta,
            self.threshold,
            self.max_detections,
            features=True,
        )
        with torch.inference_mode():
            feats = self.dan.embed(torch.from_numpy(dets.features))
        return dets, feats

    def fits_whole(self, width: int, height: int, mpp: float) -> bool:
        """Whether a ``width`` x ``height`` frame at ``mpp`` is detected as a whole, squashed
        to ``input_size`` (the path the network was trained on with the generated camera's
        frames at every flight height): same aspect ratio, and the squashed frame no coarser
        than ``SCALE_BAND`` times the model's scale. A frame that covers less ground than the
        model's input (low, climbing) stays whole: resampled it would shrink below one input
        and only add false boxes. Coarser or other frames are resampled and tiled."""
        w_in, h_in = self.input_size
        if abs(width * h_in - height * w_in) > 0.02 * height * w_in:
            return False
        return mpp * width / w_in / self.mpp <= SCALE_BAND

    def step(self, image: np.ndarray, mpp: float | None = None):
        """Detect and track one frame (``detect``); returns the confirmed tracks matched in it."""
        dets, feats = self.detect(image, mpp)
        return self.tracker.update(dets, feats)


def frame_mpp(camera, pose, width: int) -> float | None:
    """Metres per pixel of a frame ``width`` pixels wide taken by ``camera`` (geo.Camera) at
    ``pose`` (geo.Pose): the nadir ground sample distance at the image centre at the pose's
    height (``Camera.gsd``), scaled when the stream is not at the calibration's width. None
    when the pose is unknown or not above the ground."""
    if pose is None or not (math.isfinite(pose.height) and pose.height > 0):
        return None
    return camera.gsd(pose.height) * camera.width / width


def pipeline_for(cfg) -> Pipeline:
    """The Pipeline a drone's config (companion.config.ServiceConfig) names in
    ``[perception]``, loaded and checked: bad or mismatched weights are one ConfigError
    ``perception: ...`` (exit status 2), raised before takeoff."""
    from companion.errors import ConfigError
    from models.errors import ModelError

    p = cfg.perception
    try:
        return Pipeline(p.detector, p.dan, threshold=p.threshold, max_detections=p.max_detections)
    except ModelError as exc:
        raise ConfigError(f"perception: {exc}") from None


def perception_needed(cfg, mission=None) -> bool:
    """Whether a drone with config ``cfg`` (and ``mission``, when known) loads perception
    weights at start-up: it has a camera (``camera.source``, or a video for it in the
    mission) or its config names weights or settings in ``[perception]``."""
    from companion.config import PerceptionSection

    if cfg.camera.source or cfg.perception != PerceptionSection():
        return True
    if mission is None or cfg.drone.id not in mission.drone_ids:
        return False
    return bool(mission.drone(cfg.drone.id).video)


@dataclass
class PerceptionStats:
    """Counters of the runtime. ``fps``: processed frames per second (moving average)."""

    frames: int = 0  # frames read from the camera
    processed: int = 0  # frames run through detection + tracking
    dropped: int = 0  # frames replaced before the worker took them
    camera_errors: int = 0  # failed opens, failed reads and stalls
    reconnects: int = 0
    no_pose: int = 0  # geolocations skipped: pose_at returned None
    points: int = 0  # interest points emitted (updates included)
    fps: float = 0.0
    delay_s: float = 0.0  # camera delay in use (estimated online when enabled)


def _open(source: str | int, timeout_ms: int):
    import cv2

    params = [
        cv2.CAP_PROP_OPEN_TIMEOUT_MSEC,
        timeout_ms,
        cv2.CAP_PROP_READ_TIMEOUT_MSEC,
        timeout_ms,
    ]
    cap = cv2.VideoCapture(source, cv2.CAP_ANY, params)
    return cap if cap.isOpened() else None


class FrameReader(threading.Thread):
    """Reader thread keeping only the latest (frame, stamp). See the module docstring."""

    def __init__(
        self,
        source: str,
        stats: PerceptionStats,
        stall_s: float = 5.0,
        backoff_s: tuple[float, float] = (0.5, 8.0),
    ) -> None:
        super().__init__(name=f"camera-{source}", daemon=True)
        self.source: str | int = int(source) if str(source).isdigit() else source
        self.is_file = isinstance(self.source, str) and Path(self.source).is_file()
        self.stats = stats
        self.stall_s = stall_s
        self.backoff_s = backoff_s
        self._cond = threading.Condition()
        self._latest: tuple[np.ndarray, float] | None = None
        self._halt = threading.Event()
        self.ended = False

    def stop(self) -> None:
        self._halt.set()
        with self._cond:
            self._cond.notify_all()

    def take(self, timeout: float) -> tuple[np.ndarray, float] | None:
        """The latest frame (and forget it), waiting up to ``timeout``; None if none came."""
        with self._cond:
            self._cond.wait_for(
                lambda: self._latest is not None or self.ended or self._halt.is_set(), timeout
            )
            item, self._latest = self._latest, None
            return item

    def _put(self, frame: np.ndarray) -> None:
        with self._cond:
            if self._latest is not None:
                self.stats.dropped += 1
            self._latest = (frame, time.monotonic())
            self.stats.frames += 1
            self._cond.notify_all()

    def _error(self, what: str, delay: float) -> float:
        self.stats.camera_errors += 1
        log.warning("camera error", extra={"source": self.source, "error": what, "retry_s": delay})
        self._halt.wait(delay)
        return min(delay * 2, self.backoff_s[1])

    def run(self) -> None:
        delay = self.backoff_s[0]
        timeout_ms = int(self.stall_s * 1000)
        while not self._halt.is_set():
            cap = _open(self.source, timeout_ms)
            if cap is None:
                delay = self._error("open failed", delay)
                continue
            if self.stats.camera_errors:
                self.stats.reconnects += 1
            period = 1.0 / cap.get(5) if self.is_file and cap.get(5) > 0 else 0.0  # CAP_PROP_FPS
            next_t = time.monotonic()
            last_ok = time.monotonic()
            try:
                while not self._halt.is_set():
                    ok, frame = cap.read()
                    if ok and frame is not None:
                        delay = self.backoff_s[0]
                        last_ok = time.monotonic()
                        self._put(frame)
                        if period:
                            next_t += period
                            self._halt.wait(max(0.0, next_t - time.monotonic()))
                        continue
                    if self.is_file:
                        self.ended = True
                        with self._cond:
                            self._cond.notify_all()
                        return
                    if time.monotonic() - last_ok >= self.stall_s or not cap.isOpened():
                        break
                    self._halt.wait(0.01)
                if not self._halt.is_set():
                    delay = self._error("stalled or closed", delay)
            finally:
                cap.release()


@dataclass
class _Geo:
    """One track's per-frame sightings: (frame stamp, u, v in camera-model pixels)."""

    samples: deque = field(default_factory=lambda: deque(maxlen=TRACK_SAMPLES))
    seen: int = 0  # sightings in all
    emitted_at: int = 0  # ``seen`` at the last emission
    last: float = 0.0  # stamp of the last sighting
    confidence: float = 0.0  # the track's at the last sighting
    ready: float | None = None  # stamp of the first sighting with ``emit_hits`` hits


class DelayEstimator:
    """The camera's delay (exposure -> frame arrival), estimated from static buildings.

    Every sighting of a tracked building (any class) is kept (the newest ``window``). A
    building is one ground point, so at the true delay its sightings' geolocations agree;
    at a wrong one each is off by the drone's velocity times the error. ``update()`` takes
    Gauss-Newton steps on the spread of each building's geolocations about their mean, the
    derivative with respect to the delay by finite difference: where the velocity did not
    change while a building was in view the delay is not observable (every sighting moves
    alike) and such tracks do not move the estimate; ``excitation`` (m^2/s^2) measures how
    much change there was, and below ``min_excitation`` the estimate stays as it is.
    Geolocations that stay far apart at any delay (a track that switched buildings) are
    left out. Ground points are compared in a local east/north frame (equirectangular about
    the first pose: only differences of a few metres matter here)."""

    EPS_S = 0.05  # finite-difference step of the derivative
    OUTLIER_M = 15.0  # a track whose sightings spread more than this is left out

    def __init__(
        self,
        camera,
        pose_at: Callable[[float], object | None],
        delay_s: float = 0.0,
        window: int = 400,
        min_excitation: float = 20.0,
    ) -> None:
        self.camera = camera
        self.pose_at = pose_at
        self.delay_s = float(delay_s)
        self.min_excitation = min_excitation
        self.excitation = 0.0
        self.calibrated = False  # an update has had enough excitation
        self._sightings: deque[tuple[int, float, float, float]] = deque(maxlen=window)
        self._ref: tuple[float, float] | None = None

    def add(self, track_id: int, stamp: float, u: float, v: float) -> None:
        self._sightings.append((track_id, stamp, u, v))

    def _grounds(self, stamps: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(N, 2) east/north metres of the sightings' ground points at the poses of
        ``stamps``; NaN where the pose is unknown or the ray misses the ground."""
        frames, which = np.unique(stamps, return_inverse=True)  # a frame's sightings share it
        poses = [self.pose_at(float(t)) for t in frames]
        lat, lon = self.camera.pixels_to_ground_at(u, v, [poses[i] for i in which])
        if self._ref is None:
            ok = np.isfinite(lat)
            if not ok.any():
                return np.full((len(stamps), 2), np.nan)
            self._ref = (float(lat[ok][0]), math.cos(math.radians(float(lat[ok][0]))))
        m = 6_371_000.0 * math.pi / 180.0
        return np.stack([lon * self._ref[1] * m, (lat - self._ref[0]) * m], 1)

    def update(self, steps: int = 3) -> bool:
        """Re-estimate from the sightings kept; True when the delay changed."""
        if len(self._sightings) < 3:
            return False
        tid, stamp, u, v = (np.array(c) for c in zip(*self._sightings, strict=True))
        track = np.unique(tid, return_inverse=True)[1].ravel()
        old = delay = self.delay_s
        for _ in range(steps):
            g = self._grounds(stamp - delay, u, v)
            d = (self._grounds(stamp - delay - self.EPS_S, u, v) - g) / self.EPS_S
            ok = np.isfinite(g).all(1) & np.isfinite(d).all(1)
            k = track[ok]
            r, j = g[ok] - _group_mean(k, g[ok])[k], d[ok] - _group_mean(k, d[ok])[k]
            n = np.bincount(k)
            rms = np.sqrt(np.bincount(k, (r * r).sum(1)) / np.maximum(n, 1))
            use = ((n >= 3) & (rms <= self.OUTLIER_M))[k]
            num = float((r[use] * j[use]).sum())
            den = float((j[use] * j[use]).sum())
            self.excitation = den
            if den < self.min_excitation:
                break
            self.calibrated = True
            delay = min(max(delay - num / den, 0.0), MAX_DELAY_S)
        self.delay_s = delay
        return abs(delay - old) > 1e-3


class Perception:
    """Camera -> interest points. See the module docstring.

    ``source``: device index ("0"), file path, RTSP or HTTP(S) URL. ``camera``: geo.Camera;
    ``grid``: geo.CoverageGrid; ``pose_at(stamp)``: geo.Pose of the camera at a
    ``time.monotonic()`` stamp, or None when unknown."""

    def __init__(
        self,
        source: str,
        camera,
        grid,
        pose_at: Callable[[float], object | None],
        pipeline: Pipeline | None = None,
        emit_hits: int = 3,
        settle_samples: int = 6,
        stall_s: float = 5.0,
        backoff_s: tuple[float, float] = (0.5, 8.0),
        delay_s: float = 0.0,
        estimate_delay: bool = False,
        estimate_every: int = 6,
    ) -> None:
        self.source = str(source)
        self.camera = camera
        self.grid = grid
        self.pose_at = pose_at
        self.pipeline = pipeline
        self.emit_hits = emit_hits
        self.settle_samples = settle_samples
        self.stats = PerceptionStats()
        self._stall_s = stall_s
        self._backoff_s = backoff_s
        self._geo: dict[int, _Geo] = {}
        self._mpp: float | None = None  # metres per pixel of the last frame with a pose
        self.delay = DelayEstimator(camera, pose_at, delay_s) if estimate_delay else None
        self.delay_s = float(delay_s)
        self.stats.delay_s = self.delay_s
        self._estimate_every = estimate_every
        self._frames_geolocated = 0

    async def points(self) -> AsyncIterator[InterestPoint]:
        """Interest points as they are found; ends only when a file source ends."""
        if self.pipeline is None:
            self.pipeline = await asyncio.to_thread(Pipeline)
        reader = FrameReader(self.source, self.stats, self._stall_s, self._backoff_s)
        reader.start()
        t_last = time.monotonic()
        try:
            while True:
                result = await asyncio.to_thread(self._work, reader)
                if result is None:
                    if reader.ended:  # the file's end: what is in view now is out of view
                        for ip in self.geolocate([], 1, 1, math.inf):
                            self.stats.points += 1
                            yield ip
                        return
                    continue
                now = time.monotonic()
                dt, t_last = now - t_last, now
                inst = 1.0 / max(dt, 1e-6)
                self.stats.fps = inst if not self.stats.fps else 0.9 * self.stats.fps + 0.1 * inst
                for ip in result:
                    self.stats.points += 1
                    yield ip
        finally:
            reader.stop()
            await asyncio.to_thread(reader.join, 5.0)

    def _work(self, reader: FrameReader) -> list[InterestPoint] | None:
        item = reader.take(timeout=0.5)
        if item is None:
            return None
        frame, stamp = item
        mpp = frame_mpp(self.camera, self.pose_at(stamp - self.delay_s), frame.shape[1])
        self._mpp = mpp = self._mpp if mpp is None else mpp  # no pose: the last known scale
        tracks = self.pipeline.step(frame, mpp)
        self.stats.processed += 1
        return self.geolocate(tracks, frame.shape[1], frame.shape[0], stamp)

    def positions(self) -> dict[int, tuple[float, float]]:
        """Track id -> the (lat, lon) estimate of every track geolocated so far (every
        damaged track with ``emit_hits`` hits, emitted yet or not)."""
        out = {}
        for tid, g in self._geo.items():
            at = self._position(g) if g.ready is not None else None
            if at is not None:
                out[tid] = at
        return out

    def _position(self, g: _Geo) -> tuple[float, float] | None:
        """The mean of a track's per-frame geolocations at the current delay."""
        stamp, u, v = np.array(g.samples, float).T
        poses = [self.pose_at(t - self.delay_s) for t in stamp]
        lat, lon = self.camera.pixels_to_ground_at(u, v, poses)
        ok = np.isfinite(lat)
        return (float(lat[ok].mean()), float(lon[ok].mean())) if ok.any() else None

    def geolocate(self, tracks, width: int, height: int, stamp: float) -> list[InterestPoint]:
        """Record one frame's reported tracks (the frame was ``width`` x ``height``,
        arrived at ``stamp``); the points to emit now."""
        from models.detector import CLASSES

        damaged = CLASSES.index("damaged")
        seen = [t for t in tracks if _inside(t.box, width, height)]
        if seen and self.pose_at(stamp - self.delay_s) is None:
            self.stats.no_pose += 1
            seen = []
        sx, sy = _camera_scale(self.camera, width, height)
        for t in seen:
            u, v = t.centre
            u, v = u * sx, v * sy
            if self.delay is not None:
                self.delay.add(t.id, stamp, u, v)
            if t.cls == damaged:
                g = self._geo.setdefault(t.id, _Geo())
                g.samples.append((stamp, u, v))
                g.seen += 1
                g.last = stamp
                g.confidence = float(t.confidence)
                if g.ready is None and t.hits >= self.emit_hits:
                    g.ready = stamp
        self._frames_geolocated += 1
        if self.delay is not None and self._frames_geolocated % self._estimate_every == 0:
            self._update_delay()
        # before the delay is known a first estimate can be a cell off: wait for it a while
        hold = self.delay is not None and not self.delay.calibrated
        out = []
        for tid, g in list(self._geo.items()):
            if g.ready is None:
                continue
            if g.emitted_at:
                due = g.last == stamp and g.seen >= 4 * g.emitted_at  # an update
            else:  # settled, or out of view before it settled
                due = g.seen >= self.settle_samples or g.last < stamp
                due = due and not (hold and stamp - g.ready < HOLD_S)
            if not due:
                continue
            at = self._position(g)
            if at is None:
                continue
            g.emitted_at = g.seen
            lat, lon = at
            out.append(
                InterestPoint(
                    lat, lon, self.grid.to_cell(lat, lon), round(g.confidence, 4), tid, g.last
                )
            )
        if len(self._geo) > TRACKS_KEPT:  # forget the longest unseen
            for tid in sorted(self._geo, key=lambda k: self._geo[k].last)[: TRACKS_KEPT // 4]:
                del self._geo[tid]
        return out

    def _update_delay(self) -> None:
        assert self.delay is not None
        before = self.delay_s
        self.delay.update()
        self.delay_s = self.stats.delay_s = self.delay.delay_s
        if abs(self.delay_s - before) >= 0.05:
            log.info(
                "camera delay estimated",
                extra={
                    "delay_s": round(self.delay_s, 3),
                    "was_s": round(before, 3),
                    "excitation": round(self.delay.excitation, 1),
                },
            )


def _group_mean(k: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Per group the mean row of ``x`` ((N, 2)), groups numbered ``k`` (0..G-1)."""
    n = np.maximum(np.bincount(k), 1)[:, None]
    return np.stack([np.bincount(k, x[:, 0]), np.bincount(k, x[:, 1])], 1) / n


def same_building(grid, lat: float, lon: float, found, margin_m: float, seen=()):
    """The cell of the building a new point at (lat, lon) already is, or None.

    ``found``: cells holding points already; ``seen``: (lat, lon, cell) of points this drone
    geolocated itself. A building near a cell border is found on either side of it (two
    drones, two estimates a metre or two apart; one drone, two tracks of one building): a
    point is that building when it is within ``margin_m`` of the edge of a found neighbour
    cell, or within twice that of a point of ``seen`` (buildings do not overlap, so two
    damaged ones are rarely that close). A drone visiting either cell sees it."""
    if margin_m <= 0:
        return None
    x, y = (float(a) for a in grid.to_grid_xy(lat, lon))
    s = grid.cell_size
    r0, c0 = math.floor(y / s), math.floor(x / s)
    best = None
    for r in (r0 - 1, r0, r0 + 1):
        for c in (c0 - 1, c0, c0 + 1):
            if (r, c) == (r0, c0) or (r, c) not in found:
                continue
            dx = max(c * s - x, 0.0, x - (c + 1) * s)
            dy = max(r * s - y, 0.0, y - (r + 1) * s)
            d = math.hypot(dx, dy)
            if d <= margin_m and (best is None or d < best[0]):
                best = (d, (r, c))
    for plat, plon, cell in seen:
        px, py = (float(a) for a in grid.to_grid_xy(plat, plon))
        d = math.hypot(px - x, py - y) / 2
        if cell != (r0, c0) and d <= margin_m and (best is None or d < best[0]):
            best = (d, cell)
    return None if best is None else best[1]


def _inside(box, width: int, height: int, margin: float = 2.0) -> bool:
    """The box does not touch the frame edge (a cut box's centre is not the building's)."""
    x, y, w, h = box
    return x >= margin and y >= margin and x + w <= width - margin and y + h <= height - margin


def _camera_scale(camera, width: int, height: int) -> tuple[float, float]:
    """Frame pixels -> camera-model pixels (the stream may be scaled from the calibration)."""
    return camera.width / width, camera.height / height
