"""Benchmark: detection + DAN tracking frames per second at 640 x 480, and peak memory.

    python bench/bench_perception.py [--frames 200] [--threads 1] [--tracker dan|sort]
        [--width 640 --height 480] [--squash]

Frames come from a generated sequence (rendered before timing starts, so the renderer
is not measured) flown at 40 m by a camera of ``--width`` x ``--height`` pixels across 70
degrees. Timed: what the runtime (companion.perception.Perception) does per frame, one
frame at a time: the frame's metres per pixel from the camera and the pose
(``frame_mpp``), resampling to the model's scale and tiling (models.tiling.detect),
detector + DAN features, tracker update. ``--squash``: the frame as a whole squashed to
the network input instead (the runtime before issue 15; the generated-sequence path).

``--altitudes 30,36,42`` measures accuracy instead of speed: on held-out scenes
1005-1007, 6 random nadir 640 x 480 frames per altitude each, the recall and precision
(IoU 0.5, ground truth >= half visible) and the damaged buildings found with the right
class, squashed against at the model's scale. Prints FPS, per-stage milliseconds
(median / p95) and peak resident memory (whole process, and its growth from just before
the models were loaded). On a shared machine the wall-clock FPS depends on the load
(printed); the process CPU time per frame does much less, so it is printed too.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def rss_peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--tracker", choices=["dan", "sort"], default="dan")
    ap.add_argument("--seed", type=int, default=1010)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--squash", action="store_true", help="squash frames to the network input")
    ap.add_argument("--altitudes", default="", help="accuracy per altitude (m), e.g. 30,36,42")
    args = ap.parse_args()
    if args.altitudes:
        return accuracy([float(a) for a in args.altitudes.split(",")])

    import numpy as np

    from geo import Camera
    from sitl_harness.sequences import make_sequences

    camera = Camera.from_fov(args.width, args.height, 70.0)
    seq = make_sequences(
        [args.seed], args.frames, ("normal",), progress=False, drop_prob=0.0, camera=camera
    )[0]
    images = [f.image for f in seq.frames]
    assert images[0].shape == (args.height, args.width, 3)
    base = rss_peak_mib()

    from companion.perception import Pipeline, frame_mpp

    mpps = [None if args.squash else frame_mpp(camera, f.pose, args.width) for f in seq.frames]

    pipe = Pipeline(tracker=args.tracker, threads=args.threads)
    for img, mpp in zip(images[:5], mpps, strict=False):  # warm-up, then a fresh tracker
        pipe.step(img, mpp)
    pipe.tracker = pipe.make_tracker(args.tracker)
    det_ms, trk_ms, n_det = [], [], []
    t0, c0 = time.perf_counter(), time.process_time()
    for img, mpp in zip(images, mpps, strict=True):
        a = time.perf_counter()
        dets, feats = pipe.detect(img, mpp)
        b = time.perf_counter()
        pipe.tracker.update(dets, feats)
        c = time.perf_counter()
        det_ms.append((b - a) * 1e3)
        trk_ms.append((c - b) * 1e3)
        n_det.append(len(dets))
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    peak = rss_peak_mib()
    det_ms, trk_ms = np.array(det_ms), np.array(trk_ms)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"torch threads {args.threads}, load average {os.getloadavg()[0]:.1f}"
    )
    scale = (
        f"squashed to {pipe.input_size[0]}x{pipe.input_size[1]}"
        if args.squash
        else f"resampled from {np.median(mpps):.4f} to the model's {pipe.mpp:.4f} m/px and tiled"
    )
    print(
        f"frames: {len(images)} at {args.width}x{args.height} ({scale}), "
        f"tracker {args.tracker}, mean detections/frame {np.mean(n_det):.1f}"
    )
    print(f"FPS (detect + track, wall clock): {len(images) / wall:.1f}")
    print(
        f"CPU time per frame: {cpu / len(images) * 1e3:.1f} ms (all threads; with --threads 1, "
        f"1 / this = {len(images) / cpu:.1f} FPS is what one idle core gives)"
    )
    print(f"detect+features ms: median {np.median(det_ms):.1f} p95 {np.percentile(det_ms, 95):.1f}")
    print(f"track ms:           median {np.median(trk_ms):.2f} p95 {np.percentile(trk_ms, 95):.2f}")
    print(f"peak RSS: {peak:.0f} MiB (growth from models + inference: {peak - base:.0f} MiB)")
    return 0


def accuracy(altitudes: list[float]) -> int:
    """Recall / precision / damaged found per altitude, squashed vs at the model's scale."""
    import numpy as np

    from companion.perception import Pipeline, frame_mpp
    from geo import Camera, Pose
    from models.sort import iou
    from sitl_harness.camera import SimCamera
    from sitl_harness.scene import generate_scene

    pipe = Pipeline(threads=1)
    cam = Camera.from_fov(640, 480, 70.0)
    rng = np.random.default_rng(0)
    # (mode, altitude) -> [gt, gt found, detections, detections on gt, damaged found]
    res: dict = {}
    damaged: dict = {}
    for seed in (1005, 1006, 1007):
        scene = generate_scene(seed)
        sim = SimCamera(scene, cam, seed=seed, drop_prob=0.0)
        for alt in altitudes:
            for _ in range(6):
                lat, lon = scene.to_latlon(*rng.uniform(-60, 60, 2))
                yaw = float(rng.uniform(0, 6.28))
                f = sim.render(Pose(float(lat), float(lon), alt, 0.0, 0.0, yaw))
                gt = [b for b in f.gt if b.visibility >= 0.5]
                gb = np.array([(b.x, b.y, b.w, b.h) for b in gt], np.float32).reshape(-1, 4)
                dmg = np.array([b.cls == "damaged" for b in gt], bool)
                damaged[alt] = damaged.get(alt, 0) + int(dmg.sum())
                for mode, mpp in (("squashed", None), ("at scale", frame_mpp(cam, f.pose, 640))):
                    d, _ = pipe.detect(f.image, mpp)
                    r = res.setdefault((mode, alt), [0, 0, 0, 0, 0])
                    r[0] += len(gb)
                    r[2] += len(d)
                    if len(gb) and len(d):
                        m = iou(gb, d.boxes)
                        hit = m.max(1) >= 0.5
                        r[1] += int(hit.sum())
                        r[3] += int((m.max(0) >= 0.5).sum())
                        r[4] += int((dmg & hit & (d.classes[m.argmax(1)] == 1)).sum())
    print("altitude m | mode | recall | precision | damaged found (right class)")
    for alt in altitudes:
        for mode in ("squashed", "at scale"):
            r = res[(mode, alt)]
            print(
                f"{alt:.0f} | {mode} | {r[1] / max(r[0], 1):.3f} | {r[3] / max(r[2], 1):.3f} "
                f"| {r[4]}/{damaged[alt]}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
