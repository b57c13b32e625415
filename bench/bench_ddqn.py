"""DDQN benchmarks: training throughput, inference latency per decision, time to quality.

    python bench/bench_ddqn.py                  # all figures
    python bench/bench_ddqn.py --threads 1 --moves 150

Prints:
* training throughput on 10x10 / 5 agents / 5 points with the shipped-model settings:
  gradient steps/s and experiences (env moves x episodes) per second, measured over
  ``--moves`` batched moves after warm-up;
* inference latency of one decision (observation + forward pass, batch of one) for each
  shipped model as shipped (and without symmetry averaging where it ships with it):
  median and p90 over ``--decisions`` calls;
* wall time to reach 1.10x the exact optimum on 10x10: read from the shipped 10x10
  model's training metadata / log (first held-out evaluation at or below 1.10);
* with ``--quality``: every shipped model against the baselines on held-out random
  instances (1000 per 5-agent grid, seed 2026; ``--count32`` at 32x32 with 20 agents and
  40 points, where the reference is the subset-3 bound; ``--models`` picks which) - the
  tables of docs/policy.md - with the paired per-instance difference to each baseline
  (mean and standard error).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from models.ddqn import load_metadata, load_policy, shipped_models  # noqa: E402
from models.train_args import Args  # noqa: E402
from models.train_ddqn import Trainer  # noqa: E402
from world.core import CoverageBatch, WorldSpec  # noqa: E402


def throughput(moves: int, threads: int) -> dict[str, float]:
    args = Args(
        out="/tmp/bench_ddqn_run",
        num_envs=64,
        updates=2,
        learning_starts=0,
        eval_instances=10,
        threads=threads,
    )
    tr = Trainer(args)
    ro = tr.rollouts[0]
    exps = 0

    def one_move() -> int:
        local, glob = ro.observe()
        out, _ = ro.advance(local, glob, tr.select(ro, local, glob, 0.0), tr.rng)
        for e in out:
            tr.replay.add(e)
        return sum(len(e["action"]) for e in out)

    while len(tr.replay) < 2 * args.batch_size:  # warm-up
        one_move()
    t0, g0 = time.perf_counter(), tr.grad_steps
    env_time = 0.0
    for _ in range(moves):
        t = time.perf_counter()
        exps += one_move()
        env_time += time.perf_counter() - t
        for _ in range(args.updates):
            tr.update()
    dt = time.perf_counter() - t0
    return {
        "grad_steps_per_s": (tr.grad_steps - g0) / dt,
        "experiences_per_s": exps / dt,
        "experiences_per_s_acting_only": exps / env_time,
        "batch_size": args.batch_size,
        "num_envs": args.num_envs,
        "updates_per_move": args.updates,
    }


def latency(name: str, decisions: int) -> dict[str, float]:
    policy = load_policy(name)
    cfg = policy.cfg
    rows = cols = cfg.extent or cfg.rows
    spec = WorldSpec(rows, cols, 20 if cfg.extent else 5, 40 if cfg.extent else 5)
    batch = CoverageBatch.random(spec, 1, np.random.default_rng(0))
    policy.reset(batch)
    for _ in range(20):
        policy.act(batch)
    times = []
    for _ in range(decisions):
        t = time.perf_counter()
        policy.act(batch)
        times.append(time.perf_counter() - t)
    times.sort()
    return {
        "world": f"{rows}x{cols}:{spec.n_agents}:{spec.n_points}",
        "median_ms": 1000 * statistics.median(times),
        "p90_ms": 1000 * times[int(0.9 * len(times))],
    }


def time_to_quality(name: str = "10x10", threshold: float = 1.10) -> dict[str, object]:
    meta = load_metadata(name)
    log = meta.get("training", {}).get("evals", [])
    hit = next(
        (e for e in log if e.get("ratio_optimum") is not None and e["ratio_optimum"] <= threshold),
        None,
    )
    return {
        "model": name,
        "threshold": threshold,
        "reached": hit is not None,
        "wall_s": hit["wall_s"] if hit else None,
        "experiences": hit["steps"] if hit else None,
        "training_threads": meta.get("training", {}).get("threads"),
    }


def quality(count: int, count32: int, models: list[str]) -> dict[str, object]:
    from world.evaluate import evaluate, format_table
    from world.instances import InstanceSet

    out: dict[str, object] = {}
    for name in models:
        cfg = load_policy(name).cfg
        if cfg.extent is None:
            spec, n = WorldSpec(cfg.rows, cfg.cols, 5, 5), count
        else:
            spec, n = WorldSpec(32, 32, 20, 40), count32
        iset = InstanceSet.random(spec, n, seed=2026)
        ddqn, *baselines = [evaluate(f"ddqn:{name}", iset)] + [
            evaluate(b, iset) for b in ("greedy", "insertion", "bottleneck")
        ]
        paired = {}  # per-instance completion difference, DDQN minus baseline: mean and standard error
        for b in baselines:
            d = ddqn.completion - b.completion
            paired[b.policy] = {
                "mean": float(d.mean()),
                "se": float(d.std(ddof=1) / np.sqrt(len(d))),
            }
        lines = ", ".join(f"{k} {v['mean']:+.3f} +- {v['se']:.3f}" for k, v in paired.items())
        print(
            f"## {ddqn.policy}\n{format_table([ddqn, *baselines])}\npaired ({ddqn.policy} - baseline): {lines}\n",
            file=sys.stderr,
        )
        out[name] = {"results": [r.summary() for r in (ddqn, *baselines)], "paired": paired}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--moves", type=int, default=150)
    ap.add_argument("--decisions", type=int, default=300)
    ap.add_argument(
        "--quality", action="store_true", help="also evaluate every shipped model vs the baselines"
    )
    ap.add_argument(
        "--count", type=int, default=1000, help="instances per 5-agent grid for --quality"
    )
    ap.add_argument(
        "--count32", type=int, default=100, help="instances at 32x32 / 20 / 40 for --quality"
    )
    ap.add_argument(
        "--models", default=None, help="comma-separated shipped models for --quality (default: all)"
    )
    a = ap.parse_args()
    models = a.models.split(",") if a.models else shipped_models()
    unknown = set(models) - set(shipped_models())
    if unknown:
        ap.error(
            f"--models: not shipped: {', '.join(sorted(unknown))} (shipped: {', '.join(shipped_models())})"
        )
    torch.set_num_threads(a.threads)
    out = {
        "load_average": os.getloadavg(),
        "threads": a.threads,
        "training": throughput(a.moves, a.threads),
    }
    timed = shipped_models()
    timed += [
        f"{m}@1" for m in timed if load_metadata(m).get("symmetries", 1) > 1
    ]  # also without averaging
    out["inference"] = {m: latency(m, a.decisions) for m in timed}
    if "10x10" in shipped_models():
        out["time_to_1.10x_on_10x10"] = time_to_quality()
    if a.quality:
        out["quality"] = quality(a.count, a.count32, models)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
