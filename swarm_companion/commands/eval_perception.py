"""`swarm-companion eval perception`: MOT evaluation of detector + DAN tracker vs SORT.

On held-out generated sequences (seeds never used in training; the shipped weights'
metadata lists theirs), both trackers run on the very same detections, frame by frame.
Scored with motmetrics: MOTA, IDF1, ID switches, precision, recall; plus the
healthy/damaged accuracy of matched tracks (class voted so far), and the geolocation
error of the interest points the runtime would emit (companion.perception's rule),
against the centre of the building each point's track followed most.

Settings (sitl_harness.sequences modes, same scene per seed): ``normal`` (10 frames/s),
``low_fps`` (2 frames/s: buildings move far between frames) and ``fast_turn`` (yaw rate
2 rad/s: the view spins).

Dropped frames (the camera delivered nothing) carry no ground truth and are not scored.
Ground truth less than half visible (cut by the frame edge) is not scored, and a
hypothesis on such a building is left out rather than counted false (MOT17-style ignore).
"""

from __future__ import annotations

import argparse
import json
import logging
import math

from swarm_companion.errors import UsageError

log = logging.getLogger(__name__)

DEFAULT_SEEDS = "1000-1003"


def parse_seeds(text: str) -> list[int]:
    """ "1000-1003,1010" -> [1000, 1001, 1002, 1003, 1010] (non-negative integers)."""
    seeds: list[int] = []
    try:
        for part in filter(None, (p.strip() for p in text.split(","))):
            a, _, b = part.partition("-")
            lo, hi = int(a), int(b or a)
            if lo < 0 or hi < lo:
                raise ValueError
            seeds.extend(range(lo, hi + 1))
    except ValueError:
        raise UsageError(f"seeds must look like 1000-1003,1010, got {text!r}") from None
    if not seeds:
        raise UsageError(f"no seeds in {text!r}")
    return seeds


MODES = ("normal", "low_fps", "fast_turn")


def parse_style(text: str | None) -> int | None:
    """``--style``: None or "none" (the plain legacy scenes), "varied" (style seed 0) or a
    style seed >= 0 (sitl_harness.sequences.sequence_scene)."""
    if text is None or text.strip().lower() == "none":
        return None
    if text.strip().lower() == "varied":
        return 0
    try:
        value = int(text)
        if value < 0:
            raise ValueError
    except ValueError:
        raise UsageError(f"--style must be none, varied or a seed >= 0, got {text!r}") from None
    return value


def add_style_argument(parser: argparse.ArgumentParser, what: str = "") -> None:
    parser.add_argument(
        "--style",
        default=None,
        metavar="none|varied|SEED",
        help=f"scene style and sensor look drawn per sequence seed{' ' + what if what else ''}: "
        "none (default: the plain scenes), varied (style seed 0) or a style seed",
    )


def training_seeds(*metas: dict) -> set[int]:
    """Every seed the weights' metadata says they were trained on."""
    return {int(s) for m in metas for s in m.get("data", {}).get("seeds", [])}


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--seeds",
        default=DEFAULT_SEEDS,
        help=f"held-out sequence seeds, e.g. 1000-1003,1010 (default {DEFAULT_SEEDS})",
    )
    parser.add_argument("--frames", type=int, default=100, help="frames per sequence (default 100)")
    parser.add_argument(
        "--modes",
        default=",".join(MODES),
        help=f"settings to evaluate, comma-separated (default {','.join(MODES)})",
    )
    parser.add_argument(
        "--allow-training-seeds",
        action="store_true",
        help="allow seeds the weights were trained on (not a held-out evaluation)",
    )
    parser.add_argument("--detector", default=None, help="detector weights (default: shipped)")
    parser.add_argument("--dan", default=None, help="DAN weights (default: shipped)")
    parser.add_argument(
        "--cell-size",
        type=float,
        default=20.0,
        help="coverage grid cell size in metres for interest points (default 20)",
    )
    add_style_argument(parser)
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")


def run(args: argparse.Namespace) -> int:
    if args.frames < 2:
        raise UsageError("--frames must be at least 2")
    if not (args.cell_size > 0 and math.isfinite(args.cell_size)):
        raise UsageError("--cell-size must be a positive number of metres")
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not modes or any(m not in MODES for m in modes):
        raise UsageError(f"--modes: choose from {', '.join(MODES)}")
    seeds = parse_seeds(args.seeds)
    style = parse_style(args.style)
    from sitl_harness.sequences import make_sequences

    pipeline = load_pipeline(args.detector, args.dan, args.threads)
    seen = training_seeds(pipeline.detector_meta, pipeline.dan_meta) & set(seeds)
    if seen and not args.allow_training_seeds:
        raise UsageError(
            f"seeds {sorted(seen)} were used in training; pick held-out seeds "
            "(or --allow-training-seeds)"
        )
    from companion.perception_eval import evaluate

    sequences = make_sequences(seeds, args.frames, modes, style=style)
    result = evaluate(pipeline, sequences, cell_size=args.cell_size)
    result.update(seeds=seeds, frames_per_sequence=args.frames, style=style)
    print(json.dumps(result, indent=2) if args.json else format_table(result))
    return 0


def load_pipeline(detector: str | None, dan: str | None, threads: int | None):
    """companion.perception.Pipeline, a missing weights file as a UsageError."""
    from companion.perception import Pipeline

    try:
        return Pipeline(detector, dan, threads=threads)
    except FileNotFoundError as exc:
        raise UsageError(f"weights not found: {exc.filename}") from None


def format_table(result: dict) -> str:
    keys = [
        "mota",
        "idf1",
        "id_switches",
        "precision",
        "recall",
        "class_accuracy",
        "interest_points",
        "false_interest_points",
        "damaged_found",
        "geo_error_median_m",
        "geo_error_p90_m",
    ]
    lines = []
    for name, per in result["settings"].items():
        lines.append(f"setting {name}")
        lines.append(f"  {'metric':24s} {'DAN':>10s} {'SORT':>10s}")
        for key in keys:
            lines.append(f"  {key:24s} {str(per['dan'][key]):>10s} {str(per['sort'][key]):>10s}")
    style = "" if result.get("style") is None else f"  style {result['style']}"
    lines.append(f"seeds {result.get('seeds')}{style}  wall {result['wall_s']} s")
    return "\n".join(lines)
