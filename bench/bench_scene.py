"""Synthetic data benchmarks: scene generation, camera rendering, sequences, MJPEG serving.

    python bench/bench_scene.py                 # the figures in docs/BENCHMARKS.md
    python bench/bench_scene.py --repeats 2     # a quicker run

Figures: ``generate_scene`` of a 200 m x 200 m scene at 0.1 m/px (2000 x 2000 px), the
legacy look and a varied one (``SceneStyle``); ``make_stills`` per still;
``SimCamera.render`` of a 640 x 480 frame at 40 m (clean; all effects while flying at
8 m/s and turning at 0.6 rad/s; a calibrated camera with lens distortion);
``generate_sequence`` (100 frames, scene included) in frames per second; and MJPEG frames
per second of 640 x 480 frames through the HTTP server into ``cv2.VideoCapture``.

Each timing is the best wall time of ``--repeats`` runs after a warm-up, then the median
wall time and the best CPU time of this process: the machine is shared, so the best run
and the CPU time are the closest to the uncontended cost and the median shows the
contention. OpenCV runs with ``--threads`` threads (default 1). The load average at the
start is printed too.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402

from geo import Camera, Pose  # noqa: E402
from sitl_harness.camera import SimCamera  # noqa: E402
from sitl_harness.mjpeg import MjpegServer  # noqa: E402
from sitl_harness.scene import SceneStyle, generate_scene  # noqa: E402
from sitl_harness.sequences import generate_sequence, make_stills  # noqa: E402


def timed(fn: Callable[[], object], repeats: int) -> tuple[float, float, float]:
    """(best wall, median wall, best CPU) seconds of ``repeats`` calls after a warm-up."""
    fn()
    walls, cpus = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return min(walls), statistics.median(walls), min(cpus)


def row(name: str, t: tuple[float, float, float], unit: float = 1.0, what: str = "ms") -> None:
    scale = 1000.0 if what == "ms" else 1.0
    print(
        f"| {name} | {t[0] / unit * scale:.1f} | {t[1] / unit * scale:.1f} | {t[2] / unit * scale:.1f} |"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1)")
    ap.add_argument("--frames", type=int, default=100, help="frames of the sequence benchmark")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.2f}, python {platform.python_version()}, "
        f"OpenCV {cv2.__version__} ({args.threads} thread(s))"
    )
    print("\n| what | best wall ms | median wall ms | best CPU ms |\n|---|---|---|---|")
    row(
        "generate_scene 200 m x 200 m @ 0.1 m/px",
        timed(lambda: generate_scene(7), max(2, args.repeats // 2)),
    )
    row(
        "generate_scene 200 m x 200 m @ 0.1 m/px, SceneStyle(flood=0.2), 20 % damaged",
        timed(
            lambda: generate_scene(7, damaged_fraction=0.2, style=SceneStyle(flood=0.2)),
            max(2, args.repeats // 2),
        ),
    )
    row(
        "make_stills, one 120 m x 120 m still (0.05-0.5 m/px, sensor effects; per still)",
        timed(lambda: make_stills(range(5000, 5004), progress=False), 1),
        4,
    )

    scene = generate_scene(7)
    cam = Camera.from_fov(640, 480, 70.0)
    lat, lon = scene.to_latlon(5.0, -8.0)
    pose = Pose(lat, lon, 40.0, 0.03, -0.05, 0.7)
    clean = SimCamera(
        scene, cam, blur=False, noise=False, exposure=False, jpeg_quality=None, drop_prob=0.0
    )
    full = SimCamera(scene, cam, drop_prob=0.0)
    lens = SimCamera(
        scene,
        Camera.from_calibration(cam.K, [-0.2, 0.05, 0, 0, 0], 640, 480),
        blur=False,
        noise=False,
        exposure=False,
        jpeg_quality=None,
        drop_prob=0.0,
    )
    n = 20
    row(
        "render 640x480, no effects (per frame)",
        timed(lambda: [clean.render(pose) for _ in range(n)], args.repeats),
        n,
    )
    row(
        "render 640x480, blur+noise+exposure+JPEG, 8 m/s, 0.6 rad/s",
        timed(
            lambda: [full.render(pose, velocity=(8.0, 0.0, 0.0), yaw_rate=0.6) for _ in range(n)],
            args.repeats,
        ),
        n,
    )
    row(
        "render 640x480, lens distortion, no effects",
        timed(lambda: [lens.render(pose) for _ in range(n)], args.repeats),
        n,
    )

    t = timed(lambda: generate_sequence(11, args.frames, scene=scene), max(1, args.repeats // 2))
    print(
        f"\ngenerate_sequence, {args.frames} frames 640x480 over a given scene, all effects: "
        f"{args.frames / t[0]:.1f} frames/s best, {args.frames / t[1]:.1f} median "
        f"({args.frames / t[2]:.1f} per CPU second)"
    )

    frames = [full.render(pose).image for _ in range(8)]
    k = {"i": 0}

    def next_frame():
        k["i"] += 1
        return frames[k["i"] % len(frames)]

    with MjpegServer(next_frame, fps=1000, quality=80) as srv:
        cap = cv2.VideoCapture(srv.url, cv2.CAP_FFMPEG)
        got = 0
        cap.read()
        w = time.perf_counter()
        while got < 200 and time.perf_counter() - w < 30:
            ok, _ = cap.read()
            got += bool(ok)
        dt = time.perf_counter() - w
        cap.release()
    print(
        f"MJPEG 640x480 q80 through HTTP into cv2.VideoCapture: {got / dt:.1f} frames/s "
        f"({got} frames, encode + serve + decode on this machine)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
