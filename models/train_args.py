"""Options of a Double-DQN training run (:mod:`models.train_ddqn`), torch-free so that
the CLI can offer them without importing torch."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field, fields

from models.errors import ModelError
from world.core import WorldSpec


@dataclass
class Args:
    """Every option of a training run (the CLI exposes each as ``--name``)."""

    world: list[str] = field(
        default_factory=lambda: ["10x10:5:5"]
    )  # ROWSxCOLS:AGENTS:POINTS, repeatable
    variant: str = "avg"  # global branch: avg | maxpool | none
    k: int = 2  # downsampling filter size and stride
    local_size: int = 5
    extent: int | None = None  # fixed global map extent (one model for every grid up to extent)
    turn_channel: bool = False  # add the "pending" channel (agents yet to move this step)
    glimpse: int = 0  # > 0: the global branch reads G x G multi-scale glimpses instead of one map
    scales: str = "3,9"  # glimpse scales (odd), comma-separated
    width: int = 16
    global_width: int = 8
    hidden: int = 128
    dueling: bool = True
    seed: int = 0
    total_steps: int = 300_000  # per-agent experiences to collect
    time_limit: float = (
        0.0  # the run's total wall seconds, across resumes (0 = none); stops with a checkpoint
    )
    num_envs: int = 128  # episodes per world stepped together
    buffer_size: int = 100_000
    batch_size: int = 256
    learning_starts: int = 5_000
    train_every: int = 1  # learn after every `train_every` batched moves ...
    updates: int = 1  # ... with this many gradient steps
    gamma: float = 0.95  # 1 allowed: episodes end; undiscounted, the return only counts moves until the last point
    per_agent_reward: bool = (
        False  # divide the system reward by the number of agents (mixed swarm sizes)
    )
    lr: float = 5e-4
    lr_end: float | None = (
        None  # anneal the learning rate linearly to this by total_steps (None: constant)
    )
    loss: str = "mse"  # mse (eq. 4) | huber
    target_every: int = 250  # gradient steps between target clones (tau = 1)
    tau: float = 1.0  # < 1: soft target update every gradient step
    exploration: str = "epsilon"  # epsilon | softmax
    eps_start: float = 1.0
    eps_end: float = 0.02
    eps_fraction: float = 0.3
    temp_start: float = 1.0
    temp_end: float = 0.01
    guide: str | None = None  # greedy | insertion | bottleneck | optimum
    guide_start: float = 0.0
    guide_fraction: float = 0.3
    demos: int = 0  # guide episodes prefilled into the demonstration buffer
    demo_fraction: float = 0.25
    teacher: str | None = None  # label visited states (DAgger): optimum | best | a baseline
    margin: float = (
        0.0  # DQfD large margin on labelled samples: demos, teacher labels (0 = plain DDQN)
    )
    pretrain: int = 0  # gradient steps on the demonstrations alone before acting (DQfD)
    eval_every: int = 20_000  # experiences between evaluations
    eval_instances: int = 200
    eval_first: bool = True  # evaluate the untrained network too (the curve's first point)
    eval_seed: int = 20261213
    eval_world: str | None = None  # default: the first training world
    max_steps: int | None = None  # step limit of training episodes (default rows * cols)
    eval_max_steps: int | None = None  # step limit of evaluation episodes (default rows * cols)
    out: str = "runs/ddqn"
    save: str | None = None  # export the best network here (.pt + .json)
    resume: bool = False
    device: str = "auto"
    threads: int = 1


def parse_world(text: str, max_steps: int | None = None) -> WorldSpec:
    """``10x10:5:5`` -> WorldSpec(10, 10, 5 agents, 5 points[, max_steps])."""
    try:
        grid, a, p = text.split(":")
        r, c = grid.lower().split("x")
        return WorldSpec(int(r), int(c), int(a), int(p), max_steps=max_steps)
    except ValueError as exc:
        raise ModelError(
            f"bad world {text!r}: expected ROWSxCOLS:AGENTS:POINTS, e.g. 10x10:5:5 ({exc})"
        ) from exc


# ------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """One ``--name`` per Args field (booleans as --name / --no-name)."""
    defaults = Args()
    for f in fields(Args):
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name)
        if f.name == "world":
            parser.add_argument(
                flag,
                action="append",
                default=None,
                metavar="RxC:A:P",
                help="training world, repeatable (default 10x10:5:5)",
            )
        elif isinstance(default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default)
        else:
            kind = {
                "extent": int,
                "guide": str,
                "teacher": str,
                "lr_end": float,
                "save": str,
                "eval_world": str,
                "max_steps": int,
                "eval_max_steps": int,
            }.get(f.name, type(default))
            parser.add_argument(flag, type=kind, default=default, help=f"(default {default})")


def args_from_namespace(ns: argparse.Namespace) -> Args:
    values = {f.name: getattr(ns, f.name) for f in fields(Args) if hasattr(ns, f.name)}
    if values.get("world") is None:
        values.pop("world", None)
    return Args(**values)
