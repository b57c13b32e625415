"""`swarm-companion train detector`: train the building detector on generated sequences
or on labelled images of one's own.

Writes the weights and their JSON metadata (data, budget, the command, the model's metres
per pixel ``mpp``, the threshold and where it was chosen, evaluation). Without ``--data``
the defaults reproduce the shipped models/weights/detector.pt (generated seeds).

With ``--data FORMAT:PATH`` (VIA, COCO or xBD, see models/labelled.py and
docs/perception.md): fine-tuning starts from the shipped weights (``--init
shipped|scratch|PATH``) at their scale; images are resampled to it; crops around damaged
buildings balance the rare class (``--balance``); the threshold is the best F1 on the
validation images (``--val-split`` of the data, or ``--val FORMAT:PATH``) and is stored
with the weights, which `eval detector` and the runtime then use.
"""

from __future__ import annotations

import argparse
import datetime as dt
import shlex
import sys

from swarm_companion.errors import UsageError

DEFAULT_OUT = "models/weights/detector.pt"
DEFAULT_OUT_LABELLED = (
    "runs/detector/detector.pt"  # --data never overwrites the shipped weights by default
)


def configure(parser: argparse.ArgumentParser) -> None:
    from swarm_companion.commands.eval_detector import add_data_arguments, add_inference_arguments

    add_data_arguments(parser, "labelled training images")
    parser.add_argument(
        "--val",
        action="append",
        default=[],
        metavar="FORMAT:PATH",
        help="labelled validation images for the threshold (default: --val-split of --data)",
    )
    parser.add_argument(
        "--val-images",
        action="append",
        default=[],
        metavar="DIR",
        help="images folder of --val (once, or once per --val)",
    )
    parser.add_argument(
        "--val-split",
        type=float,
        default=None,
        help="share of the --data images held out for the threshold (default 0.2 without --val)",
    )
    parser.add_argument(
        "--balance",
        default="auto",
        help="probability of a training crop around a damaged building, or auto "
        "(0.5 when damaged buildings are under 25%% of the labels; default auto)",
    )
    parser.add_argument(
        "--jitter",
        type=float,
        default=0.0,
        help="with --data: photometric augmentation strength (brightness and colour "
        "factors in [1-J, 1+J], noise, transposed square crops; default 0: flips only)",
    )
    parser.add_argument(
        "--threshold-rule",
        choices=["iou50", "centre_in_polygon"],
        default="iou50",
        help="F1 the threshold is chosen for on labelled validation (default iou50)",
    )
    parser.add_argument(
        "--model-mpp",
        type=float,
        default=None,
        help="metres per pixel of a model trained from scratch (default: that of "
        "the generated data, 0.175)",
    )
    add_inference_arguments(parser)
    parser.add_argument(
        "--seeds",
        default=None,
        help="training sequence seeds (default 0-15; none with --data unless given)",
    )
    parser.add_argument("--frames", type=int, default=30, help="frames per sequence (default 30)")
    parser.add_argument(
        "--modes",
        default="low_fps,fast_turn",
        help="sequence modes flown per seed (default low_fps,fast_turn)",
    )
    parser.add_argument(
        "--steps",
        type=int,
        default=600,
        help="optimiser steps (default 600; 0 with --init: only re-pick the "
        "threshold and re-evaluate)",
    )
    parser.add_argument(
        "--crop",
        default=None,
        help="training crop WxH of the 320x240 network input (default 160x128; "
        "with --data, of the resampled images, default 256x256)",
    )
    parser.add_argument("--batch", type=int, default=8, help="batch size (default 8)")
    parser.add_argument("--lr", type=float, default=3e-3, help="peak learning rate (default 3e-3)")
    parser.add_argument(
        "--threshold",
        default="auto",
        help="detection threshold stored with the weights, or auto: the best F1 "
        "(IoU 0.5) on --val-seeds (default auto)",
    )
    parser.add_argument(
        "--val-seeds",
        default=None,
        help="validation seeds for --threshold auto without --data (default 900-901)",
    )
    parser.add_argument(
        "--init",
        default=None,
        help="shipped, scratch or a weights file to start from (default: scratch; "
        "shipped with --data)",
    )
    parser.add_argument(
        "--eval-seeds",
        default=None,
        help="held-out seeds for the evaluation in the metadata (default 1000-1001; "
        "none with --data unless given)",
    )
    parser.add_argument(
        "--out",
        default=None,
        help=f"weights file (default {DEFAULT_OUT}; with --data {DEFAULT_OUT_LABELLED})",
    )
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="training RNG seed (default 0)")


