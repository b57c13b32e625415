"""`swarm-companion reproduce`: regenerate the paper's Fig. 3 and Fig. 4 (docs/figures/).

    swarm-companion reproduce --figure 3 --budget 150000 --time-limit 600
    swarm-companion reproduce --figure 4 --budget 200000 --time-limit 900 --eval-every 10000 \
        --eval-instances 100 --eval-max-steps 60      # threshold: 1.5x the max-min bound
    swarm-companion reproduce --figure 4 --plot-only --budget 200000 ...   # re-plot existing runs

Runs the trainings one after another (progress on stderr, Ctrl-C stops the current one
with a checkpoint; running the command again resumes it), then writes the PNGs and a
JSON file with every plotted number. The JSON records the settings given on the command
line, so a --plot-only call should repeat the flags the runs were trained with.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from swarm_companion.errors import UsageError


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--figure", choices=["3", "4", "all"], default="all")
    parser.add_argument(
        "--runs", default="runs/reproduce", help="where the trainings live (default runs/reproduce)"
    )
    parser.add_argument(
        "--out", default="docs/figures", help="PNG + JSON output folder (default docs/figures)"
    )
    parser.add_argument(
        "--budget", type=int, default=150_000, help="experiences per training (default 150000)"
    )
    parser.add_argument(
        "--time-limit", type=float, default=600.0, help="seconds per training (default 600)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-instances", type=int, default=200)
    parser.add_argument(
        "--eval-every", type=int, default=25_000, help="experiences between evaluations"
    )
    parser.add_argument(
        "--eval-max-steps",
        type=int,
        default=None,
        help="step limit of evaluation episodes (default rows * cols)",
    )
    parser.add_argument(
        "--grids",
        type=int,
        nargs="+",
        default=[10, 12, 14],
        choices=[10, 12, 14],
        help="grid sizes to train and plot (default 10 12 14)",
    )
    parser.add_argument(
        "--threshold",
        type=float,
        default=1.5,
        help="Fig. 4 quality: mean ratio to the max-min bound at most this (default 1.5)",
    )
    parser.add_argument(
        "--fresh", action="store_true", help="retrain even where a finished run exists"
    )
    parser.add_argument(
        "--plot-only", action="store_true", help="plot existing runs, train nothing"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from models import reproduce

    if args.budget < 1 or args.time_limit < 0 or args.eval_instances < 1:
        raise UsageError("--budget and --eval-instances must be >= 1, --time-limit >= 0")
    runs, out = Path(args.runs), Path(args.out)
    if args.eval_every < 1:
        raise UsageError("--eval-every must be >= 1")
    base = reproduce.base_args(
        args.budget,
        args.time_limit,
        args.seed,
        args.eval_instances,
        args.eval_every,
        args.eval_max_steps,
    )
    grids = tuple(args.grids)
    if args.plot_only and not runs.is_dir():
        raise UsageError(f"--plot-only: no runs under {runs}")
    figs = {}
    if args.figure in ("3", "all"):
        figs["fig3"] = reproduce.figure3(
            runs, out, base, args.fresh, not args.quiet, grids, args.plot_only
        )
    if args.figure in ("4", "all"):
        figs["fig4"] = reproduce.figure4(
            runs,
            out,
            base,
            threshold=args.threshold,
            fresh=args.fresh,
            progress=not args.quiet,
            grids=grids,
            plot_only=args.plot_only,
        )
    print(json.dumps({k: str(out / f"{k}.json") for k in figs}, indent=2))
    return 0
