"""`swarm-companion sim`: fly a whole simulated swarm mission on this machine."""

from __future__ import annotations

import argparse

#: The most drones `sim` flies: the broker carries them (an embedded mosquitto confirms a
#: start in < 0.3 s at 100 drones, bench/bench_broker.py), sysids and 3 m altitude layers
#: stay sane (30 .. 327 m); below it, the machine's memory decides (COMPANION_MIB).
MAX_DRONES = 100
#: Resident memory of one companion process, MiB, with and without the perception stack:
#: the peaks measured in the live sim (VmHWM 378 / 115 MiB, 3 drones, DDQN policy;
#: docs/BENCHMARKS.md), the latter with room for larger grids.
COMPANION_MIB = {True: 380, False: 150}


def available_mib() -> float | None:
    """MemAvailable of this machine (Linux), MiB; None when it cannot be read."""
    try:
        for line in open("/proc/meminfo"):  # noqa: SIM115 - a tiny read
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def drones_problem(n: int, perception: bool, available: float | None) -> str | None:
    """Why `sim --drones n` cannot run here (one line), or None."""
    if not 1 <= n <= MAX_DRONES:
        return f"--drones must be in 1..{MAX_DRONES}, got {n}"
    need = n * COMPANION_MIB[perception]
    if available is not None and need > 0.9 * available:
        return (
            f"--drones {n}: the companions need about {need / 1024:.1f} GiB "
            f"({COMPANION_MIB[perception]} MiB each{'' if perception else ', no perception'}), "
            f"this machine has {available / 1024:.1f} GiB available"
        )
    return None


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--drones", type=int, default=5, help="number of drones (default 5)")
    p.add_argument("--grid", type=int, default=10, help="grid size, cells a side (default 10)")
    p.add_argument("--cell-size", type=float, default=20.0, help="metres (default 20)")
    p.add_argument("--seed", type=int, default=0, help="scene and simulation seed (default 0)")
    p.add_argument(
        "--policy",
        default="auto",
        help="coverage policy: a shipped DDQN (ddqn:10x10), a baseline (greedy, insertion, "
        "bottleneck) or auto (the DDQN for the grid if shipped, else bottleneck)",
    )
    p.add_argument(
        "--speedup", type=float, default=4.0, help="simulated seconds per wall second (default 4)"
    )
    p.add_argument(
        "--camera-fps", type=float, default=4.0, help="simulated camera frame rate (default 4)"
    )
    p.add_argument(
        "--damaged", type=int, default=5, help="damaged buildings in the scene (default 5)"
    )
    p.add_argument(
        "--broker",
        default="",
        metavar="HOST:PORT",
        help="use this MQTT broker instead of the embedded one",
    )
    p.add_argument(
        "--bus-scheme",
        choices=["delta", "naive"],
        default="delta",
        help="peer-bus scheme: delta (ours, default) or naive (full map every tick, for comparison)",
    )
    p.add_argument(
        "--autopilot",
        action="append",
        default=[],
        metavar="URL",
        help="fly these autopilots (one per drone, e.g. ArduPilot SITL tcp:127.0.0.1:5760) instead of the mock",
    )
    p.add_argument(
        "--no-perception",
        action="store_true",
        help="give the drones the scene's damaged cells as known points instead of finding them",
    )
    p.add_argument(
        "--detector", default="", metavar="PATH", help="detector weights (default: shipped)"
    )
    p.add_argument(
        "--dan",
        default="",
        metavar="PATH",
        help="DAN weights trained on that detector (default: shipped)",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="detection threshold in (0, 1) (default: the one stored with the detector)",
    )
    p.add_argument("--out", default="", help="output folder (default runs/sim-<time>)")
    p.add_argument(
        "--timeout", type=float, default=900.0, help="wall seconds before giving up (default 900)"
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument(
        "--cold",
        action="store_true",
        help="mock autopilots boot cold, as ArduCopter 4.7 does (home ~18 s, armable ~40 s after "
        "boot, simulated); the sim waits until every vehicle is armable",
    )
    p.add_argument(
        "--rotation",
        type=float,
        default=0.0,
        help="grid rotation, degrees clockwise from north (default 0)",
    )
    p.add_argument(
        "--web",
        nargs="?",
        const="127.0.0.1:8765",
        default=None,
        metavar="HOST:PORT",
        help="serve the operator's web view of the running sim (default 127.0.0.1:8765)",
    )
    from swarm_companion.commands.operator import add_web_options

    add_web_options(p, "web-")


def run(args: argparse.Namespace) -> int:
    import json
    import sys
    from dataclasses import asdict

    from companion.errors import MissionError
    from sitl_harness.sim import SimOptions, run_simulation
    from swarm_companion.errors import UsageError

    problem = drones_problem(args.drones, not args.no_perception, available_mib())
    if problem:
        raise UsageError(problem)
    if args.grid < 2 or args.grid > 64:
        raise UsageError(f"--grid must be in 2..64, got {args.grid}")
    from geo.schema import Rule, check_args

    positive = (float, Rule(gt=0.0))  # finite too: nan and inf are refused like in the files
    check_args(
        args,
        {
            "speedup": positive,
            "camera_fps": positive,
            "cell_size": positive,
            "timeout": positive,
            "rotation": (float, Rule(gt=-360.0, lt=360.0)),
            "threshold": (float | None, Rule(gt=0.0, lt=1.0)),
        },
        error=UsageError,
    )
    if args.detector or args.dan or args.threshold is not None:
        from companion.perception import Pipeline

        # the weights the drones will load, checked before anything starts: bad or
        # mismatched ones are a ModelError, one line, exit 2
        Pipeline(args.detector or None, args.dan or None, threshold=args.threshold)
    if args.policy != "auto":  # the reference the drones will parse, checked before anything starts
        from models.registry import parse_policy

        parse_policy(args.policy)  # ModelError: one line, exit 2
    if args.out:
        from pathlib import Path

        try:
            Path(args.out).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(
                f"--out: {args.out}: cannot create the output folder ({exc.strerror or exc})"
            ) from None
    if args.broker and not args.broker.rpartition(":")[2].isdigit():
        raise UsageError(f"--broker must be HOST:PORT, got {args.broker!r}")
    if args.autopilot and len(args.autopilot) != args.drones:
        raise UsageError(f"{len(args.autopilot)} --autopilot endpoints for {args.drones} drones")
    opts = SimOptions(
        drones=args.drones,
        grid=args.grid,
        cell_size=args.cell_size,
        seed=args.seed,
        policy=args.policy,
        speedup=args.speedup,
        camera_fps=args.camera_fps,
        broker=args.broker,
        bus_scheme=args.bus_scheme,
        autopilots=args.autopilot,
        out=args.out,
        timeout_s=args.timeout,
        damaged=args.damaged,
        perception=not args.no_perception,
        detector=args.detector,
        dan=args.dan,
        threshold=args.threshold,
        cold=args.cold,
        rotation=args.rotation,
    )
    web = None
    if args.web is not None:
        from swarm_companion.commands.operator import serve_for_sim

        web, opts.on_bus = serve_for_sim(args.web, args)
    try:
        report = run_simulation(opts)
    except (RuntimeError, TimeoutError) as exc:
        raise MissionError(str(exc)) from None
    finally:
        if web is not None:
            web.stop()
    print(json.dumps(asdict(report), indent=2, default=list) if args.json else report.text())
    if report.write_error:
        print(f"swarm-companion sim: {report.write_error}", file=sys.stderr)
    return 0 if report.ok and not report.write_error else 1
