"""`swarm-companion train detector`: train the building detector on generated sequences.

Writes the weights and their JSON metadata (data seeds, budget, the command, held-out
evaluation). Defaults reproduce the shipped models/weights/detector.pt.
"""

from __future__ import annotations

import argparse
import datetime as dt
import shlex
import sys

from companion.errors import UsageError

DEFAULT_OUT = "models/weights/detector.pt"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seeds", default="0-15", help="training sequence seeds (default 0-15)")
    parser.add_argument("--frames", type=int, default=30, help="frames per sequence (default 30)")
    parser.add_argument("--modes", default="low_fps,fast_turn",
                        help="sequence modes flown per seed (default low_fps,fast_turn)")
    parser.add_argument("--steps", type=int, default=600, help="optimiser steps (default 600)")
    parser.add_argument("--crop", default="160x128",
                        help="training crop WxH of the 320x240 network input (default 160x128)")
    parser.add_argument("--batch", type=int, default=8, help="batch size (default 8)")
    parser.add_argument("--lr", type=float, default=3e-3, help="peak learning rate (default 3e-3)")
    parser.add_argument("--threshold", type=float, default=0.3,
                        help="detection threshold stored with the weights (default 0.3)")
    parser.add_argument("--eval-seeds", default="1000-1001",
                        help="held-out seeds for the evaluation in the metadata (default 1000-1001)")
    parser.add_argument("--out", default=DEFAULT_OUT, help=f"weights file (default {DEFAULT_OUT})")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="training RNG seed (default 0)")


def command_line() -> str:
    """How this process was started, as a `swarm-companion ...` line."""
    return "swarm-companion " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def check_modes(text: str) -> list[str]:
    from companion.commands.eval_perception import MODES

    modes = [m.strip() for m in text.split(",") if m.strip()]
    if not modes or any(m not in MODES for m in modes):
        raise UsageError(f"--modes: choose from {', '.join(MODES)}")
    return modes


def run(args: argparse.Namespace) -> int:
    from companion.commands.eval_perception import parse_seeds

    seeds, eval_seeds = parse_seeds(args.seeds), parse_seeds(args.eval_seeds)
    modes = check_modes(args.modes)
    if set(seeds) & set(eval_seeds):
        raise UsageError("--seeds and --eval-seeds overlap: the evaluation must be held out")
    try:
        crop = tuple(int(v) for v in args.crop.lower().split("x"))
        if len(crop) != 2 or not (16 <= crop[0] <= 320 and 16 <= crop[1] <= 240):
            raise ValueError
    except ValueError:
        raise UsageError(f"--crop must be WxH within 320x240, got {args.crop!r}") from None
    if args.steps < 1 or args.batch < 1 or args.frames < 1 or not 0 < args.threshold < 1:
        raise UsageError("--steps, --batch, --frames must be >= 1 and --threshold in (0, 1)")
    import torch

    from models.detector import save
    from models.perception_train import evaluate_detector, make_sequences, train_detector

    torch.set_num_threads(args.threads)
    input_size = (320, 240)
    train = make_sequences(seeds, args.frames, modes)
    model, stats = train_detector(train, steps=args.steps, batch=args.batch, input_size=input_size,
                                  crop=crop, lr=args.lr, seed=args.seed)
    del train
    held_out = make_sequences(eval_seeds, args.frames, ("normal",))
    evaluation = evaluate_detector(model, held_out, input_size, args.threshold)
    meta = {
        "model": "CenterNet-style detector (models/detector.py)",
        "arch": {"widths": list(model.widths), "neck": model.neck},
        "classes": ["healthy", "damaged"], "input_size": list(input_size),
        "threshold": args.threshold,
        "data": {"generator": "sitl_harness.sequences.generate_sequence", "seeds": seeds,
                 "modes": modes, "frames_per_sequence": args.frames},
        "budget": stats, "command": command_line(),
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
