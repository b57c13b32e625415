"""`swarm-companion harness sequence`: write flown sequences as MOT-challenge directories.

One directory per seed under ``--out`` (``SYN-<seed>-<mode>/`` with img1/, gt/gt.txt,
seqinfo.ini, poses.csv, buildings.json; see sitl_harness.sequences). The scene of a seed
is ``generate_scene(seed, size_m=--scene-size)``, so the modes of one seed fly over the same town;
``--style varied|SEED`` draws a varied town and sensor look per seed instead
(``sitl_harness.sequences.sequence_scene``; directories ``SYN-<seed>-<mode>-s<style>/``).
"""

from __future__ import annotations

import argparse

from swarm_companion.errors import UsageError


def configure(parser: argparse.ArgumentParser) -> None:
    from swarm_companion.commands.eval_perception import add_style_argument

    parser.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument(
        "--count", type=int, default=1, help="number of sequences, seeds SEED.. (default 1)"
    )
    parser.add_argument("--frames", type=int, default=100, help="frames per sequence (default 100)")
    parser.add_argument(
        "--mode",
        choices=["normal", "low_fps", "fast_turn"],
        default="normal",
        help="flight preset (default normal)",
    )
    parser.add_argument("--fps", type=float, default=None, help="frame rate (default: the mode's)")
    parser.add_argument(
        "--scene-size",
        default="200,200",
        help="EAST,NORTH extent of the scene in metres (default 200,200)",
    )
    parser.add_argument(
        "--altitude", type=float, default=40.0, help="metres above ground (default 40)"
    )
    parser.add_argument("--speed", type=float, default=8.0, help="cruise speed m/s (default 8)")
    parser.add_argument(
        "--hfov", type=float, default=70.0, help="horizontal field of view, degrees (default 70)"
    )
    parser.add_argument(
        "--size", default="640,480", help="frame WIDTH,HEIGHT in pixels (default 640,480)"
    )
    parser.add_argument(
        "--drop-prob", type=float, default=0.02, help="dropped-frame probability (default 0.02)"
    )
    parser.add_argument("--out", default="runs/mot", help="output folder (default runs/mot)")
    add_style_argument(parser)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from geo import Camera
    from sitl_harness.sequences import generate_sequence, write_mot
    from swarm_companion.commands.eval_perception import parse_style
    from swarm_companion.commands.harness_scene import pair

    try:
        w, h = (int(v) for v in args.size.split(","))
    except ValueError:
        raise UsageError(f"--size must be WIDTH,HEIGHT in pixels, got {args.size!r}") from None
    if args.count < 1 or w < 16 or h < 16 or not 0 < args.hfov < 170:
        raise UsageError(
            "--count >= 1, a frame of at least 16x16 and 0 < --hfov < 170 are required"
        )
    camera = Camera.from_fov(w, h, args.hfov)
    scene_size = pair(args.scene_size, "--scene-size")
    style = parse_style(args.style)
    out = Path(args.out)
    for seed in tqdm(
        range(args.seed, args.seed + args.count),
        desc="sequences",
        unit="seq",
        disable=args.count == 1,
    ):
        seq = generate_sequence(
            seed,
            args.frames,
            fps=args.fps,
            altitude=args.altitude,
            speed=args.speed,
            mode=args.mode,
            camera=camera,
            drop_prob=args.drop_prob,
            progress=True,
            scene_kwargs={"size_m": scene_size},
            style=style,
        )
        path = write_mot(seq, out)
        boxes = sum(len(f.gt) for f in seq.frames)
        print(
            f"{path}: {len(seq)} frames ({sum(f.dropped for f in seq.frames)} dropped), {boxes} boxes"
        )
    return 0
