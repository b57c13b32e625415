"""`swarm-companion train dan`: train the Deep Affinity Network head on generated sequences.

The detector's backbone is frozen (its weights are read, not changed). Writes the DAN
weights and their JSON metadata (data seeds, budget, the command, the tracker settings
and a held-out MOT evaluation, DAN vs SORT). Defaults reproduce models/weights/dan.pt.
"""

from __future__ import annotations

import argparse
import datetime as dt

from swarm_companion.errors import UsageError

DEFAULT_OUT = "models/weights/dan.pt"
# Tracker settings stored with the weights; chosen on validation seeds 900-905 (all three
# modes, 100 frames) with the round-5 weights, each tracker for its best MOTA
# (docs/perception.md).
TRACKER = {"memory": 5, "match_threshold": 0.3, "min_hits": 1, "max_misses": 40, "max_shift": 4.0}
SORT = {"iou_threshold": 0.1, "min_hits": 1, "max_misses": 5}


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--detector", default=None, help="detector weights (default: shipped)")
    parser.add_argument("--seeds", default="0-7", help="training sequence seeds (default 0-7)")
    parser.add_argument("--frames", type=int, default=50, help="frames per sequence (default 50)")
    parser.add_argument(
        "--modes",
        default="normal,low_fps,fast_turn",
        help="sequence modes flown per seed (default normal,low_fps,fast_turn)",
    )
    parser.add_argument("--steps", type=int, default=1000, help="optimiser steps (default 1000)")
    parser.add_argument("--pairs", type=int, default=8, help="frame pairs per step (default 8)")
    parser.add_argument(
        "--max-gap", type=int, default=8, help="frame pairs are 1..N frames apart (default 8)"
    )
    parser.add_argument("--lr", type=float, default=2e-3, help="learning rate (default 2e-3)")
    parser.add_argument(
        "--eval-seeds",
        default="1000-1001",
        help="held-out seeds for the evaluation in the metadata (default 1000-1001)",
    )
    parser.add_argument(
        "--eval-frames", type=int, default=60, help="frames per held-out sequence (default 60)"
    )
    parser.add_argument("--out", default=DEFAULT_OUT, help=f"weights file (default {DEFAULT_OUT})")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="training RNG seed (default 0)")


def run(args: argparse.Namespace) -> int:
    from swarm_companion.commands.eval_perception import MODES, parse_seeds
    from swarm_companion.commands.train_detector import check_modes, command_line

    seeds, eval_seeds = parse_seeds(args.seeds), parse_seeds(args.eval_seeds)
    modes = check_modes(args.modes)
    if set(seeds) & set(eval_seeds):
        raise UsageError("--seeds and --eval-seeds overlap: the evaluation must be held out")
    if min(args.steps, args.pairs, args.max_gap, args.frames, args.eval_frames) < 1:
        raise UsageError("--steps, --pairs, --max-gap, --frames, --eval-frames must be >= 1")
    import torch

    from companion.perception import Pipeline
    from companion.perception_eval import evaluate
    from models.detector import WEIGHTS_DIR, backbone_fingerprint, load_detector, save
    from models.perception_train import train_dan
    from sitl_harness.sequences import make_sequences

    torch.set_num_threads(args.threads)
    try:
        detector, det_meta = load_detector(args.detector)
    except FileNotFoundError as exc:
        raise UsageError(f"detector weights not found: {exc.filename}") from None
    input_size = tuple(det_meta["input_size"])
    train = make_sequences(seeds, args.frames, modes)
    model, stats = train_dan(
        detector,
        train,
        steps=args.steps,
        pairs=args.pairs,
        max_gap=args.max_gap,
        input_size=input_size,
        lr=args.lr,
        seed=args.seed,
    )
    del train
    meta = {
        "model": "Deep Affinity Network head (models/dan.py) on the frozen detector backbone",
        "arch": {
            "channels": list(model.channels),
            "part_dim": model.compress[0].out_features,
            "feat_dim": model.feat_dim,
            "hidden": model.estimator[0].out_features,
        },
        "detector": str(args.detector or WEIGHTS_DIR / "detector.pt"),
        # what the runtime checks the deployed detector against (models.dan.check_dan_detector)
        "detector_backbone": backbone_fingerprint(detector),
        "tracker": TRACKER,
        "sort": SORT,
        "data": {
            "generator": "sitl_harness.sequences.generate_sequence",
            "seeds": seeds,
            "modes": modes,
            "frames_per_sequence": args.frames,
        },
        "budget": stats,
        "command": command_line(),
        "trained": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "torch": torch.__version__,
    }
    save(model, args.out, meta)  # evaluation below loads it back the way the runtime does
    pipeline = Pipeline(args.detector, args.out, threads=None)
    result = evaluate(pipeline, make_sequences(eval_seeds, args.eval_frames, MODES))
    meta["evaluation"] = {"seeds": eval_seeds, "frames_per_sequence": args.eval_frames, **result}
    save(model, args.out, meta)
    for mode, per in result["settings"].items():
        print(
            f"{mode:10s} DAN mota {per['dan']['mota']:.3f} idf1 {per['dan']['idf1']:.3f} "
            f"idsw {per['dan']['id_switches']} | SORT mota {per['sort']['mota']:.3f} "
            f"idf1 {per['sort']['idf1']:.3f} idsw {per['sort']['id_switches']}"
        )
    print(f"wrote {args.out} ({stats['wall_s']} s training)")
    return 0
