"""Benchmark: detection + DAN tracking frames per second at 640 x 480, and peak memory.

    python bench/bench_perception.py [--frames 200] [--threads 1] [--tracker dan|sort]

Frames come from a generated sequence (rendered before timing starts, so the renderer
is not measured). Timed: preprocess (resize) + detector + DAN features + tracker update
per frame, one frame at a time as the runtime does. Prints FPS, per-stage milliseconds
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
    args = ap.parse_args()

    import numpy as np

    from sitl_harness.sequences import make_sequences

    seq = make_sequences([args.seed], args.frames, ("normal",), progress=False, drop_prob=0.0)[0]
    images = [f.image for f in seq.frames]
    assert images[0].shape == (480, 640, 3)
    base = rss_peak_mib()

    from companion.perception import Pipeline

    pipe = Pipeline(tracker=args.tracker, threads=args.threads)
    for img in images[:5]:  # warm-up, then a fresh tracker
        pipe.step(img)
    pipe.tracker = pipe.make_tracker(args.tracker)
    det_ms, trk_ms, n_det = [], [], []
    t0, c0 = time.perf_counter(), time.process_time()
    for img in images:
        a = time.perf_counter()
        dets, feats = pipe.detect(img)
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
    print(
        f"frames: {len(images)} at 640x480 (network input {pipe.input_size[0]}x{pipe.input_size[1]}), "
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


if __name__ == "__main__":
    sys.exit(main())
