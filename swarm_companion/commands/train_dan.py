"""`swarm-companion train dan`: train the Deep Affinity Network head on generated sequences
and labelled stills.

The detector's backbone is frozen (its weights are read, not changed). Writes the DAN
weights and their JSON metadata (data seeds, labelled data with its provenance, budget,
the command, the tracker settings and a held-out MOT evaluation, DAN vs SORT). Defaults
reproduce models/weights/dan.pt.

``--data FORMAT:PATH`` (the specs, class mapping and scale options of `train detector`):
each labelled still gives ``--still-pairs`` pairs of views, the second moved by a random
shift / zoom / rotation, boxes moved with it and clipped at the view's edge, some objects
left out of one view (models.perception_train.still_pairs), at the detector's metres per
pixel. Generated sequences are mixed in with ``--seeds``; ``--still-share`` of the training
pairs then come from the stills. ``--data`` writes to runs/dan/dan.pt by default, never
over the shipped weights.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt

from swarm_companion.errors import UsageError

DEFAULT_OUT = "models/weights/dan.pt"
DEFAULT_OUT_LABELLED = "runs/dan/dan.pt"  # --data never overwrites the shipped weights by default
# Tracker settings stored with the weights; chosen on validation seeds 900-905 (all three
# modes, 100 frames) with the round-5 weights, each tracker for its best MOTA
# (docs/perception.md).
TRACKER = {"memory": 5, "match_threshold": 0.3, "min_hits": 1, "max_misses": 40, "max_shift": 4.0}
SORT = {"iou_threshold": 0.1, "min_hits": 1, "max_misses": 5}


def configure(parser: argparse.ArgumentParser) -> None:
    from swarm_companion.commands.eval_detector import add_data_arguments
    from swarm_companion.commands.eval_perception import add_style_argument

    parser.add_argument("--detector", default=None, help="detector weights (default: shipped)")
    add_data_arguments(parser, "labelled stills to make view pairs of")
    parser.add_argument(
        "--still-pairs",
        type=int,
        default=16,
        help="with --data: view pairs drawn per still (default 16)",
    )
    parser.add_argument(
        "--still-share",
        type=float,
        default=0.5,
        help="with --data and --seeds: share of the training pairs from stills (default 0.5)",
    )
    parser.add_argument(
        "--jitter",
        type=float,
        default=0.2,
        help="with --data: photometric jitter of each view, as train detector's (default 0.2)",
    )
    parser.add_argument(
        "--seeds",
        default=None,
        help="training sequence seeds (default 0-7; none with --data unless given)",
    )
    add_style_argument(parser, "of the training sequences (the evaluation's stay plain)")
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
        help="held-out seeds for the evaluation in the metadata, or none (default 1000-1001)",
    )
    parser.add_argument(
        "--eval-frames", type=int, default=60, help="frames per held-out sequence (default 60)"
    )
    parser.add_argument(
        "--out",
        default=None,
        help=f"weights file (default {DEFAULT_OUT}; with --data {DEFAULT_OUT_LABELLED})",
    )
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="training RNG seed (default 0)")


def run(args: argparse.Namespace) -> int:
    from swarm_companion.commands.eval_detector import load_sets, require_scale
    from swarm_companion.commands.eval_perception import MODES, parse_seeds, parse_style
    from swarm_companion.commands.train_detector import check_modes, command_line

    seeds = parse_seeds(args.seeds or "0-7") if args.seeds or not args.data else []
    no_eval = args.eval_seeds.strip().lower() == "none"
    eval_seeds = [] if no_eval else parse_seeds(args.eval_seeds)
    modes = check_modes(args.modes)
    style = parse_style(args.style)
    if set(seeds) & set(eval_seeds):
        raise UsageError("--seeds and --eval-seeds overlap: the evaluation must be held out")
    if min(args.steps, args.pairs, args.max_gap, args.frames, args.eval_frames) < 1:
        raise UsageError("--steps, --pairs, --max-gap, --frames, --eval-frames must be >= 1")
    if args.still_pairs < 1 or not 0 <= args.still_share <= 1 or not 0 <= args.jitter < 1:
        raise UsageError("--still-pairs must be >= 1, --still-share in [0, 1], --jitter in [0, 1)")
    sets = load_sets(args, args.data, args.images) if args.data else []
    require_scale(sets)
    args.out = args.out or (DEFAULT_OUT_LABELLED if sets else DEFAULT_OUT)
    import torch

    from companion.perception import Pipeline
    from companion.perception_eval import evaluate
    from models.detector import WEIGHTS_DIR, backbone_fingerprint, load_detector, model_mpp, save
    from models.perception_train import StillMotion, train_dan
    from sitl_harness.sequences import make_sequences

    torch.set_num_threads(args.threads)
    try:
        detector, det_meta = load_detector(args.detector)
    except FileNotFoundError as exc:
        raise UsageError(f"detector weights not found: {exc.filename}") from None
    input_size = tuple(det_meta["input_size"])
    mpp = model_mpp(det_meta)
    motion = StillMotion()
    train = make_sequences(seeds, args.frames, modes, style=style) if seeds else []
    try:
        model, stats = train_dan(
            detector,
            train,
            steps=args.steps,
            pairs=args.pairs,
            max_gap=args.max_gap,
            input_size=input_size,
            lr=args.lr,
            seed=args.seed,
            stills=sets or None,
            pairs_per_still=args.still_pairs,
            still_share=args.still_share if sets and seeds else None,
            model_mpp=mpp,
            motion=motion,
            jitter=args.jitter,
        )
    except ValueError as exc:
        raise UsageError(f"train dan: {exc}") from None
    del train
    data = {
        "generator": "sitl_harness.sequences.generate_sequence",
        "seeds": seeds,
        "modes": modes if seeds else [],
        "frames_per_sequence": args.frames if seeds else None,
        **({"style": style} if style is not None else {}),
    }
    if sets:
        data["labelled"] = [s.summary() for s in sets]  # with the MANIFEST provenance
        data["stills"] = {
            "rule": "models.perception_train.still_pairs",
            "pairs_per_still": args.still_pairs,
            "motion": dataclasses.asdict(motion),
            "jitter": args.jitter,
            "model_mpp": mpp,
        }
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
        "data": data,
        "budget": stats,
        "command": command_line(),
        "trained": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "torch": torch.__version__,
    }
    save(model, args.out, meta)  # evaluation below loads it back the way the runtime does
    if not eval_seeds:
        print(f"wrote {args.out} ({stats['wall_s']} s training; no held-out evaluation)")
        return 0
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
