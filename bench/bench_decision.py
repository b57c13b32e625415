"""Decision benchmark (issue 16): the companion's planner alone, per decision.

    python bench/bench_decision.py                       # 5/20/50 drones on 10x10 and 32x32
    python bench/bench_decision.py --decisions 400 --json decision.json

For each case (drones, grid, known points; the policy the sim's ``auto`` picks: the
shipped DDQN for the grid, any32 with its 8 symmetries on 32 x 32) it times, over
``--decisions`` decisions of random states (seeded), with the drone whose turn it is
cycling over the swarm:

* ``decide``: Planner.decide, the whole step from the canonical agents and the unvisited
  points to the next cell (joint episode, observation, forward pass, the move);
* its parts: ``observe`` (the observation with its symmetric copies), ``forward`` (the
  numpy network on them), and ``waypoint`` (companion.planner.waypoint_for: the cell's
  centre checked against the mission area, the last step before the goto).

Figures are CPU milliseconds of this thread (time.thread_time: what a decision costs,
whatever else the machine runs) as median and p99, and the median wall time beside them.
A companion under `swarm-companion sim` runs with OMP_NUM_THREADS=1 (one BLAS thread);
this benchmark sets the same unless the environment already says otherwise.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before numpy: as the sim runs a companion

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from companion.planner import Planner, waypoint_for  # noqa: E402
from geo.grid import CoverageGrid  # noqa: E402
from models.registry import parse_policy  # noqa: E402
from world.core import CoverageBatch, WorldSpec  # noqa: E402
from world.observation import observe_symmetric  # noqa: E402

#: (drones, grid side, known points)
CASES = [(5, 10, 5), (20, 10, 5), (50, 10, 5), (5, 32, 40), (20, 32, 40), (50, 32, 40)]
POLICY = {10: "ddqn:10x10", 32: "ddqn:any32"}


def timed(fn, n: int) -> dict[str, float]:
    cpu, wall = [], []
    for i in range(n):
        w, c = time.perf_counter(), time.thread_time()
        fn(i)
        cpu.append(time.thread_time() - c)
        wall.append(time.perf_counter() - w)
    cpu.sort()
    return {
        "cpu_p50_ms": statistics.median(cpu) * 1e3,
        "cpu_p99_ms": cpu[min(n - 1, round(0.99 * (n - 1)))] * 1e3,
        "wall_p50_ms": statistics.median(wall) * 1e3,
    }


def case(drones: int, side: int, points: int, n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    policy = parse_policy(POLICY[side]).for_grid(side, side)
    planner = Planner(side, side, None, policy)
    grid = CoverageGrid.from_origin(47.0, 8.0, side, side, 20.0)
    states = []
    for _ in range(16):
        cells = rng.choice(side * side, drones + points, replace=False)
        rc = [(int(c) // side, int(c) % side) for c in cells]
        states.append((rc[:drones], rc[drones:]))

    def decide(i: int) -> None:
        agents, pts = states[i % len(states)]
        planner.decide(agents, i % drones, pts)

    def batch(i: int) -> CoverageBatch:
        agents, pts = states[i % len(states)]
        b = CoverageBatch(
            WorldSpec(side, side, drones, points), np.array([agents]), np.array([pts])
        )
        b.turn = i % drones
        return b

    batches = [batch(i) for i in range(len(states))]
    obs = [observe_symmetric(b, policy.obs_spec, policy.symmetries) for b in batches]
    decide(0)  # warm: caches, first-call allocations
    return {
        "drones": drones,
        "grid": f"{side}x{side}",
        "points": points,
        "policy": policy.name,
        "decide": timed(decide, n),
        "observe": timed(
            lambda i: observe_symmetric(batches[i % 16], policy.obs_spec, policy.symmetries), n
        ),
        "forward": timed(lambda i: policy.net(*obs[i % 16]), n),
        "waypoint": timed(lambda i: waypoint_for(grid, states[i % 16][0][0], 30.0), n),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--decisions", type=int, default=200, help="per case (default 200)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args()
    if args.decisions < 1:
        ap.error("--decisions must be >= 1")
    print(f"load average {os.getloadavg()[0]:.2f}, OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}")
    print("CPU ms per decision, median / p99 (wall median)")
    rows = []
    for drones, side, points in CASES:
        row = case(drones, side, points, args.decisions, args.seed)
        rows.append(row)
        parts = "  ".join(
            f"{k} {row[k]['cpu_p50_ms']:.2f} / {row[k]['cpu_p99_ms']:.2f} ({row[k]['wall_p50_ms']:.2f})"
            for k in ("decide", "observe", "forward", "waypoint")
        )
        print(f"{drones:3d} drones {row['grid']:>5} {points:2d} pts {row['policy']:<13} {parts}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
