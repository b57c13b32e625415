"""`swarm-companion eval [coverage]`: Monte Carlo evaluation of coverage policies.

Draws random instances (or reads an instance file), runs every policy on the same
instances and prints mean / median / p90 completion time, the mean ratios to the max-min
bound, to the subset-3 bound and to the exact optimum, the fraction solved optimally and
the fraction finished within the step limit. Without arguments: 10 x 10, 5 agents,
5 points, 200 instances, every baseline.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING

from swarm_companion.errors import UsageError

if TYPE_CHECKING:
    from world.instances import InstanceSet
    from world.policies import Policy

log = logging.getLogger("companion.eval")

DEFAULT_GRID = 10


def add_instance_arguments(parser: argparse.ArgumentParser, count: int = 200) -> None:
    """The options that choose the instances (shared with `swarm-companion plot`)."""
    g = parser.add_argument_group("instances")
    g.add_argument(
        "--grid", type=int, metavar="N", help=f"square N x N grid (default {DEFAULT_GRID})"
    )
    g.add_argument("--rows", type=int, help="grid rows (with --cols, instead of --grid)")
    g.add_argument("--cols", type=int, help="grid columns (with --rows)")
    g.add_argument("--agents", type=int, help="agents per instance (default 5)")
    g.add_argument("--points", type=int, help="interest points per instance (default 5)")
    g.add_argument("--seed", type=int, default=0, help="random seed of the instances (default 0)")
    g.add_argument(
        "--count", type=int, default=count, help=f"number of random instances (default {count})"
    )
    g.add_argument("--max-steps", type=int, help="step limit per episode (default rows * cols)")
    g.add_argument(
        "--instances",
        type=Path,
        metavar="FILE",
        help="read instances from a JSON file (docs/world.md)",
    )


def configure(parser: argparse.ArgumentParser) -> None:
    add_instance_arguments(parser)
    parser.add_argument(
        "--policy",
        action="append",
        metavar="NAME",
        help="policy to evaluate, repeatable or comma-separated: random, greedy, insertion, "
        "bottleneck, ddqn:<name> or a checkpoint path (default: every baseline)",
    )
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures as JSON")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def grid_size(args: argparse.Namespace) -> tuple[int, int]:
    """(rows, cols) from --grid or --rows/--cols (default 10 x 10)."""
    if args.grid is not None and (args.rows is not None or args.cols is not None):
        raise UsageError("give either --grid or --rows/--cols, not both")
    if (args.rows is None) != (args.cols is None):
        raise UsageError("--rows and --cols go together")
    if args.rows is not None:
        return args.rows, args.cols
    size = DEFAULT_GRID if args.grid is None else args.grid
    return size, size


def instance_set(args: argparse.Namespace) -> InstanceSet:
    """The InstanceSet the instance options describe (UsageError on bad input)."""
    from world.core import WorldError, WorldSpec
    from world.instances import InstanceSet, load_instances

    try:
        if args.instances is not None:
            given = [
                f"--{k}"
                for k in ("grid", "rows", "cols", "agents", "points")
                if getattr(args, k) is not None
            ]
            if given:
                raise UsageError(
                    f"--instances sets the grid, agents and points; drop {', '.join(given)}"
                )
            return load_instances(args.instances, args.max_steps)
        rows, cols = grid_size(args)
        spec = WorldSpec(
            rows,
            cols,
            5 if args.agents is None else args.agents,
            5 if args.points is None else args.points,
            max_steps=args.max_steps,
        )
        return InstanceSet.random(spec, args.count, args.seed)
    except WorldError as exc:
        raise UsageError(str(exc)) from None


def policy_names(values: list[str] | None) -> list[str]:
    """Names from repeated / comma-separated --policy values (default: every baseline)."""
    from world.policies import BASELINES

    names: list[str] = []
    for value in values or [",".join(BASELINES)]:
        for name in value.split(","):
            if name.strip() and name.strip() not in names:
                names.append(name.strip())
    if not names:
        raise UsageError("--policy needs at least one name")
    return names


def make_policies(values: list[str] | None) -> list[Policy]:
    """The policies --policy names (UsageError for unknown names)."""
    from models.registry import make_policy

    return [make_policy(name) for name in policy_names(values)]


def run(args: argparse.Namespace) -> int:
    from world.core import WorldError
    from world.evaluate import evaluate, format_table

    iset = instance_set(args)
    policies = make_policies(args.policy)
    try:
        results = [evaluate(p, iset, progress=not args.no_progress) for p in policies]
    except WorldError as exc:
        raise UsageError(str(exc)) from None
    print(format_table(results))
    summaries = [r.summary() for r in results]
    if args.json is not None:
        try:
            args.json.write_text(json.dumps({"results": summaries}, indent=2) + "\n")
        except OSError as exc:
            raise UsageError(f"cannot write {args.json}: {exc.strerror or exc}") from None
    for s in summaries:
        keys = ("policy", "instances", "mean", "ratio_maxmin", "ratio_optimum")
        log.info(
            "evaluated",
            extra={k: round(s[k], 4) if isinstance(s[k], float) else s[k] for k in keys},
        )
    return 0
