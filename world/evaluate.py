"""Monte Carlo evaluation of coverage policies against the bounds and the exact optimum.

    from world.evaluate import evaluate
    from world.instances import InstanceSet
    held_out = InstanceSet.random(WorldSpec(10, 10, 5, 5), 1000, seed=1)
    result = evaluate("greedy", held_out)      # or a Policy object
    result.summary()["ratio_optimum"]

Reusing one :class:`InstanceSet` across calls reuses its cached bounds and optimum (the
DDQN trainer's periodic held-out evaluation does this). Episodes that hit the step limit
count with the step limit as their completion time (a censored value: the true time is
longer) and are reported by ``finished_fraction``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from world.core import CoverageBatch, Instance, WorldError, WorldSpec
from world.instances import InstanceSet
from world.policies import Policy, make_baseline


class Progress(Protocol):
    """What :func:`run_episodes` reports to (a tqdm bar)."""

    def update(self, n: int, /) -> object: ...


def run_episodes(
    policy: Policy, batch: CoverageBatch, progress: Progress | None = None
) -> np.ndarray:
    """Play every episode of ``batch`` to the end with ``policy``; completion times (B,).

    -1 where an episode hit the step limit. ``progress``: a tqdm bar advanced per episode.
    """
    policy.reset(batch)
    finished = int(batch.done.sum())
    while not batch.done.all():
        for _ in range(batch.spec.n_agents):
            batch.move(policy.act(batch))
        if progress is not None:
            now = int(batch.done.sum())
            progress.update(now - finished)
            finished = now
    return batch.completion.copy()


def _ratio(completion: np.ndarray, reference: np.ndarray) -> float:
    ok = np.isfinite(reference)
    ref, c = reference[ok], completion[ok]
    return (
        float(np.mean(np.where(ref > 0, c / np.maximum(ref, 1), 1.0))) if ok.any() else float("nan")
    )


@dataclass(frozen=True, eq=False)
class EvalResult:
    """Per-instance completion times of one policy on an InstanceSet, and its summary."""

    policy: str
    instances: InstanceSet
    completion: np.ndarray  # (N,) float: completion time, the step limit where unfinished
    finished: np.ndarray  # (N,) bool

    def summary(self) -> dict[str, Any]:
        """The evaluation figures (what the table prints and ``--json`` writes)."""
        s, c = self.instances, self.completion
        opt = s.optimum
        spec = s.spec
        return {
            "policy": self.policy,
            "rows": spec.rows,
            "cols": spec.cols,
            "agents": spec.n_agents,
            "points": spec.n_points,
            "instances": len(c),
            "max_steps": spec.step_limit,
            "mean": float(c.mean()),
            "median": float(np.median(c)),
            "p90": float(np.percentile(c, 90)),
            "ratio_maxmin": _ratio(c, s.maxmin),
            "ratio_tight": _ratio(c, s.tight),
            "ratio_optimum": None if opt is None else _ratio(c, opt),
            "optimal_fraction": None if opt is None else float(np.mean(self.finished & (c == opt))),
            "finished_fraction": float(self.finished.mean()),
            "mean_maxmin": float(s.maxmin.mean()),
            "mean_tight": float(s.tight.mean()),
            "mean_optimum": None if opt is None else float(opt.mean()),
        }


def as_instance_set(
    instances: InstanceSet | Sequence[Instance] | tuple[WorldSpec, int, int],
) -> InstanceSet:
    """Accept an InstanceSet, a sequence of Instances, or ``(spec, count, seed)``."""
    if isinstance(instances, InstanceSet):
        return instances
    if isinstance(instances, tuple) and len(instances) == 3 and isinstance(instances[0], WorldSpec):
        spec, count, seed = instances
        return InstanceSet.random(spec, count, seed)
    return InstanceSet.from_instances(list(instances))


def evaluate(
    policy: Policy | str,
    instances: InstanceSet | Sequence[Instance] | tuple[WorldSpec, int, int],
    *,
    batch_size: int = 1000,
    progress: bool = False,
) -> EvalResult:
    """Run ``policy`` (an object or a baseline name) on every instance.

    ``progress``: show a tqdm bar on stderr. Ctrl-C stops it (KeyboardInterrupt).
    """
    iset = as_instance_set(instances)
    if isinstance(policy, str):
        policy = make_baseline(policy)
    if batch_size < 1:
        raise WorldError(f"batch_size must be at least 1, got {batch_size}")
    from tqdm import tqdm

    completion = np.empty(len(iset), dtype=np.int64)
    with tqdm(
        total=len(iset),
        desc=policy.name,
        unit="ep",
        file=sys.stderr,
        disable=not progress,
        leave=False,
    ) as bar:
        for lo in range(0, len(iset), batch_size):
            hi = min(len(iset), lo + batch_size)
            completion[lo:hi] = run_episodes(policy, iset.batch(lo, hi), bar)
    finished = completion >= 0
    times = np.where(finished, completion, iset.spec.step_limit).astype(np.float64)
    return EvalResult(policy.name, iset, times, finished)


def _fmt(value: float | None, pct: bool = False) -> str:
    if value is None:
        return "-"
    return f"{100 * value:.1f}%" if pct else f"{value:.2f}"


def format_table(results: Sequence[EvalResult]) -> str:
    """A plain-text table of summaries (one row per result), with the references above."""
    if not results:
        return ""
    head = results[0].summary()
    w = max(14, 2 + max(len(r.policy) for r in results))
    opt = head["mean_optimum"]
    lines = [
        f"{head['rows']}x{head['cols']} grid, {head['agents']} agents, {head['points']} points, "
        f"{head['instances']} instances, step limit {head['max_steps']}",
        f"mean max-min bound {head['mean_maxmin']:.2f}, subset-3 bound {head['mean_tight']:.2f}, "
        f"optimum {_fmt(opt)}",
        "",
        f"{'policy':<{w}}{'mean':>8}{'median':>8}{'p90':>8}{'/maxmin':>9}{'/tight':>8}{'/opt':>8}"
        f"{'optimal':>9}{'done':>8}",
    ]
    for r in results:
        s = r.summary()
        lines.append(
            f"{s['policy']:<{w}}{s['mean']:>8.2f}{s['median']:>8.1f}{s['p90']:>8.1f}"
            f"{s['ratio_maxmin']:>9.3f}{s['ratio_tight']:>8.3f}"
            f"{'-' if s['ratio_optimum'] is None else format(s['ratio_optimum'], '.3f'):>8}"
            f"{_fmt(s['optimal_fraction'], True):>9}{_fmt(s['finished_fraction'], True):>8}"
        )
    return "\n".join(lines)
