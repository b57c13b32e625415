"""`swarm-companion train detector`: train the building detector on generated sequences.

Writes the weights and their JSON metadata (data seeds, budget, the command, held-out
evaluation). Defaults reproduce the shipped models/weights/detector.pt.
"""

from __future__ import annotations

import argparse
import datetime as dt
import shlex
import sys

from swarm_companion.errors import UsageError

DEFAULT_OUT = "models/weights/detector.pt"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seeds", default="0-15", help="training sequence seeds (default 0-15)")
    parser.add_argument("--frames", type=int, default=30, help="frames per sequence (default 30)")
    parser.add_argument("--modes", default="low_fps,fast_turn",
                        help="sequence modes flown per seed (default low_fps,fast_turn)")
    parser.add_argument("--steps", type=int, default=600,
                        help="optimiser steps (default 600; 0 with --init: only re-pick the "
                             "threshold and re-evaluate)")
    parser.add_argument("--crop", default="160x128",
                        help="training crop WxH of the 320x240 network input (default 160x128)")
    parser.add_argument("--batch", type=int, default=8, help="batch size (default 8)")
    parser.add_argument("--lr", type=float, default=3e-3, help="peak learning rate (default 3e-3)")
    parser.add_argument("--threshold", default="auto",
                        help="detection threshold stored with the weights, or auto: the best F1 "
                             "(IoU 0.5) on --val-seeds (default auto)")
    parser.add_argument("--val-seeds", default="900-901",
                        help="validation seeds for --threshold auto (default 900-901)")
    parser.add_argument("--init", default=None,
                        help="start from these detector weights (continue training) instead of scratch")
    parser.add_argument("--eval-seeds", default="1000-1001",
                        help="held-out seeds for the evaluation in the metadata (default 1000-1001)")
    parser.add_argument("--out", default=DEFAULT_OUT, help=f"weights file (default {DEFAULT_OUT})")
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
    from swarm_companion.commands.eval_perception import parse_seeds

    seeds, eval_seeds = parse_seeds(args.seeds), parse_seeds(args.eval_seeds)
    val_seeds = parse_seeds(args.val_seeds)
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
    if args.steps < (0 if args.init else 1) or args.batch < 1 or args.frames < 1 \
            or not 0 < (threshold or 0.5) < 1:
        raise UsageError("--steps (0 only with --init), --batch, --frames must be >= 1 "
                         "and --threshold in (0, 1)")
    import numpy as np
    import torch

    from models.detector import load_detector, save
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
        model, stats = train_detector(train, steps=args.steps, batch=args.batch,
                                      input_size=input_size, crop=crop, lr=args.lr, seed=args.seed,
                                      model=init)
        del train
    if threshold is None:
        val = make_sequences(val_seeds, args.frames, ("normal",))
        f1 = {}
        for th in np.arange(0.1, 0.55, 0.05).round(2):
            r = evaluate_detector(model, val, input_size, float(th))
            f1[float(th)] = 2 * r["precision"] * r["recall"] / max(r["precision"] + r["recall"], 1e-9)
        threshold = max(f1, key=f1.get)
        del val
    held_out = make_sequences(eval_seeds, args.frames, ("normal",))
    evaluation = evaluate_detector(model, held_out, input_size, threshold)
    meta = {
        "model": "CenterNet-style detector (models/detector.py)",
        "arch": {"widths": list(model.widths), "neck": model.neck},
        "classes": ["healthy", "damaged"], "input_size": list(input_size),
        "threshold": threshold,
        "threshold_from": "argument" if args.threshold != "auto" else
                          {"rule": "best F1 at IoU 0.5", "val_seeds": val_seeds},
        "data": {"generator": "sitl_harness.sequences.generate_sequence", "seeds": seeds,
                 "modes": modes, "frames_per_sequence": args.frames},
        "budget": stats, "command": command_line(),
        "continued_from": init_meta and {"budget": init_meta.get("budget"),
                                         "command": init_meta.get("command"),
                                         "continued_from": init_meta.get("continued_from")},
        "evaluation": {"seeds": eval_seeds, "mode": "normal", "frames_per_sequence": args.frames,
                       **{k: round(v, 4) if isinstance(v, float) else v for k, v in evaluation.items()}},
        "trained": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "torch": torch.__version__,
    }
    save(model, args.out, meta)
    print(f"wrote {args.out}: held-out precision {evaluation['precision']:.3f} "
          f"recall {evaluation['recall']:.3f} class accuracy {evaluation['class_accuracy']:.3f} "
          f"({stats['wall_s']} s training)")
    return 0
