"""Flown sequences over a generated scene, with MOT-challenge ground truth.

``generate_sequence(seed, n_frames, fps, altitude, speed, yaw_rate)`` flies a simulated
multirotor over a scene (straight legs between random waypoints, turns at a bounded yaw
rate, the nose following the course, bank in the turns, forward tilt with speed and small
attitude noise), renders each frame with :class:`~sitl_harness.camera.SimCamera` and
returns a :class:`Sequence`: frames (image + ground-truth boxes), poses and stamps.

Modes (``mode=``) set the defaults of the flight: ``"normal"``; ``"low_fps"`` (2 frames/s:
objects move far between frames); ``"fast_turn"`` (short legs, and the nose swings to a new
heading every 1-3 s at up to 2 rad/s: the view rotates fast). Any argument given explicitly overrides the mode.

Scenes (``sequence_scene``): by default the plain legacy town of ``generate_scene(seed)``;
``style=S`` (a style seed, opt-in) draws a varied town instead (a random ``SceneStyle``:
damage kinds, flood, roofs, trees, density) with a sensor look (``SensorEffects`` colour,
haze, blur), both drawn from ``(seed, S)``; the flight is the same either way.

``write_mot(seq, root)`` writes a MOT-challenge directory::

    root/<name>/seqinfo.ini         [Sequence] name, imDir, frameRate, seqLength, imWidth, imHeight, imExt
    root/<name>/img1/000001.jpg     one JPEG per delivered frame (dropped frames have none)
    root/<name>/gt/gt.txt           frame,id,bb_left,bb_top,bb_width,bb_height,conf,class,visibility
    root/<name>/poses.csv           frame,stamp,lat,lon,height,roll,pitch,yaw (radians)
    root/<name>/buildings.json      scene ground truth: id, class, footprint and centre in lat/lon

MOT conventions: frames and pixel coordinates are 1-based (bb_left = x + 1), conf is 1,
class is 1 for healthy and 2 for damaged (``MOT_CLASSES``). ``read_mot`` reads it back.
"""

from __future__ import annotations

import configparser
import csv
import json
import logging
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from geo import Pose
from sitl_harness.camera import Frame, GtBox, SimCamera, camera_size, default_camera
from sitl_harness.errors import HarnessError
from sitl_harness.scene import DAMAGE_KINDS, GENERATOR_VERSION, Scene, SceneStyle, generate_scene

log = logging.getLogger(__name__)

#: MOT class numbers of the building classes.
MOT_CLASSES: dict[str, int] = {"healthy": 1, "damaged": 2}

#: Flight defaults per mode (see the module docstring).
MODES: dict[str, dict[str, Any]] = {
    "normal": {"fps": 10.0, "yaw_rate": 0.6, "leg_m": (35.0, 90.0), "free_yaw": False},
    "low_fps": {"fps": 2.0, "yaw_rate": 0.6, "leg_m": (35.0, 90.0), "free_yaw": False},
    "fast_turn": {"fps": 10.0, "yaw_rate": 2.0, "leg_m": (8.0, 25.0), "free_yaw": True},
}

_G = 9.81


@dataclass
class Sequence:
    """A flown sequence: ``frames[i]`` was taken at ``poses[i]`` at time ``frames[i].stamp``."""

    name: str
    frames: list[Frame]
    fps: float
    width: int
    height: int
    scene: Scene | None = None
    camera: Any = None
    seed: int = 0
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def poses(self) -> list:
        return [f.pose for f in self.frames]

    @property
    def gt(self) -> list[list[GtBox]]:
        return [f.gt for f in self.frames]

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)


