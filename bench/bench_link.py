"""Autopilot-link benchmark: goto -> acknowledgement round trip on loopback, p50/p99.

    python bench/bench_link.py                          # pymavlink over UDP, 500 gotos
    python bench/bench_link.py --backend mavsdk --n 200
    python bench/bench_link.py --transport tcp

A mock ArduCopter (sitl_harness.mock_autopilot, speedup 1) is flown to 10 m in GUIDED, then
sent ``--n`` gotos alternating between two points 4 m apart. What "acknowledgement" is:

  pymavlink (ArduPilot flavour)  SET_POSITION_TARGET_GLOBAL_INT has no ACK; goto asks for
                                 POSITION_TARGET_GLOBAL_INT at once (REQUEST_MESSAGE) and
                                 returns on the echo of the new target ("position_target_echo").
  mavsdk                         MAVSDK Action.goto_location returning success.

Printed: the time of the whole goto() call (validation, send, wait, result) and, for
pymavlink, GotoResult.rtt_s (last send -> echo). For comparison, the COMMAND_LONG ->
COMMAND_ACK round trip of REQUEST_MESSAGE(HOME_POSITION) over the same link.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tqdm import tqdm  # noqa: E402

from companion.autopilot import connect  # noqa: E402
from sitl_harness.mock_autopilot import MockSwarm  # noqa: E402

HOME = (47.397742, 8.545594, 488.0)


def pct(values: list[float], q: float) -> float:
    """The q-quantile (0..1) by nearest rank."""
    s = sorted(values)
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))]


def line(name: str, values: list[float]) -> str:
    ms = [v * 1e3 for v in values]
    return (
        f"{name:<40} n={len(ms):4d}  p50={pct(ms, 0.5):7.2f} ms  p99={pct(ms, 0.99):7.2f} ms  "
        f"mean={statistics.fmean(ms):7.2f} ms  max={max(ms):7.2f} ms"
    )


async def bench(n: int, backend: str, transport: str) -> None:
    with MockSwarm(count=1, home=HOME, speedup=1.0) as swarm:
        ap = await connect(swarm.endpoint(0, transport), backend=backend, connect_timeout=10.0)
        try:
            await ap.wait_for(
                lambda t: t.has_position and t.home is not None and t.gps_fix >= 3, 10
            )
            await ap.set_mode("GUIDED")
            await ap.arm()
            await ap.takeoff(10.0)
            await ap.wait_for(lambda t: t.alt_rel > 9.5, 30)
            dlat = 4.0 / 6378137.0 * 180 / math.pi
            calls, rtts, hows = [], [], set()
            for i in tqdm(range(n), desc=f"goto ({backend}/{transport})", file=sys.stderr):
                t0 = time.perf_counter()
                res = await ap.goto(HOME[0] + dlat * (i % 2), HOME[1], 10.0)
                calls.append(time.perf_counter() - t0)
                if res.rtt_s is not None:
                    rtts.append(res.rtt_s)
                hows.add(res.how)
            acks = []
            if backend == "pymavlink":
                for _ in tqdm(range(n), desc="COMMAND_LONG ack", file=sys.stderr):
                    res = await ap.command_long(512, 242)  # REQUEST_MESSAGE(HOME_POSITION)
                    acks.append(res.rtt_s)
        finally:
            await ap.close()
    print(
        f"# bench_link: backend={backend} transport={transport} n={n} "
        f"confirmation={','.join(sorted(hows))}"
    )
    print(
        f"# machine: {platform.machine()} {os.cpu_count()} cpu, python {platform.python_version()}"
    )
    print(line("goto() call", calls))
    if rtts:
        print(line("goto send -> confirmation (rtt_s)", rtts))
    if acks:
        print(line("COMMAND_LONG -> COMMAND_ACK (rtt_s)", acks))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=500, help="gotos to time (default 500)")
    parser.add_argument("--backend", choices=["pymavlink", "mavsdk"], default="pymavlink")
    parser.add_argument("--transport", choices=["udp", "tcp"], default="udp")
    args = parser.parse_args()
    if args.n < 1:
        parser.error("--n must be at least 1")
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("mavsdk").setLevel(logging.ERROR)
    try:
        asyncio.run(bench(args.n, args.backend, args.transport))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
