"""PNG plots of the coverage world (matplotlib, Agg; no display needed).

* :func:`plot_episode` - snapshots of one episode with the agents' trails, like the
  paper's Fig. 2: agents are circles, interest points triangles (red unvisited, green
  visited); a last panel shows an optimal plan (dashed routes) when it is computable.
* :func:`plot_completion_vs_bounds` - mean completion time of each policy against the
  mean max-min bound, subset-3 bound and exact optimum, per grid size (cf. Fig. 3).

Cells are drawn with columns along x and row 0 at the top, so ``up`` moves up.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from world.core import CoverageBatch, Instance, WorldError
from world.optimum import MAX_AGENTS, MAX_POINTS, OptimalPlan, optimal_plan
from world.policies import Policy


@dataclass(frozen=True)
class Trajectory:
    """One played episode: positions (T + 1, A, 2) after each time step (index 0 = start),
    the step in which each point was first visited (P,; -1 never) and the completion time
    (-1 if the step limit came first)."""

    instance: Instance
    positions: np.ndarray
    visited_at: np.ndarray
    completion: int


def record_episode(policy: Policy, instance: Instance, max_steps: int | None = None) -> Trajectory:
    """Play ``instance`` with ``policy`` and record where everyone was after each step."""
    batch = CoverageBatch.from_instances([instance], max_steps=max_steps)
    policy.reset(batch)
    positions = [batch.agents[0].copy()]
    visited_at = np.where(batch.visited[0], 0, -1)
    while not batch.done[0]:
        for _ in range(batch.spec.n_agents):
            batch.move(policy.act(batch))
        visited_at = np.where((visited_at < 0) & batch.visited[0], len(positions), visited_at)
        positions.append(batch.agents[0].copy())
    return Trajectory(instance, np.array(positions), visited_at, int(batch.completion[0]))


def _board(ax, inst: Instance) -> None:
    ax.set_xlim(-0.5, inst.cols - 0.5)
    ax.set_ylim(inst.rows - 0.5, -0.5)
    ax.set_xticks(np.arange(-0.5, inst.cols, 1), minor=True)
    ax.set_yticks(np.arange(-0.5, inst.rows, 1), minor=True)
    ax.grid(which="minor", color="0.85", linewidth=0.5)
    ax.tick_params(which="both", length=0, labelsize=6)
    ax.set_aspect("equal")
    if inst.blocked is not None and inst.blocked.any():
        ax.imshow(
            inst.blocked,
            cmap="Greys",
            alpha=0.5,
            vmin=0,
            vmax=1.5,
            extent=(-0.5, inst.cols - 0.5, inst.rows - 0.5, -0.5),
        )


def _points(ax, pts: np.ndarray, visited: np.ndarray) -> None:
    if len(pts):
        colours = np.where(visited, "tab:green", "tab:red")
        ax.scatter(pts[:, 1], pts[:, 0], marker="^", s=60, c=list(colours), zorder=3)


def plot_episode(
    trajectory: Trajectory,
    path: str | Path,
    panels: int = 4,
    plan: OptimalPlan | None = None,
    title: str = "",
) -> Path:
    """Write snapshots of ``trajectory`` (``panels`` of them, evenly from t = 0 to the end)
    and, when ``plan`` is given, a last panel with that plan. Returns the path."""
    from matplotlib.figure import Figure

    if panels < 1:
        raise WorldError(f"panels must be at least 1, got {panels}")
    inst = trajectory.instance
    pos = trajectory.positions
    end = len(pos) - 1
    steps = sorted(set(np.linspace(0, end, min(panels, end + 1)).round().astype(int).tolist()))
    n = len(steps) + (plan is not None)
    fig = Figure(figsize=(3.2 * n, 3.4))
    axes = fig.subplots(1, n, squeeze=False)[0]
    colours = [f"C{i % 10}" for i in range(len(inst.agents))]
    pts = np.array(inst.points, dtype=np.int64).reshape(-1, 2)
    for ax, t in zip(axes, steps, strict=False):
        _board(ax, inst)
        seen = (trajectory.visited_at >= 0) & (trajectory.visited_at <= t)
        _points(ax, pts, seen)
        for a, colour in enumerate(colours):
            ax.plot(pos[: t + 1, a, 1], pos[: t + 1, a, 0], color=colour, linewidth=1.5, alpha=0.8)
            ax.scatter(
                pos[t, a, 1], pos[t, a, 0], marker="o", s=70, color=colour, edgecolor="k", zorder=4
            )
        ax.set_title(f"t = {t}", fontsize=9)
    if plan is not None:
        ax = axes[-1]
        _board(ax, inst)
        _points(ax, pts, np.zeros(len(pts), dtype=bool))
        for a, colour in enumerate(colours):
            route = np.array([inst.agents[a], *plan.cells[a]], dtype=np.int64)
            ax.plot(route[:, 1], route[:, 0], "--", color=colour, linewidth=1.5)
            ax.scatter(
                route[0, 1], route[0, 0], marker="o", s=70, color=colour, edgecolor="k", zorder=4
            )
        ax.set_title(f"optimal visiting order: {plan.time} steps", fontsize=9)
    done = (
        f"completed in {trajectory.completion} steps"
        if trajectory.completion >= 0
        else "step limit reached"
    )
    fig.suptitle(f"{title} {done}".strip(), fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path


def plot_policy_episode(
    policy: Policy,
    instance: Instance,
    path: str | Path,
    panels: int = 4,
    max_steps: int | None = None,
) -> tuple[Path, Trajectory]:
    """Record ``policy`` on ``instance`` and plot it, with an optimal plan where computable."""
    trajectory = record_episode(policy, instance, max_steps)
    small = len(instance.points) <= MAX_POINTS and len(instance.agents) <= MAX_AGENTS
    plan = optimal_plan(instance) if small else None
    return plot_episode(trajectory, path, panels, plan, title=f"{policy.name}:"), trajectory


def plot_completion_vs_bounds(summaries: Sequence[dict], path: str | Path) -> Path:
    """Mean completion per policy against the mean bounds and optimum, per grid size.

    ``summaries``: :meth:`EvalResult.summary` dicts (several grid sizes and policies).
    """
    from matplotlib.figure import Figure

    if not summaries:
        raise WorldError("nothing to plot")
    grids = sorted({(s["rows"], s["cols"]) for s in summaries})
    x = np.arange(len(grids))
    labels = [f"{r}x{c}" for r, c in grids]
    fig = Figure(figsize=(6.4, 4.2))
    ax = fig.subplots()
    policies = list(dict.fromkeys(s["policy"] for s in summaries))
    for name in policies:
        by_grid = {(s["rows"], s["cols"]): s["mean"] for s in summaries if s["policy"] == name}
        ax.plot(x, [by_grid.get(g, np.nan) for g in grids], "o-", label=name)
    first = {(s["rows"], s["cols"]): s for s in reversed(summaries)}
    for key, label, style in (
        ("mean_optimum", "exact optimum", "k-"),
        ("mean_tight", "subset-3 bound", "k--"),
        ("mean_maxmin", "max-min bound (eq. 6)", "k:"),
    ):
        values = [first[g][key] if first[g][key] is not None else np.nan for g in grids]
        ax.plot(x, values, style, linewidth=2, label=label)
    means = [s["mean"] for s in summaries] + [s["mean_maxmin"] for s in summaries]
    if max(means) > 5 * max(min(means), 1e-9):  # e.g. random next to the planners
        ax.set_yscale("log")
    ax.set_xticks(x, labels)
    ax.set_xlabel("grid")
    ax.set_ylabel("mean completion time (steps)")
    head = summaries[0]
    ax.set_title(
        f"{head['agents']} agents, {head['points']} points, {head['instances']} instances per grid",
        fontsize=10,
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path