def command_line() -> str:
    """How this process was started, as a `swarm-companion ...` line."""
    return "swarm-companion " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def check_modes(text: str) -> list[str]:
    from swarm_companion.commands.eval_perception import MODES

    modes = [m.strip() for m in text.split(",") if m.strip()]
    if not modes or any(m not in MODES for m in modes):
        raise UsageError(f"--modes: choose from {', '.join(MODES)}")
    return modes


def run(args: argparse.Namespace) -> int:
    if args.data or args.val:
        return run_labelled(args)
    from swarm_companion.commands.eval_perception import parse_seeds

    args.crop = args.crop or "160x128"
    args.out = args.out or DEFAULT_OUT
    args.init = None if args.init == "scratch" else args.init
    if args.init == "shipped":
        from models.detector import WEIGHTS_DIR

        args.init = str(WEIGHTS_DIR / "detector.pt")
    seeds, eval_seeds = (
        parse_seeds(args.seeds or "0-15"),
        parse_seeds(args.eval_seeds or "1000-1001"),
    )
    val_seeds = parse_seeds(args.val_seeds or "900-901")
    modes = check_modes(args.modes)
    if set(seeds) & set(eval_seeds) or set(val_seeds) & (set(seeds) | set(eval_seeds)):
        raise UsageError("--seeds, --val-seeds and --eval-seeds must not overlap")
    try:
        threshold = None if args.threshold == "auto" else float(args.threshold)
    except ValueError:
        raise UsageError(f"--threshold must be a number or auto, got {args.threshold!r}") from None
    try:
        crop = tuple(int(v) for v in args.crop.lower().split("x"))
        if len(crop) != 2 or not (16 <= crop[0] <= 320 and 16 <= crop[1] <= 240):
            raise ValueError
    except ValueError:
        raise UsageError(f"--crop must be WxH within 320x240, got {args.crop!r}") from None
    if (
        args.steps < (0 if args.init else 1)
        or args.batch < 1
        or args.frames < 1
        or not 0 < (threshold or 0.5) < 1
    ):
        raise UsageError(
            "--steps (0 only with --init), --batch, --frames must be >= 1 and --threshold in (0, 1)"
        )
    import numpy as np
    import torch

    from models.detector import GENERATED_MPP, load_detector, save
    from models.perception_train import evaluate_detector, train_detector
    from sitl_harness.sequences import make_sequences

    torch.set_num_threads(args.threads)
    input_size = (320, 240)
    init, init_meta = None, None
    if args.init:
        try:
            init, init_meta = load_detector(args.init)
        except FileNotFoundError as exc:
            raise UsageError(f"--init weights not found: {exc.filename}") from None
        init.train()
    if args.steps == 0:  # --init --steps 0: keep the weights, re-pick the threshold, re-evaluate
        model, stats = init.eval(), {"steps": 0, "wall_s": 0.0}
    else:
        train = make_sequences(seeds, args.frames, modes)
        model, stats = train_detector(
            train,
            steps=args.steps,
            batch=args.batch,
            input_size=input_size,
            crop=crop,
            lr=args.lr,
            seed=args.seed,
            model=init,
        )
        del train
    if threshold is None:
        val = make_sequences(val_seeds, args.frames, ("normal",))
        f1 = {}
        for th in np.arange(0.1, 0.55, 0.05).round(2):
            r = evaluate_detector(model, val, input_size, float(th))
            f1[float(th)] = (
                2 * r["precision"] * r["recall"] / max(r["precision"] + r["recall"], 1e-9)
            )
        threshold = max(f1, key=f1.get)
        del val
    held_out = make_sequences(eval_seeds, args.frames, ("normal",))
    evaluation = evaluate_detector(model, held_out, input_size, threshold)
    meta = {
        "model": "CenterNet-style detector (models/detector.py)",
        "arch": {"widths": list(model.widths), "neck": model.neck},
        "classes": ["healthy", "damaged"],
        "input_size": list(input_size),
        "mpp": GENERATED_MPP,
        "threshold": threshold,
        "threshold_from": "argument"
        if args.threshold != "auto"
        else {"rule": "best F1 at IoU 0.5", "val_seeds": val_seeds},
        "data": {
            "generator": "sitl_harness.sequences.generate_sequence",
            "seeds": seeds,
            "modes": modes,
            "frames_per_sequence": args.frames,
        },
        "budget": stats,
        "command": command_line(),
        "continued_from": init_meta
        and {
            "budget": init_meta.get("budget"),
            "command": init_meta.get("command"),
            "continued_from": init_meta.get("continued_from"),
        },
        "evaluation": {
            "seeds": eval_seeds,
            "mode": "normal",
            "frames_per_sequence": args.frames,
            **{k: round(v, 4) if isinstance(v, float) else v for k, v in evaluation.items()},
        },
        "trained": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "torch": torch.__version__,
    }
    save(model, args.out, meta)
    print(
        f"wrote {args.out}: held-out precision {evaluation['precision']:.3f} "
        f"recall {evaluation['recall']:.3f} class accuracy {evaluation['class_accuracy']:.3f} "
        f"({stats['wall_s']} s training)"
    )
    return 0


