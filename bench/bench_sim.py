"""Benchmark of the whole swarm simulation (issue 7).

Runs `swarm-companion sim` in-process and prints: decision latency (telemetry showing
the target reached -> goto sent) p50/p99 per drone, CPU seconds and CPU share per
companion process, the coverage completion against the exact optimum, and (with
--abort-at) how long the operator's abort took to be acknowledged by every autopilot.

    python bench/bench_sim.py                         # the default simulation
    python bench/bench_sim.py --abort-at 5 --no-perception
    python bench/bench_sim.py --drones 20 --grid 32 --no-perception --speedup 4
    python bench/bench_sim.py --cold --runs 10 --no-perception   # cold autopilots, seeds 0..9

With --runs N it flies N missions (seeds seed .. seed+N-1) and prints how many were OK
(the sim's verdict: every vehicle disarmed on the ground by its own autopilot, every point
physically entered) and, with --cold, when the autopilots became armable after boot.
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
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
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
    ap.add_argument(
        "--cold", action="store_true", help="mock autopilots boot cold (ArduCopter 4.7 warm-up)"
    )
    ap.add_argument(
        "--runs", type=int, default=1, help="fly this many missions, seeds seed.. (default 1)"
    )
    a = ap.parse_args()
    if a.runs > 1:
        repeat(a)
        return
    t0 = time.time()
    rep = run_simulation(
        SimOptions(
            drones=a.drones,
            grid=a.grid,
            seed=a.seed,
            policy=a.policy,
            speedup=a.speedup,
            perception=not a.no_perception,
            cold=a.cold,
            abort_at=a.abort_at,
            bus_scheme=a.bus_scheme,
            timeout_s=a.timeout,
            out=a.out,
        )
    )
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
        print(
            "abort sent -> autopilot acknowledged (s):",
            ", ".join(f"{d}={v:.3f}" for d, v in sorted(rep.abort_latency_s.items())),
        )
    if a.json:
        Path(a.json).write_text(json.dumps(asdict(rep), indent=2, default=list))


def repeat(a) -> None:
    """N missions, one line each, then how many were OK."""
    ok, rows = 0, []
    for k in range(a.runs):
        seed = a.seed + k
        t0 = time.time()
        rep = run_simulation(
            SimOptions(
                drones=a.drones,
                grid=a.grid,
                seed=seed,
                policy=a.policy,
                speedup=a.speedup,
                perception=not a.no_perception,
                cold=a.cold,
                bus_scheme=a.bus_scheme,
                timeout_s=a.timeout,
                out=f"{a.out}-{seed}",
                plot=False,
            )
        )
        wall = time.time() - t0
        ok += rep.ok
        ratio = f"{rep.cover_steps / rep.optimum:.2f}x" if rep.cover_steps and rep.optimum else "-"
        rows.append(
            {
                "seed": seed,
                "ok": rep.ok,
                "reason": rep.reason,
                "armable_after_s": rep.armable_after_s,
                "mission_s": round(rep.mission_seconds, 1),
                "wall_s": round(wall, 1),
                "ratio": ratio,
            }
        )
        print(
            f"seed {seed}: {'OK' if rep.ok else 'FAILED'} ({rep.reason}); armable {rep.armable_after_s} s "
            f"after boot; mission {rep.mission_seconds:.1f} s, wall {wall:.1f} s; coverage {ratio}",
            flush=True,
        )
    print(
        f"\n{ok} of {a.runs} OK ({'cold' if a.cold else 'warm'} autopilots, speed-up {a.speedup:g}, "
        f"{platform.machine()}, Python {platform.python_version()})"
    )
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
