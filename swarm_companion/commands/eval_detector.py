"""`swarm-companion eval detector`: score the building detector on labelled images.

Data: ``--data FORMAT:PATH`` (repeatable; FORMAT via, coco or xbd, see models/labelled.py)
with ``--images DIR`` (once for all, or once per --data), or generated sequences
(``--seeds``). Each labelled image needs its metres per pixel: ``--mpp``, the labels'
own (xBD ``metadata.gsd``), or ``--altitude`` with the camera's ``--hfov``; images are
resampled to the model's scale and tiled (models/tiling.py). The threshold is the one
stored with the weights unless ``--threshold`` is given.

Prints precision / recall at IoU 0.5 and centre-in-polygon, healthy/damaged accuracy,
damaged-building recall and precision (models/detector_eval.py); ``--json`` prints them
as JSON; ``--overlay out.png`` draws labels and detections over the first image(s).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from swarm_companion.errors import UsageError

DEFAULT_MAX_DETECTIONS = 1000


def add_data_arguments(parser: argparse.ArgumentParser, what: str = "labelled images") -> None:
    """The labelled-data options shared by `train detector` and `eval detector`."""
    parser.add_argument(
        "--data",
        action="append",
        default=[],
        metavar="FORMAT:PATH",
        help=f"{what}: via:PROJECT.json, coco:FILE.json or xbd:LABELS (a label JSON "
        "or a folder of them); repeatable",
    )
    parser.add_argument(
        "--images",
        action="append",
        default=[],
        metavar="DIR",
        help="images folder (once for every --data, or once per --data; default: "
        "per format, see docs/perception.md)",
    )
    parser.add_argument(
        "--mpp",
        type=float,
        default=None,
        help="metres per pixel of the images (default: the labels' own, e.g. xBD gsd, "
        "or --altitude and --hfov)",
    )
    parser.add_argument(
        "--altitude",
        type=float,
        default=None,
        help="flight height in metres above ground: metres per pixel from the camera (--hfov)",
    )
    parser.add_argument(
        "--hfov",
        type=float,
        default=None,
        help="camera horizontal field of view in degrees (with --altitude)",
    )
    parser.add_argument(
        "--class-map",
        default=None,
        metavar="NAME=CLASS,...",
        help="map labels onto healthy|damaged|ignore|skip, e.g. building=healthy,car=skip",
    )
    parser.add_argument(
        "--class-attr",
        default="class",
        help="VIA region attribute holding the class (default class)",
    )


def add_inference_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--tile", default=None, metavar="WxH", help="tile size in model pixels (default 512x512)"
    )
    parser.add_argument(
        "--overlap", type=int, default=None, help="tile overlap in model pixels (default 128)"
    )
    parser.add_argument(
        "--max-detections",
        type=int,
        default=DEFAULT_MAX_DETECTIONS,
        help=f"most detections per image (default {DEFAULT_MAX_DETECTIONS})",
    )


def finite_positive(name: str, value: float | None) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UsageError(f"{name} must be a positive number, got {value}")


def inference_settings(args: argparse.Namespace) -> tuple[tuple[int, int], int, int]:
    """(tile, overlap, max_detections) from the arguments, checked."""
    from models.tiling import DEFAULT_OVERLAP, DEFAULT_TILE, PAD_MULTIPLE

    tile = DEFAULT_TILE
    if args.tile is not None:
        try:
            tw, th = (int(v) for v in args.tile.lower().split("x"))
        except ValueError:
            raise UsageError(f"--tile must be WxH, got {args.tile!r}") from None
        if not (PAD_MULTIPLE <= tw <= 4096 and PAD_MULTIPLE <= th <= 4096):
            raise UsageError(f"--tile sides must be in [{PAD_MULTIPLE}, 4096], got {args.tile!r}")
        tile = (tw, th)
    overlap = DEFAULT_OVERLAP if args.overlap is None else args.overlap
    if not 0 <= overlap < min(tile):
        raise UsageError(f"--overlap must be in [0, {min(tile)}), got {overlap}")
    if args.max_detections < 1:
        raise UsageError("--max-detections must be >= 1")
    return tile, overlap, args.max_detections


def load_sets(args: argparse.Namespace, specs: list[str], images: list[str]) -> list:
    """models.labelled.LabelledSet per ``--data`` spec (errors are ModelError / UsageError)."""
    from models.labelled import load_labelled, parse_class_map

    if images and len(images) not in (1, len(specs)):
        raise UsageError(
            f"give --images once, or once per --data ({len(specs)}), not {len(images)} times"
        )
    finite_positive("--mpp", args.mpp)
    finite_positive("--altitude", args.altitude)
    if (args.altitude is None) != (args.hfov is None):
        raise UsageError("--altitude and --hfov go together (metres per pixel from the camera)")
    camera = (args.altitude, args.hfov) if args.altitude is not None else None
    class_map = parse_class_map(args.class_map)
    out = []
    for i, spec in enumerate(specs):
        folder = images[i] if len(images) == len(specs) else (images[0] if images else None)
        out.append(
            load_labelled(spec, folder, class_map, args.mpp, camera, class_attr=args.class_attr)
        )
    return out


def require_scale(sets: list) -> None:
    """One line for the first image with no metres per pixel (VIA, COCO without gsd)."""
    for s in sets:
        for item in s.images:
            if s.mpp is None and item.mpp is None and s.camera is None:
                raise UsageError(
                    f"{s.format}: {s.path.name}: image {item.filename} has no metres per "
                    "pixel: give --mpp, or --altitude and --hfov"
                )


def load_weights(path: str | None):
    """(model, meta) of detector weights (None: the shipped ones); bad files as one line."""
    from models.detector import load_detector

    try:
        return load_detector(path)
    except FileNotFoundError as exc:
        raise UsageError(f"detector weights not found: {exc.filename}") from None
    except (OSError, ValueError, KeyError, RuntimeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UsageError(f"cannot load detector weights {path}: {first}") from None


def configure(parser: argparse.ArgumentParser) -> None:
    add_data_arguments(parser, "labelled images to score")
    parser.add_argument(
        "--seeds", default=None, help="generated sequence seeds to score instead (e.g. 1000-1001)"
    )
    parser.add_argument(
        "--frames", type=int, default=30, help="frames per generated sequence (default 30)"
    )
    parser.add_argument(
        "--modes", default="normal", help="generated sequence modes (default normal)"
    )
    parser.add_argument(
        "--allow-training-seeds",
        action="store_true",
        help="allow generated seeds the weights were trained on",
    )
    parser.add_argument("--detector", default=None, help="detector weights (default: shipped)")
    parser.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="score threshold (default: the one stored with the weights)",
    )
    add_inference_arguments(parser)
    parser.add_argument(
        "--overlay",
        default=None,
        metavar="PNG",
        help="write labels and detections drawn over the first image to this PNG",
    )
    parser.add_argument(
        "--overlay-count",
        type=int,
        default=1,
        help="overlay this many images (PNG, PNG-2, ...; default 1)",
    )
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")


def overlay_paths(path: str, count: int) -> list[Path]:
    p = Path(path)
    return [p if i == 0 else p.with_name(f"{p.stem}-{i + 1}{p.suffix}") for i in range(count)]


def run(args: argparse.Namespace) -> int:
    if not args.data and not args.seeds:
        raise UsageError("give labelled images (--data FORMAT:PATH) or generated --seeds")
    if args.data and args.seeds:
        raise UsageError("give --data or --seeds, not both")
    if args.threshold is not None and not 0 < args.threshold < 1:
        raise UsageError("--threshold must be in (0, 1)")
    if args.overlay_count < 1 or args.threads < 1 or args.frames < 1:
        raise UsageError("--overlay-count, --threads and --frames must be >= 1")
    if args.overlay is not None and not Path(args.overlay).parent.is_dir():
        raise UsageError(f"--overlay: no such folder: {Path(args.overlay).parent}")
    tile, overlap, max_det = inference_settings(args)
    if args.data:
        data = load_sets(args, args.data, args.images)
        require_scale(data)
        source = {"labelled": [s.summary() for s in data]}
    else:
        from swarm_companion.commands.eval_perception import parse_seeds, training_seeds
        from swarm_companion.commands.train_detector import check_modes

        seeds, modes = parse_seeds(args.seeds), check_modes(args.modes)
    import torch

    torch.set_num_threads(args.threads)
    model, meta = load_weights(args.detector)
    if not args.data:
        seen = training_seeds(meta) & set(seeds)
        if seen and not args.allow_training_seeds:
            raise UsageError(
                f"seeds {sorted(seen)} were used in training; pick held-out seeds "
                "(or --allow-training-seeds)"
            )
        from sitl_harness.sequences import make_sequences

        data = make_sequences(seeds, args.frames, modes)
        source = {"generated": {"seeds": seeds, "modes": modes, "frames_per_sequence": args.frames}}
    from models.detector import model_mpp
    from models.detector_eval import evaluate

    result, overlays = evaluate(
        model,
        meta,
        data,
        args.threshold,
        max_det,
        tile,
        overlap,
        overlays=args.overlay_count if args.overlay else 0,
    )
    result.update(
        detector=args.detector or "shipped",
        model_mpp=model_mpp(meta),
        threshold_from="argument" if args.threshold is not None else "weights",
        tile=list(tile),
        overlap=overlap,
        max_detections=max_det,
        data=source,
    )
    written = []
    if args.overlay:
        import cv2

        for path, img in zip(overlay_paths(args.overlay, len(overlays)), overlays, strict=True):
            if not cv2.imwrite(str(path), img):
                raise UsageError(f"--overlay: cannot write {path}")
            written.append(str(path))
        result["overlays"] = written
    print(json.dumps(result, indent=2) if args.json else format_table(result))
    return 0


def format_table(result: dict) -> str:
    keys = [
        "precision",
        "recall",
        "class_accuracy",
        "damaged_recall",
        "damaged_precision",
        "tp",
        "fp",
        "fn",
        "damaged",
        "damaged_found",
    ]
    lines = [
        f"{result['images']} images, {result['buildings']} buildings, {result['detections']} "
        f"detections at threshold {result['threshold']} ({result['threshold_from']}), "
        f"model scale {result['model_mpp']} m/px",
        f"  {'metric':20s} {'IoU 0.5':>10s} {'centre-in-polygon':>18s}",
    ]
    for k in keys:
        lines.append(
            f"  {k:20s} {result['iou50'][k]!s:>10s} {result['centre_in_polygon'][k]!s:>18s}"
        )
    for path in result.get("overlays", []):
        lines.append(f"overlay: {path}")
    return "\n".join(lines)
