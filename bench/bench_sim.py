"""Benchmark of the whole swarm simulation (issue 7).

Runs `swarm-companion sim` in-process and prints: decision latency (telemetry showing
the target reached -> goto sent) p50/p99 per drone, CPU seconds and CPU share per
companion process, the coverage completion against the exact optimum, and (with
--abort-at) how long the operator's abort took to be acknowledged by every autopilot.

    python bench/bench_sim.py                         # the default simulation
    python bench/bench_sim.py --abort-at 5 --no-perception
    python bench/bench_sim.py --drones 20 --grid 32 --no-perception --speedup 4
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sitl_harness.sim import SimOptions, run_simulation  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drones", type=int, default=5)
    ap.add_argument("--grid", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", default="auto")
    ap.add_argument("--speedup", type=float, default=4.0)
    ap.add_argument("--no-perception", action="store_true")
    ap.add_argument("--abort-at", type=float, default=None)
    ap.add_argument("--bus-scheme", choices=["delta", "naive"], default="delta")
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--out", default="runs/bench-sim")
    ap.add_argument("--json", help="write the report here too")
    a = ap.parse_args()
    t0 = time.time()
    rep = run_simulation(SimOptions(drones=a.drones, grid=a.grid, seed=a.seed, policy=a.policy,
                                    speedup=a.speedup, perception=not a.no_perception,
                                    abort_at=a.abort_at, bus_scheme=a.bus_scheme, timeout_s=a.timeout, out=a.out))
    wall = time.time() - t0
    print(rep.text())
    print(f"\nmachine: {platform.machine()}, {platform.python_version()}, wall {wall:.1f} s")
    print("decision latency ms (p50 / p99 / n):")
    for d, v in rep.decision_latency_ms.items():
        print(f"  {d}: {v['p50']:.1f} / {v['p99']:.1f} / {v['n']}")
    print("CPU per companion (s over the run, share of one core):")
    for d, v in sorted(rep.cpu_s.items()):
        print(f"  {d}: {v:.1f} s, {100 * v / wall:.0f}%")
    if rep.abort_latency_s:
        print("abort sent -> autopilot acknowledged (s):",
              ", ".join(f"{d}={v:.3f}" for d, v in sorted(rep.abort_latency_s.items())))
    if a.json:
        Path(a.json).write_text(json.dumps(asdict(rep), indent=2, default=list))


if __name__ == "__main__":
    main()