@dataclass
class FlightState:
    """The vehicle at one instant: scene-local position (m), attitude (rad), rates."""

    t: float
    east: float
    north: float
    height: float
    roll: float
    pitch: float
    yaw: float
    vn: float
    ve: float
    yaw_rate: float


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def fly(
    rng: np.random.Generator,
    duration: float | None,
    half_box: tuple[float, float],
    altitude: float,
    speed: float,
    yaw_rate: float,
    leg_m: tuple[float, float],
    attitude_noise: float,
    free_yaw: bool = False,
    dt: float = 0.02,
    max_bank: float = math.radians(25),
) -> Iterator[FlightState]:
    """Simulate a multirotor flight at ``dt`` steps; yields the state every step, for
    ``duration`` seconds or, with None, for ever.

    Waypoints are drawn inside ``[-half_box, half_box]`` (east, north) ``leg_m`` apart (as far
    as the box allows). The course turns towards the next waypoint no faster than a
    ``max_bank`` coordinated turn allows, and the vehicle slows down for sharp turns. The nose
    follows the course, or with ``free_yaw`` swings to a new random heading every 1-3 s;
    either way the yaw rate is at most ``yaw_rate``. Roll and pitch tilt the thrust towards
    the horizontal acceleration (turns, drag), plus correlated noise of ``attitude_noise``.
    """
    hx, hy = half_box
    pos = np.array([rng.uniform(-hx, hx), rng.uniform(-hy, hy)])

    def next_waypoint(p: np.ndarray) -> np.ndarray:
        for _ in range(50):
            ang = rng.uniform(0, 2 * np.pi)
            q = p + rng.uniform(*leg_m) * np.array([math.sin(ang), math.cos(ang)])
            if abs(q[0]) <= hx and abs(q[1]) <= hy:
                return q
        return np.array([rng.uniform(-hx, hx), rng.uniform(-hy, hy)])

    wp = next_waypoint(pos)
    course = yaw = math.atan2(wp[0] - pos[0], wp[1] - pos[1])
    yaw_goal, next_swing = yaw, rng.uniform(1.0, 3.0)
    n_roll = n_pitch = 0.0
    alpha = math.exp(-dt / 0.8)  # attitude noise correlation time 0.8 s
    s_noise = math.sqrt(1 - alpha**2) * attitude_noise
    v, t = speed, 0.0
    step = 0
    while duration is None or t <= duration + dt / 2:
        to_wp = wp - pos
        if float(np.linalg.norm(to_wp)) < max(1.0, 2 * speed * dt):
            wp = next_waypoint(pos)
            continue
        err = _wrap(math.atan2(to_wp[0], to_wp[1]) - course)
        course_rate = float(np.clip(err / 0.25, -1, 1)) * _G * math.tan(max_bank) / max(v, 0.5)
        v_target = speed * max(0.15, math.cos(min(abs(err), math.pi / 2)))
        v += float(np.clip(v_target - v, -3.0 * dt, 2.0 * dt))
        course = _wrap(course + course_rate * dt)
        if free_yaw and t >= next_swing:
            yaw_goal, next_swing = (
                course + rng.uniform(-math.pi, math.pi),
                t + rng.uniform(1.0, 3.0),
            )
        elif not free_yaw:
            yaw_goal = course
        omega = float(np.clip(_wrap(yaw_goal - yaw) / 0.2, -yaw_rate, yaw_rate))
        yaw = _wrap(yaw + omega * dt)
        d = np.array([math.sin(course), math.cos(course)])  # east, north
        acc = v * course_rate * np.array([d[1], -d[0]]) + 0.012 * _G * v * d
        fwd, right = (
            np.array([math.sin(yaw), math.cos(yaw)]),
            np.array([math.cos(yaw), -math.sin(yaw)]),
        )
        n_roll = alpha * n_roll + s_noise * rng.standard_normal()
        n_pitch = alpha * n_pitch + s_noise * rng.standard_normal()
        roll = math.atan(float(acc @ right) / _G) + n_roll
        pitch = -math.atan(float(acc @ fwd) / _G) + n_pitch
        ve, vn = v * d[0], v * d[1]
        yield FlightState(
            t, float(pos[0]), float(pos[1]), altitude, roll, pitch, yaw, vn, ve, omega
        )
        pos = pos + np.array([ve, vn]) * dt
        step += 1
        t = step * dt  # no drift from summing dt


