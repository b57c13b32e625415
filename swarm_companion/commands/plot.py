"""`swarm-companion plot`: PNG plots of the coverage world.

swarm-companion plot episode [--grid 10 --agents 5 --points 5 --seed 0 --index 0]
                             [--policy greedy] [--panels 4] [--out episode.png]
swarm-companion plot bounds  [--grids 10,12,14 --agents 5 --points 5 --count 200]
                             [--policy greedy,insertion,bottleneck] [--out bounds.png]
swarm-companion plot bounds  --from figures.json [--from more.json] [--out bounds.png]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from swarm_companion.commands.eval_coverage import (
    add_instance_arguments,
    instance_set,
    make_policies,
)
from swarm_companion.errors import UsageError

PLOT_POLICIES = "greedy,insertion,bottleneck"


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="kind", metavar="KIND")
    sub.required = True
    ep = sub.add_parser(
        "episode", help="one episode's trajectories (paper Fig. 2) and an optimal plan"
    )
    add_instance_arguments(ep, count=1)
    ep.add_argument("--index", type=int, default=0, help="which instance of the set (default 0)")
    ep.add_argument("--policy", default="greedy", help="policy to play (default greedy)")
    ep.add_argument("--panels", type=int, default=4, help="number of snapshots (default 4)")
    ep.add_argument(
        "--out", type=Path, default=Path("episode.png"), help="PNG to write (default episode.png)"
    )
    bd = sub.add_parser("bounds", help="mean completion time vs bounds and optimum per grid size")
    bd.add_argument(
        "--grids", default="10,12,14", help="square grid sizes, comma-separated (default 10,12,14)"
    )
    bd.add_argument("--agents", type=int, default=5, help="agents (default 5)")
    bd.add_argument("--points", type=int, default=5, help="interest points (default 5)")
    bd.add_argument("--count", type=int, default=200, help="instances per grid (default 200)")
    bd.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    bd.add_argument(
        "--policy",
        action="append",
        help=f"policies, repeatable or comma-separated (default {PLOT_POLICIES})",
    )
    bd.add_argument(
        "--from",
        dest="sources",
        type=Path,
        action="append",
        metavar="JSON",
        help="plot figures from `eval --json` (or bench_world --json) files instead of "
        "evaluating (--policy then filters them)",
    )
    bd.add_argument(
        "--out", type=Path, default=Path("bounds.png"), help="PNG to write (default bounds.png)"
    )
    bd.add_argument("--no-progress", action="store_true", help="no progress bar")


def _episode(args: argparse.Namespace) -> int:
    from world.plots import plot_policy_episode

    if args.index < 0:
        raise UsageError(f"--index must be >= 0, got {args.index}")
    if args.instances is None:
        args.count = max(args.count, args.index + 1)
    iset = instance_set(args)
    if args.index >= len(iset):
        raise UsageError(f"--index {args.index} is past the {len(iset)} instances")
    if args.panels < 1:
        raise UsageError(f"--panels must be at least 1, got {args.panels}")
    (policy,) = make_policies([args.policy])
    path, traj = plot_policy_episode(
        policy, iset.instance(args.index), args.out, args.panels, iset.spec.max_steps
    )
    print(f"wrote {path} ({policy.name}: completion {traj.completion})")
    return 0


_NEEDED = (
    "policy",
    "rows",
    "cols",
    "agents",
    "points",
    "instances",
    "mean",
    "mean_maxmin",
    "mean_tight",
    "mean_optimum",
)


def _read_summaries(paths: list[Path]) -> list[dict]:
    """Summaries from `eval --json` files ({"results": [...]}) or bench JSON ({"eval": [...]})."""
    out: list[dict] = []
    for path in paths:
        try:
            doc = json.loads(path.read_text())
        except OSError as exc:
            raise UsageError(f"cannot read {path}: {exc.strerror or exc}") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise UsageError(f"{path}: not valid JSON: {exc}") from None
        rows = doc.get("results", doc.get("eval")) if isinstance(doc, dict) else None
        if not isinstance(rows, list) or not rows:
            raise UsageError(f"{path}: expected a 'results' (eval --json) or 'eval' (bench) list")
        for i, row in enumerate(rows):
            missing = [k for k in _NEEDED if not isinstance(row, dict) or k not in row]
            if missing:
                raise UsageError(f"{path}: entry {i} lacks {', '.join(missing)}")
        out += rows
    return out


def _bounds(args: argparse.Namespace) -> int:
    from world.core import WorldError, WorldSpec
    from world.evaluate import evaluate
    from world.instances import InstanceSet
    from world.plots import plot_completion_vs_bounds

    if args.sources:
        summaries = _read_summaries(args.sources)
        if args.policy:
            from swarm_companion.commands.eval_coverage import policy_names

            keep = set(policy_names(args.policy))
            summaries = [s for s in summaries if s["policy"] in keep]
            if not summaries:
                raise UsageError(f"no figures for {', '.join(sorted(keep))} in the --from files")
        print(f"wrote {plot_completion_vs_bounds(summaries, args.out)}")
        return 0
    try:
        grids = [int(g) for g in args.grids.split(",") if g.strip()]
    except ValueError:
        raise UsageError(f"--grids must be comma-separated integers, got {args.grids!r}") from None
    if not grids:
        raise UsageError("--grids needs at least one size")
    policies = make_policies(args.policy or [PLOT_POLICIES])
    summaries = []
    try:
        for g in grids:
            iset = InstanceSet.random(
                WorldSpec(g, g, args.agents, args.points), args.count, args.seed
            )
            summaries += [
                evaluate(p, iset, progress=not args.no_progress).summary() for p in policies
            ]
    except WorldError as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {plot_completion_vs_bounds(summaries, args.out)}")
    return 0


def run(args: argparse.Namespace) -> int:
    try:
        return _episode(args) if args.kind == "episode" else _bounds(args)
    except OSError as exc:
        raise UsageError(f"cannot write {args.out}: {exc.strerror or exc}") from None
