"""`swarm-companion train policy`: Double-DQN training of the coverage policy.

    swarm-companion train policy --world 10x10:5:5 --out runs/ddqn10 --save models/weights/ddqn_10x10.pt
    swarm-companion train policy --out runs/ddqn10 --resume          # continue exactly
    swarm-companion train policy --guide optimum --demos 3000 --pretrain 3000 --margin 0.8

Every option of :class:`models.train_ddqn.Args` is a flag here. Progress goes to stderr
(tqdm); Ctrl-C saves a checkpoint and exits cleanly; the summary is printed as JSON.
"""

from __future__ import annotations

import argparse
import json


def configure(parser: argparse.ArgumentParser) -> None:
    from models.train_args import add_arguments  # torch-free: --help stays instant

    add_arguments(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from models.train_args import args_from_namespace
    from models.train_ddqn import train

    summary = train(args_from_namespace(args), progress=not args.quiet)
    print(json.dumps(summary, indent=2))
    return 130 if summary.get("interrupted") else 0
