"""Coverage-world benchmarks: env throughput, exact-optimum time, the evaluation tables.

    python bench/bench_world.py            # the figures in docs/BENCHMARKS.md
    python bench/bench_world.py --quick    # a smaller smoke run

Prints its figures; ``--json PATH`` also writes them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from world.core import CoverageBatch, WorldSpec  # noqa: E402
from world.envs import CoverageEnv  # noqa: E402
from world.evaluate import evaluate, format_table  # noqa: E402
from world.instances import InstanceSet  # noqa: E402
from world.observation import ObservationSpec, observe  # noqa: E402
from world.optimum import optimal_plan, optimal_times  # noqa: E402
from world.policies import BASELINES, InsertionPolicy, make_baseline  # noqa: E402


def env_throughput(
    batch: int, seconds: float, rows: int = 10, agents: int = 5, points: int = 5
) -> dict:
    """Random moves in a batch with auto-reset; agent-steps = moves in live episodes."""
    spec = WorldSpec(rows, rows, agents, points)
    rng = np.random.default_rng(0)
    b = CoverageBatch.random(spec, batch, rng)
    actions = rng.integers(0, 4, (64, batch))
    moves = 0
    start, cpu = time.perf_counter(), time.process_time()
    i = 0
    while time.perf_counter() - start < seconds:
        for _ in range(agents):
            moves += int((~b.done).sum())
            b.move(actions[i % 64])
            i += 1
        b.reset(b.done, rng)
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    return {
        "batch": batch,
        "agent_steps_per_s": moves / elapsed,
        "agent_steps_per_cpu_s": moves / cpu,
    }


def gym_throughput(seconds: float) -> float:
    env = CoverageEnv(WorldSpec(10, 10, 5, 5), ObservationSpec(local_size=5, downsample=2))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, term, trunc, _ = env.step(rng.integers(0, 4, 5))
        steps += 1
        if term or trunc:
            env.reset()
    return steps * 5 / (time.perf_counter() - start)


def observation_throughput(batch: int, repeats: int) -> float:
    b = CoverageBatch.random(WorldSpec(10, 10, 5, 5), batch, np.random.default_rng(0))
    obs = ObservationSpec(local_size=5, downsample=2)
    start = time.perf_counter()
    for r in range(repeats):
        observe(b, obs, observer=r % 5)
    return batch * repeats / (time.perf_counter() - start)


def optimum_times(count: int) -> dict:
    out = {}
    for agents, points in ((5, 5), (5, 8), (5, 10), (5, 12)):
        iset = InstanceSet.random(
            WorldSpec(10, 10, agents, points), count if points <= 8 else max(5, count // 50), 0
        )
        n = len(iset)
        start = time.perf_counter()
        optimal_times(10, 10, iset.agents, iset.points)
        batched = (time.perf_counter() - start) / n
        single_n = min(n, 200)
        start = time.perf_counter()
        for i in range(single_n):
            optimal_times(10, 10, iset.agents[i : i + 1], iset.points[i : i + 1])
        single = (time.perf_counter() - start) / single_n
        start = time.perf_counter()
        for i in range(single_n):
            optimal_plan(iset.instance(i))
        plan = (time.perf_counter() - start) / single_n
        out[f"{agents}/{points}"] = {
            "batched_ms": 1e3 * batched,
            "single_ms": 1e3 * single,
            "plan_ms": 1e3 * plan,
            "instances": n,
        }
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller run (smoke test)")
    ap.add_argument(
        "--count", type=int, default=1000, help="instances per grid in the tables (default 1000)"
    )
    ap.add_argument("--json", type=Path, help="write the figures here too")
    args = ap.parse_args()
    count = 100 if args.quick else args.count
    secs = 0.5 if args.quick else 3.0
    figures: dict = {
        "machine": f"{platform.machine()} {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"numpy {np.__version__}"
    }
    print(figures["machine"])

    print("\n== environment throughput: 10x10, 5 agents, 5 points, random moves, auto-reset ==")
    figures["env"] = [env_throughput(b, secs) for b in (256, 4096, 16384)]
    for f in figures["env"]:
        print(
            f"  batched B={f['batch']:>6}: {f['agent_steps_per_s']:>12,.0f} agent-steps/s wall, "
            f"{f['agent_steps_per_cpu_s']:>12,.0f} per CPU-second"
        )
    figures["gym_agent_steps_per_s"] = gym_throughput(secs)
    print(
        f"  Gymnasium CoverageEnv (one episode, with observations): {figures['gym_agent_steps_per_s']:,.0f} agent-steps/s"
    )
    figures["observations_per_s"] = observation_throughput(4096, 10 if args.quick else 50)
    print(
        f"  observe() local 5x5 + global 2x2-averaged, B=4096: {figures['observations_per_s']:,.0f} observations/s"
    )

    print("\n== exact optimum per instance (10x10) ==")
    figures["optimum"] = optimum_times(200 if args.quick else 1000)
    for k, f in figures["optimum"].items():
        print(
            f"  {k} agents/points: batched {f['batched_ms']:.3f} ms, one at a time {f['single_ms']:.3f} ms, "
            f"with plan {f['plan_ms']:.3f} ms  ({f['instances']} instances)"
        )

    print(f"\n== evaluation: 5 agents, 5 points, {count} instances per grid ==")
    figures["eval"] = []
    policies = [make_baseline(n) for n in BASELINES] + [InsertionPolicy(criterion="increase")]
    for g in (10, 12, 14):
        iset = InstanceSet.random(WorldSpec(g, g, 5, 5), count, seed=2026)
        start = time.perf_counter()
        iset.maxmin, iset.tight, iset.optimum  # noqa: B018 - fill the caches, timed
        ref_s = time.perf_counter() - start
        results, secs_each = [], {}
        for p in policies:
            start = time.perf_counter()
            results.append(evaluate(p, iset))
            secs_each[p.name] = time.perf_counter() - start
        print(format_table(results))
        print(
            f"  time: references {ref_s:.2f} s; "
            + ", ".join(f"{k} {v:.2f} s" for k, v in secs_each.items())
        )
        print()
        figures["eval"] += [{**r.summary(), "seconds": secs_each[r.policy]} for r in results]
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