def flight_box(scene: Scene, sim: SimCamera, altitude: float) -> tuple[float, float]:
    """Half extents (east, north) of the box waypoints are drawn in: the camera footprint,
    whatever the yaw, stays mostly over the scene."""
    w_m, h_m = scene.size_m
    mpp = sim.metres_per_px(sim.image_from_local(0, 0, 0, 0, 0, altitude))
    margin = 0.85 * mpp * math.hypot(sim.width, sim.height) / 2
    return max(2.0, w_m / 2 - margin), max(2.0, h_m / 2 - margin)


def iter_frames(
    scene: Scene,
    sim: SimCamera,
    n_frames: int,
    fps: float,
    rng: np.random.Generator,
    altitude: float,
    speed: float,
    yaw_rate: float,
    leg_m: tuple[float, float],
    attitude_noise: float,
    free_yaw: bool = False,
) -> Iterator[Frame]:
    """Render ``n_frames`` frames at ``fps`` along a simulated flight over ``scene``."""
    half_box = flight_box(scene, sim, altitude)
    # the flight is simulated at ~50 Hz, in whole steps per frame: a frame is exactly on a
    # step (and 2 frames/s sees every fifth frame of the same flight at 10 frames/s)
    per_frame = max(1, math.ceil(1.0 / fps / 0.02))
    states = fly(
        rng,
        None,
        half_box,
        altitude,
        speed,
        yaw_rate,
        leg_m,
        attitude_noise,
        free_yaw=free_yaw,
        dt=1.0 / fps / per_frame,
    )
    for i, st in enumerate(states):
        k, r = divmod(i, per_frame)
        if k >= n_frames:
            return
        if r:
            continue
        lat, lon = scene.to_latlon(st.east, st.north)
        pose = Pose(float(lat), float(lon), st.height, st.roll, st.pitch, st.yaw)
        yield sim.render(pose, velocity=(st.vn, st.ve, 0.0), yaw_rate=st.yaw_rate, stamp=k / fps)


