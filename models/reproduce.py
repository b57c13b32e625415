"""Regenerate the paper's Fig. 3 and Fig. 4 from our own Double-DQN trainings.

* Fig. 3 - mean completion time on the held-out set against training episodes for the
  10x10, 12x12 and 14x14 grids (5 agents, 5 points), with the max-min bound of eq. (6)
  (the paper's orange curve) and our exact optimum.
* Fig. 4 - training steps (per-agent experiences) until the greedy policy first reaches a
  fixed quality (default: mean completion within 1.5x the max-min bound, the paper's
  "within 50 %"), per global-branch variant (avg / maxpool / none) and grid size.

Each figure is a set of trainings (``models.train_ddqn``) run one after another into
``<runs>/<figure>/<name>/`` (reused when ``evals.jsonl`` exists and ``--fresh`` is not
given), then plotted from their evaluation logs. The PNGs and a JSON file with every
plotted number go to ``--out`` (docs/figures by default).
"""

from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path
from typing import Any

from models.errors import ModelError
from models.train_args import Args

log = logging.getLogger("models.reproduce")

GRIDS = (10, 12, 14)
VARIANTS = ("avg", "maxpool", "none")


def _read(run: Path) -> list[dict[str, Any]]:
    path = run / "evals.jsonl"
    return (
        [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        if path.is_file()
        else []
    )


def _train(
    args: Args, fresh: bool, progress: bool, plot_only: bool = False
) -> list[dict[str, Any]]:
    """The run's evaluation log: reused when it is finished (or ``plot_only``), else trained
    or resumed first."""
    from models.train_ddqn import train

    run = Path(args.out)
    old = _read(run)
    if old and not fresh and (old[-1]["steps"] >= args.total_steps or plot_only):
        log.info("reusing run", extra={"run": str(run)})
        return old
    if plot_only:
        raise ModelError(f"--plot-only: no run at {run}")
    train(
        replace(args, resume=(run / "checkpoint.pt").is_file() and not fresh and bool(old)),
        progress=progress,
    )
    return _read(run)


def base_args(
    budget: int,
    time_limit: float,
    seed: int,
    eval_instances: int,
    eval_every: int = 25_000,
    eval_max_steps: int | None = None,
) -> Args:
    """The paper's method as we train it (the recipe of the shipped 5-agent models):
    plain Double DQN, epsilon-greedy, 2x2 average filter, soft target updates."""
    return Args(
        total_steps=budget,
        time_limit=time_limit,
        seed=seed,
        eval_instances=eval_instances,
        eval_every=eval_every,
        eval_max_steps=eval_max_steps,
        updates=2,
        num_envs=64,
        learning_starts=2000,
        tau=0.01,
    )


def figure3(
    runs: Path,
    out: Path,
    base: Args,
    fresh: bool = False,
    progress: bool = True,
    grids: tuple[int, ...] = GRIDS,
    plot_only: bool = False,
) -> dict[str, Any]:
    """Train one policy per grid and plot completion vs training episodes."""
    curves = {}
    for n in grids:
        args = replace(base, world=[f"{n}x{n}:5:5"], out=str(runs / "fig3" / f"{n}x{n}"))
        curves[f"{n}x{n}"] = [
            {
                k: e[k]
                for k in (
                    "episodes",
                    "steps",
                    "grad_steps",
                    "wall_s",
                    "mean",
                    "mean_maxmin",
                    "mean_optimum",
                    "ratio_optimum",
                    "ratio_maxmin",
                )
            }
            for e in _train(args, fresh, progress, plot_only)
        ]
    doc = {
        "figure": 3,
        "world": "5 agents, 5 points",
        "eval_instances": base.eval_instances,
        "budget_experiences": base.total_steps,
        "time_limit_s": base.time_limit,
        "curves": curves,
    }
    _plot3(doc, out / "fig3_completion_vs_episodes.png")
    (out / "fig3.json").write_text(json.dumps(doc, indent=1) + "\n")
    return doc


def steps_to_quality(evals: list[dict[str, Any]], key: str, threshold: float) -> int | None:
    """Experiences at the first evaluation with ``key`` <= threshold (None: never)."""
    return next((e["steps"] for e in evals if e[key] is not None and e[key] <= threshold), None)


def figure4(
    runs: Path,
    out: Path,
    base: Args,
    key: str = "ratio_maxmin",
    threshold: float = 1.5,
    fresh: bool = False,
    progress: bool = True,
    grids: tuple[int, ...] = GRIDS,
    plot_only: bool = False,
) -> dict[str, Any]:
    """Train every (grid, variant) pair and plot the steps each needed to reach the quality."""
    table: dict[str, dict[str, Any]] = {}
    for n in grids:
        for v in VARIANTS:
            args = replace(
                base, world=[f"{n}x{n}:5:5"], variant=v, out=str(runs / "fig4" / f"{n}x{n}_{v}")
            )
            evals = _train(args, fresh, progress, plot_only)
            table.setdefault(f"{n}x{n}", {})[v] = {
                "steps_to_quality": steps_to_quality(evals, key, threshold),
                "experiences_run": evals[-1]["steps"] if evals else 0,
                "best_ratio_optimum": min(
                    (e["ratio_optimum"] for e in evals if e["ratio_optimum"] is not None),
                    default=None,
                ),
                "wall_s": evals[-1]["wall_s"] if evals else 0.0,
            }
    doc = {
        "figure": 4,
        "world": "5 agents, 5 points",
        "quality": f"{key} <= {threshold}",
        "budget_experiences": base.total_steps,
        "time_limit_s": base.time_limit,
        "eval_every": base.eval_every,
        "eval_instances": base.eval_instances,
        "table": table,
    }
    _plot4(doc, out / "fig4_steps_per_variant.png")
    (out / "fig4.json").write_text(json.dumps(doc, indent=1) + "\n")
    return doc


# ------------------------------------------------------------------------ plots
def _plot3(doc: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        1, len(doc["curves"]), figsize=(4.2 * len(doc["curves"]), 3.4), squeeze=False
    )
    for ax, (name, pts) in zip(axes[0], doc["curves"].items(), strict=True):
        ep = [p["episodes"] for p in pts]
        ax.plot(
            ep,
            [p["mean"] for p in pts],
            color="tab:blue",
            marker=".",
            label="DDQN (greedy, held-out)",
        )
        ax.plot(ep, [p["mean_maxmin"] for p in pts], color="tab:orange", label="max-min bound (6)")
        if pts and pts[0]["mean_optimum"] is not None:
            ax.plot(
                ep,
                [p["mean_optimum"] for p in pts],
                color="tab:green",
                ls="--",
                label="exact optimum",
            )
        ax.set_yscale("log")
        ax.set_title(f"{name}, 5 agents, 5 points")
        ax.set_xlabel("training episodes")
        ax.set_ylabel("mean completion time (steps)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot4(doc: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"avg": "tab:blue", "maxpool": "tab:green", "none": "tab:grey"}
    grids = list(doc["table"])
    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    width = 0.27
    for i, v in enumerate(VARIANTS):
        for j, g in enumerate(grids):
            cell = doc["table"][g][v]
            reached = cell["steps_to_quality"]
            h = reached if reached is not None else cell["experiences_run"]
            ax.bar(
                j + (i - 1) * width,
                h,
                width,
                color=colours[v],
                hatch=None if reached else "//",
                edgecolor="black" if reached is None else None,
                label=v if j == 0 else None,
            )
            if reached is None:
                ax.text(
                    j + (i - 1) * width, h, "not\nreached", ha="center", va="bottom", fontsize=6
                )
    ax.set_xticks(range(len(grids)), grids)
    ax.set_ylabel("experiences to reach quality")
    ax.set_title(f"training steps to {doc['quality']} (5 agents, 5 points)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