def _init(args: argparse.Namespace):
    """(model in train mode, its metadata or None, the init's name) for --init."""
    from models.detector import WEIGHTS_DIR, Detector
    from swarm_companion.commands.eval_detector import load_weights

    init = args.init or "shipped"
    if init == "scratch":
        return Detector(), None, "scratch"
    path = str(WEIGHTS_DIR / "detector.pt") if init == "shipped" else init
    model, meta = load_weights(path)
    model.train()
    return model, meta, init


def run_labelled(args: argparse.Namespace) -> int:
    """`train detector --data ...`: fine-tune on labelled images (module docstring)."""
    from swarm_companion.commands.eval_detector import (
        finite_positive,
        inference_settings,
        load_sets,
        require_scale,
    )
    from swarm_companion.commands.eval_perception import parse_seeds

    if not args.data:
        raise UsageError("--val needs training images (--data FORMAT:PATH)")
    if args.val_seeds:
        raise UsageError("--val-seeds is for generated data; with --data use --val-split or --val")
    if args.val and args.val_split is not None:
        raise UsageError("give --val or --val-split, not both")
    val_split = 0.2 if args.val_split is None and not args.val else args.val_split
    if val_split is not None and not 0 < val_split < 1:
        raise UsageError(f"--val-split must be in (0, 1), got {val_split}")
    try:
        threshold = None if args.threshold == "auto" else float(args.threshold)
    except ValueError:
        raise UsageError(f"--threshold must be a number or auto, got {args.threshold!r}") from None
    if threshold is not None and not 0 < threshold < 1:
        raise UsageError("--threshold must be in (0, 1)")
    try:
        balance = args.balance if args.balance == "auto" else float(args.balance)
    except ValueError:
        raise UsageError(f"--balance must be a probability or auto, got {args.balance!r}") from None
    if balance != "auto" and not 0 <= balance <= 1:
        raise UsageError(f"--balance must be in [0, 1] or auto, got {args.balance}")
    try:
        crop = tuple(int(v) for v in (args.crop or "256x256").lower().split("x"))
        if len(crop) != 2 or not (16 <= crop[0] <= 1024 and 16 <= crop[1] <= 1024):
            raise ValueError
    except ValueError:
        raise UsageError(f"--crop must be WxH within 1024x1024, got {args.crop!r}") from None
    if args.steps < 0 or args.batch < 1 or args.frames < 1 or args.threads < 1:
        raise UsageError("--steps must be >= 0, --batch, --frames and --threads >= 1")
    if not 0 <= args.jitter < 1:
        raise UsageError(f"--jitter must be in [0, 1), got {args.jitter}")
    finite_positive("--model-mpp", args.model_mpp)
    args.out = args.out or DEFAULT_OUT_LABELLED
    tile, overlap, max_det = inference_settings(args)
    sets = load_sets(args, args.data, args.images)
    val_sets = load_sets(args, args.val, args.val_images) if args.val else []
    require_scale(sets + val_sets)
    if val_split is not None:
        pairs = [s.split(val_split, args.seed) for s in sets]
        sets, val_sets = [p[0] for p in pairs], [p[1] for p in pairs]
    seeds = parse_seeds(args.seeds) if args.seeds else []
    eval_seeds = parse_seeds(args.eval_seeds) if args.eval_seeds else []
    if set(seeds) & set(eval_seeds):
        raise UsageError("--seeds and --eval-seeds must not overlap")
    modes = check_modes(args.modes) if seeds or eval_seeds else []

    import torch

    from models.detector import GENERATED_MPP, model_mpp, save
    from models.detector_eval import select_threshold
    from models.perception_train import evaluate_detector, train_detector

    torch.set_num_threads(args.threads)
    model, init_meta, init_name = _init(args)
    if (
        init_meta is not None
        and args.model_mpp is not None
        and abs(args.model_mpp - model_mpp(init_meta)) > 1e-9
    ):
        raise UsageError(
            f"--model-mpp {args.model_mpp}: the --init weights work at "
            f"{model_mpp(init_meta)} m/px (a model's scale is fixed by its weights)"
        )
    mpp = model_mpp(init_meta) if init_meta is not None else (args.model_mpp or GENERATED_MPP)
    input_size = tuple(init_meta.get("input_size", (320, 240))) if init_meta else (320, 240)
    train_data: list = list(sets)
    if seeds:
        from sitl_harness.sequences import make_sequences

        train_data += make_sequences(seeds, args.frames, modes)
    if args.steps == 0:
        model.eval()
        stats = {"steps": 0, "wall_s": 0.0}
    else:
        try:
            model, stats = train_detector(
                train_data,
                steps=args.steps,
                batch=args.batch,
                input_size=input_size,
                crop=crop,
                lr=args.lr,
                seed=args.seed,
                model=model,
                model_mpp=mpp,
                damaged_p=balance,
                jitter=args.jitter,
            )
        except ValueError as exc:
            raise UsageError(f"train detector: {exc}") from None
    del train_data
    meta_now = {"mpp": mpp, "input_size": list(input_size)}
    if threshold is None:
        threshold, sweep = select_threshold(
            model,
            meta_now,
            val_sets,
            args.threshold_rule,
            max_detections=max_det,
            tile=tile,
            overlap=overlap,
        )
        threshold_from = {
            "rule": sweep["rule"],
            "validation": [s.summary() for s in val_sets],
            "split": val_split,
            "f1": sweep["f1"],
        }
        validation = sweep["at_threshold"]
    else:
        from models.detector_eval import evaluate

        threshold_from = "argument"
        validation, _ = evaluate(
            model,
            {**meta_now, "threshold": threshold},
            val_sets,
            max_detections=max_det,
            tile=tile,
            overlap=overlap,
        )
    evaluation = None
    if eval_seeds:
        from sitl_harness.sequences import make_sequences

        r = evaluate_detector(
            model, make_sequences(eval_seeds, args.frames, ("normal",)), input_size, threshold
        )
        evaluation = {
            "seeds": eval_seeds,
            "mode": "normal",
            "frames_per_sequence": args.frames,
            **{k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()},
        }
    meta = {
        "model": "CenterNet-style detector (models/detector.py)",
        "arch": {"widths": list(model.widths), "neck": model.neck},
        "classes": ["healthy", "damaged"],
        "input_size": list(input_size),
        "mpp": mpp,
        "threshold": threshold,
        "threshold_from": threshold_from,
        "inference": {"tile": list(tile), "overlap": overlap, "max_detections": max_det},
        "data": {
            "labelled": [s.summary() for s in sets],
            "seeds": seeds,
            "modes": modes,
            "frames_per_sequence": args.frames if seeds else None,
        },
        "init": init_name,
        "budget": stats,
        "command": command_line(),
        "continued_from": init_meta
        and {
            "budget": init_meta.get("budget"),
            "command": init_meta.get("command"),
            "continued_from": init_meta.get("continued_from"),
        },
        "validation": validation,
        "evaluation": evaluation,
        "trained": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "torch": torch.__version__,
    }
    save(model, args.out, meta)
    v = validation["iou50"], validation["centre_in_polygon"]
    print(
        f"wrote {args.out}: threshold {threshold} ({'validation' if threshold_from != 'argument' else 'argument'}); "
        f"validation precision/recall IoU 0.5 {v[0]['precision']:.3f}/{v[0]['recall']:.3f}, "
        f"centre-in-polygon {v[1]['precision']:.3f}/{v[1]['recall']:.3f}, damaged recall "
        f"{v[1]['damaged_recall']:.3f} ({stats['wall_s']} s training)"
    )
    return 0