def generate_sequence(
    seed: int,
    n_frames: int = 100,
    fps: float | None = None,
    altitude: float = 40.0,
    speed: float = 8.0,
    yaw_rate: float | None = None,
    *,
    mode: str = "normal",
    scene: Scene | None = None,
    camera=None,
    leg_m: tuple[float, float] | None = None,
    free_yaw: bool | None = None,
    attitude_noise: float = math.radians(1.5),
    drop_prob: float = 0.02,
    blur: bool = True,
    noise: bool = True,
    exposure: bool = True,
    jpeg_quality: int | None = 80,
    min_visibility: float = 0.5,
    scene_kwargs: dict[str, Any] | None = None,
    style: int | None = None,
    progress: bool = False,
) -> Sequence:
    """Fly over a scene and render a sequence (see the module docstring).

    Args:
        seed: seeds the scene (when not given), the flight and the camera effects.
        n_frames: number of frames (dropped ones included).
        fps: frame rate; default from ``mode``.
        altitude: height above ground in metres.
        speed: cruise ground speed in m/s.
        yaw_rate: maximum yaw rate in rad/s; default from ``mode``.
        mode: "normal", "low_fps" or "fast_turn" (see MODES).
        scene: fly over this scene instead of ``sequence_scene(seed, style, **scene_kwargs)``
            (one drawn that way: ``style`` is then only recorded).
        style: None, the plain scene (as ever); a style seed: a varied scene and sensor look
            (:func:`sequence_scene`), recorded in ``meta["style"]`` and the name (``-s<style>``).
        camera: a geo.Camera; default 640x480 with a 70 degree horizontal field of view.
        leg_m: (min, max) length of the straight legs in metres; default from ``mode``.
        free_yaw: swing the nose independently of the course; default from ``mode``.
        attitude_noise: standard deviation of the roll/pitch noise in radians.
        drop_prob, blur, noise, exposure, jpeg_quality, min_visibility: see SimCamera.
        progress: show a tqdm progress bar on stderr.
    """
    if mode not in MODES:
        raise HarnessError(f"sequence: unknown mode {mode!r}; choose one of {', '.join(MODES)}")
    preset = MODES[mode]
    fps = float(preset["fps"] if fps is None else fps)
    yaw_rate = float(preset["yaw_rate"] if yaw_rate is None else yaw_rate)
    leg_m = tuple(preset["leg_m"] if leg_m is None else leg_m)
    if n_frames < 1 or fps <= 0 or altitude <= 0 or speed < 0 or yaw_rate <= 0:
        raise HarnessError(
            "sequence: n_frames >= 1, fps > 0, altitude > 0, speed >= 0 and yaw_rate > 0 are required"
        )
    scene = scene if scene is not None else sequence_scene(seed, style, **(scene_kwargs or {}))
    camera = camera if camera is not None else default_camera()
    sim = SimCamera(
        scene,
        camera,
        seed=seed + 1,
        blur=blur,
        noise=noise,
        exposure=exposure,
        jpeg_quality=jpeg_quality,
        drop_prob=drop_prob,
        min_visibility=min_visibility,
    )
    rng = np.random.default_rng([seed, 2])
    free_yaw = bool(preset["free_yaw"] if free_yaw is None else free_yaw)
    frames_iter = iter_frames(
        scene, sim, n_frames, fps, rng, altitude, speed, yaw_rate, leg_m, attitude_noise, free_yaw
    )
    if progress:
        from tqdm import tqdm

        frames_iter = tqdm(frames_iter, total=n_frames, desc=f"sequence {seed}", unit="frame")
    frames = list(frames_iter)
    w, h = camera_size(camera)
    meta = {
        "mode": mode,
        "fps": fps,
        "altitude": altitude,
        "speed": speed,
        "yaw_rate": yaw_rate,
        "leg_m": list(leg_m),
        "free_yaw": free_yaw,
        "attitude_noise": attitude_noise,
        "drop_prob": drop_prob,
        "scene_seed": scene.seed,
        "generator_version": GENERATOR_VERSION,
        **({"style": style} if style is not None else {}),
    }
    return Sequence(
        name=f"SYN-{seed:04d}-{mode}" + ("" if style is None else f"-s{style}"),
        frames=frames,
        fps=fps,
        width=w,
        height=h,
        scene=scene,
        camera=camera,
        seed=seed,
        meta=meta,
    )


# ------------------------------------------------------------------ MOT files


def write_mot(seq: Sequence, root: str | Path, jpeg_quality: int = 90) -> Path:
    """Write ``seq`` as a MOT-challenge directory under ``root``; returns its path."""
    out = Path(root) / seq.name
    (out / "img1").mkdir(parents=True, exist_ok=True)
    (out / "gt").mkdir(exist_ok=True)
    info = configparser.ConfigParser()
    info.optionxform = str
    info["Sequence"] = {
        "name": seq.name,
        "imDir": "img1",
        "frameRate": f"{seq.fps:g}",
        "seqLength": str(len(seq.frames)),
        "imWidth": str(seq.width),
        "imHeight": str(seq.height),
        "imExt": ".jpg",
    }
    with open(out / "seqinfo.ini", "w") as fh:
        info.write(fh, space_around_delimiters=False)
    with open(out / "gt" / "gt.txt", "w") as gt, open(out / "poses.csv", "w", newline="") as pf:
        poses = csv.writer(pf)
        poses.writerow(["frame", "stamp", "lat", "lon", "height", "roll", "pitch", "yaw"])
        for f in seq.frames:
            n = f.index + 1
            if f.pose is not None:
                p = f.pose
                poses.writerow(
                    [
                        n,
                        f"{f.stamp:.4f}",
                        f"{p.lat:.9f}",
                        f"{p.lon:.9f}",
                        f"{p.height:.3f}",
                        f"{p.roll:.6f}",
                        f"{p.pitch:.6f}",
                        f"{p.yaw:.6f}",
                    ]
                )
            if f.image is None:
                continue
            path = out / "img1" / f"{n:06d}.jpg"
            if f.jpeg is not None:
                path.write_bytes(f.jpeg)
            else:
                cv2.imwrite(str(path), f.image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            for b in f.gt:
                gt.write(
                    f"{n},{b.id},{b.x + 1:.2f},{b.y + 1:.2f},{b.w:.2f},{b.h:.2f},1,"
                    f"{MOT_CLASSES[b.cls]},{b.visibility:.4f}\n"
                )
    if seq.scene is not None:
        sc = seq.scene
        doc = {"centre": list(sc.centre), "gsd": sc.gsd, "seed": sc.seed, "buildings": []}
        for b in sc.buildings:
            lat, lon = sc.to_latlon(b.footprint[:, 0], b.footprint[:, 1])
            clat, clon = sc.to_latlon(b.centre[0], b.centre[1])
            doc["buildings"].append(
                {
                    "id": b.id,
                    "class": b.cls,
                    "centre": [float(clat), float(clon)],
                    "footprint": [[float(a), float(o)] for a, o in zip(lat, lon, strict=True)],
                }
            )
        (out / "buildings.json").write_text(json.dumps(doc, indent=1))
    (out / "meta.json").write_text(json.dumps(seq.meta, indent=1))
    return out


def read_mot(path: str | Path) -> Sequence:
    """Read a MOT-challenge directory (as written by ``write_mot``) back into a Sequence.

    Frames whose image file is missing come back as dropped (``image`` None). Poses are
    read from poses.csv when present. Raises HarnessError on a malformed directory.
    """
    path = Path(path)
    info = configparser.ConfigParser()
    info.optionxform = str
    if not info.read(path / "seqinfo.ini") or "Sequence" not in info:
        raise HarnessError(f"mot: {path}: no seqinfo.ini with a [Sequence] section")
    s = info["Sequence"]
    try:
        n, fps = int(s["seqLength"]), float(s["frameRate"])
        width, height = int(s["imWidth"]), int(s["imHeight"])
        im_dir, ext = s.get("imDir", "img1"), s.get("imExt", ".jpg")
    except (KeyError, ValueError) as exc:
        raise HarnessError(f"mot: {path}/seqinfo.ini: missing or bad field ({exc})") from None
    if not (0 <= n <= 1_000_000 and fps > 0 and width > 0 and height > 0):
        raise HarnessError(
            f"mot: {path}/seqinfo.ini: implausible seqLength/frameRate/imWidth/imHeight"
        )
    inv_cls = {v: k for k, v in MOT_CLASSES.items()}
    boxes: dict[int, list[GtBox]] = {}
    gt_file = path / "gt" / "gt.txt"
    if gt_file.exists():
        for lineno, line in enumerate(gt_file.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                v = line.split(",")
                fr, tid = int(v[0]), int(v[1])
                x, y, w, h = (float(a) for a in v[2:6])
                cls = inv_cls[int(float(v[7]))]
                vis = float(v[8])
            except (ValueError, IndexError, KeyError):
                raise HarnessError(f"mot: {gt_file}:{lineno}: not a gt line: {line!r}") from None
            boxes.setdefault(fr, []).append(GtBox(tid, cls, x - 1, y - 1, w, h, vis))
    poses: dict[int, tuple[float, Any]] = {}
    pose_file = path / "poses.csv"
    if pose_file.exists():
        with open(pose_file, newline="") as fh:
            for row in csv.DictReader(fh):
                poses[int(row["frame"])] = (
                    float(row["stamp"]),
                    Pose(
                        float(row["lat"]),
                        float(row["lon"]),
                        float(row["height"]),
                        float(row["roll"]),
                        float(row["pitch"]),
                        float(row["yaw"]),
                    ),
                )
    frames = []
    for k in range(1, n + 1):
        img_path = path / im_dir / f"{k:06d}{ext}"
        image = None
        if img_path.exists():
            image = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
            if image is None:
                raise HarnessError(f"mot: cannot read image {img_path}")
        stamp, pose = poses.get(k, ((k - 1) / fps, None))
        frames.append(
            Frame(k - 1, image, boxes.get(k, []) if image is not None else [], pose, stamp)
        )
    meta = {}
    if (path / "meta.json").exists():
        meta = json.loads((path / "meta.json").read_text())
    return Sequence(
        name=s.get("name", path.name), frames=frames, fps=fps, width=width, height=height, meta=meta
    )


def random_style(rng: np.random.Generator) -> SceneStyle:
    """A :class:`SceneStyle` drawn from ``rng``: weights of the damage kinds, flood water on
    no ground (60 %) or up to a third of it, tree density, building density (the varied
    stills' and styled sequences' looks)."""
    return SceneStyle(
        damage=tuple(float(v) for v in rng.uniform(0.05, 1.0, len(DAMAGE_KINDS))),
        flood=0.0 if rng.random() < 0.6 else float(rng.uniform(0.05, 0.35)),
        trees=float(rng.uniform(0.4, 2.5)),
        area_per_building=float(rng.uniform(600, 1100)),
    )


def sequence_scene(seed: int, style: int | None = None, **scene_kwargs) -> Scene:
    """The scene a sequence of ``seed`` flies over. ``style`` None: ``generate_scene(seed,
    **scene_kwargs)``, the plain legacy town (bit for bit as ever). A style seed >= 0: a
    varied town, with the look drawn from ``(seed, style)`` (so every sequence seed looks
    different and another style seed gives the same seed another look): a
    :func:`random_style` scene, and the sensor's colour of :class:`SensorEffects` (gain,
    gamma, colour cast, haze, blur) applied to its orthophoto; noise and JPEG stay the
    flight camera's own, per frame."""
    from sitl_harness.scene import SensorEffects, apply_sensor

    if style is None:
        return generate_scene(seed, **scene_kwargs)
    if style < 0:
        raise HarnessError(f"sequence: style seed must be >= 0, got {style}")
    rng = np.random.default_rng([seed, style, 0x5E9])
    look, fx = random_style(rng), SensorEffects.random(rng)
    scene = generate_scene(seed, style=look, **scene_kwargs)
    image = apply_sensor(scene.image, replace(fx, noise=0.0, jpeg=None), rng)
    return replace(scene, image=image, _levels={}, _proj=None)


def make_sequences(
    seeds: Iterable[int],
    n_frames: int,
    modes: tuple[str, ...] | list[str] = ("normal",),
    progress: bool = True,
    style: int | None = None,
    **kw,
) -> list:
    """Generated sequences, one per seed and mode (the training and evaluation data of
    models.perception_train); the modes of a seed fly over the same scene
    (:func:`sequence_scene`, ``style`` None: the plain one). Ground truth down to visibility
    0 is kept, so that training and evaluation can choose their own cut."""
    from tqdm import tqdm

    seeds = list(seeds)
    out = []
    with tqdm(
        total=len(seeds) * len(modes),
        desc="generate sequences",
        disable=not progress,
        dynamic_ncols=True,
        leave=False,
    ) as bar:
        for seed in seeds:
            scene = sequence_scene(seed, style)
            for mode in modes:
                out.append(
                    generate_sequence(
                        seed,
                        n_frames,
                        mode=mode,
                        scene=scene,
                        style=style,
                        min_visibility=0.0,
                        **kw,
                    )
                )
                bar.update(1)
    return out


def make_stills(
    seeds: Iterable[int],
    size_m: tuple[float, float] = (120.0, 120.0),
    gsd: tuple[float, float] = (0.05, 0.5),
    damaged: tuple[float, float] = (0.03, 0.2),
    progress: bool = True,
) -> list:
    """Varied generated orthophotos as labelled stills (``models.labelled.LabelledFrame``:
    image, boxes, footprint polygons, metres per pixel), one per seed: the detector's
    training data for real imagery, next to the flown sequences.

    Per seed, drawn from ``numpy.random.default_rng(seed)``: a :class:`SceneStyle`
    (weights of the damage kinds, flood water on no ground or up to a third of it, tree
    density), a damaged share in ``damaged`` (a realistic few to 20 %), a ground sample
    distance log-uniform in ``gsd``, a density of one building per 600-1100 m^2 (the scene is drawn at it, but not finer than 0.1 m/px:
    finer stills are upsampled from 0.1), and :class:`SensorEffects` (exposure, gamma,
    colour cast, haze, blur, noise, JPEG)."""
    from tqdm import tqdm

    from models.labelled import LabelledFrame
    from sitl_harness.scene import SensorEffects, apply_sensor

    seeds = list(seeds)
    out = []
    for seed in tqdm(seeds, desc="generate stills", disable=not progress, leave=False):
        rng = np.random.default_rng([seed, 0x5717])
        style = random_style(rng)
        target = float(np.exp(rng.uniform(np.log(gsd[0]), np.log(gsd[1]))))
        draw = max(target, 0.1)
        scene = generate_scene(
            seed,
            size_m=size_m,
            gsd=draw,
            damaged_fraction=float(rng.uniform(*damaged)),
            style=style,
        )
        image, k = scene.image, draw / target
        if k != 1.0:
            h, w = image.shape[:2]
            image = cv2.resize(image, (round(w * k), round(h * k)), interpolation=cv2.INTER_LINEAR)
            k = image.shape[1] / w
        image = apply_sensor(image, SensorEffects.random(rng), rng)
        gt, polygons = [], []
        for b in scene.buildings:
            x, y = scene.local_to_pixel(b.footprint[:, 0], b.footprint[:, 1])
            poly = np.stack([(x + 0.5) * k - 0.5, (y + 0.5) * k - 0.5], axis=1)
            (x0, y0), (x1, y1) = poly.min(axis=0), poly.max(axis=0)
            gt.append(GtBox(b.id, b.cls, float(x0), float(y0), float(x1 - x0), float(y1 - y0)))
            polygons.append([poly])
        out.append(LabelledFrame(seed, image, gt, polygons, draw / k, f"still-{seed}"))
    return out


def write_stills_coco(stills: list, root: str | Path, jpeg_quality: int = 92) -> Path:
    """Write stills (``make_stills``) as a COCO data set: ``root/images/still-<seed>.jpg``
    and ``root/labels.json`` (polygon segmentations, categories healthy / damaged, each
    image's metres per pixel as ``mpp``), readable by ``train detector --data coco:...``.
    Returns the labels file."""
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    cats = {"healthy": 1, "damaged": 2}
    images, anns = [], []
    for i, f in enumerate(stills, 1):
        name = f"{f.name}.jpg"
        cv2.imwrite(str(root / "images" / name), f.image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        h, w = f.image.shape[:2]
        images.append({"id": i, "file_name": name, "width": w, "height": h, "mpp": f.mpp})
        for g, parts in zip(f.gt, f.polygons, strict=True):
            anns.append(
                {
                    "id": len(anns) + 1,
                    "image_id": i,
                    "category_id": cats[g.cls],
                    "bbox": [g.x, g.y, g.w, g.h],
                    "segmentation": [np.round(p, 2).reshape(-1).tolist() for p in parts],
                    "iscrowd": 0,
                }
            )
    out = root / "labels.json"
    out.write_text(
        json.dumps(
            {
                "images": images,
                "annotations": anns,
                "categories": [{"id": v, "name": k} for k, v in cats.items()],
                "info": {"generator": "sitl_harness.sequences.make_stills"},
            }
        )
    )
    return out
