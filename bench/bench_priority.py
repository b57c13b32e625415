"""Do the mock autopilots keep real time under many busy companions? (issue 16, 50+ drones)

The simulation serves every mock vehicle from one process; the companions are N other
processes, each in a session of its own (as `swarm-companion sim` starts them). This
bench stands N companion-like burners (busy 20 ms, asleep 20 ms, each in its own
session) beside a 50-vehicle MockSwarm in this process, and measures a COMMAND_LONG
(REQUEST_MESSAGE) -> COMMAND_ACK round trip to vehicle 1 every 50 ms, and how fast the
swarm's simulated time ran against the wall (1.00 = real time at its speed-up), with the
burners

* ``same``: at this process's priority;
* ``nice``: ``nice`` levels below it, by their process nice only (os.setpriority);
* ``sim``: as the sim lowers its companions (sitl_harness.sim.lower_priority: the
  process nice and its session's autogroup nice).

    python bench/bench_priority.py                          # 50 burners, nice 10, 15 s each
    python bench/bench_priority.py --burners 100 --nice 13

It loads every core for the whole run: other work on the machine slows it and is slowed.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from sitl_harness.mock_autopilot import MockSwarm  # noqa: E402
from sitl_harness.sim import lower_priority  # noqa: E402

BURN = "import time\nwhile True:\n t = time.time()\n while time.time() - t < 0.02: pass\n time.sleep(0.02)\n"
SPEEDUP = 4.0


def burners(n: int, mode: str, nice: int) -> list[subprocess.Popen]:
    procs = []
    for _ in range(n):
        p = subprocess.Popen([sys.executable, "-c", BURN], start_new_session=True)
        if mode == "nice":
            os.setpriority(
                os.PRIO_PROCESS, p.pid, min(19, os.getpriority(os.PRIO_PROCESS, 0) + nice)
            )
        elif mode == "sim":
            problem = lower_priority(p.pid, nice)
            if problem:
                raise SystemExit(f"bench_priority: {problem}")
        procs.append(p)
    return procs


def round_trips(swarm: MockSwarm, seconds: float) -> tuple[list[float], int]:
    """Round trips (s) of REQUEST_MESSAGE to vehicle 1, one every 50 ms; and how many got
    no ACK within 2 s."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(2.0)
    mav = mavlink.MAVLink(None, 255, 190)
    addr = ("127.0.0.1", swarm.vehicles[0].udp_port)
    rtt, lost = [], 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        msg = mavlink.MAVLink_command_long_message(
            1,
            1,
            mavlink.MAV_CMD_REQUEST_MESSAGE,
            0,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
            0,
            0,
            0,
            0,
            0,
            0,
        )
        t = time.monotonic()
        sock.sendto(msg.pack(mav), addr)
        while True:
            try:
                data, _ = sock.recvfrom(4096)
            except TimeoutError:
                lost += 1
                break
            if data[7:10] == mavlink.MAVLINK_MSG_ID_COMMAND_ACK.to_bytes(3, "little"):
                rtt.append(time.monotonic() - t)
                break
        time.sleep(0.05)
    sock.close()
    return rtt, lost


def one(mode: str, n: int, nice: int, seconds: float) -> str:
    procs = burners(n, mode, nice)
    swarm = MockSwarm(50, speedup=SPEEDUP).start()
    try:
        time.sleep(2.0)
        sim0, wall0 = swarm.sim_time(), time.monotonic()
        rtt, lost = round_trips(swarm, seconds)
        speed = (swarm.sim_time() - sim0) / (time.monotonic() - wall0) / SPEEDUP
        load = os.getloadavg()[0]
    finally:
        swarm.stop()
        for p in procs:
            p.kill()
            p.wait()
    rtt.sort()

    def q(f: float) -> str:
        return f"{1000 * rtt[min(len(rtt) - 1, int(f * len(rtt)))]:.1f}" if rtt else "-"

    return (
        f"| {mode} | {n} | {nice if mode != 'same' else 0} | {len(rtt)} | {q(0.5)} / {q(0.99)} / {q(1.0)} | "
        f"{lost} | {speed:.2f} | {load:.1f} |"
    )


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--burners", type=int, default=50)
    ap.add_argument(
        "--nice", type=int, default=10, help="nice levels below this process (default 10)"
    )
    ap.add_argument("--seconds", type=float, default=15.0, help="per mode (default 15)")
    ap.add_argument("--modes", default="same,nice,sim")
    a = ap.parse_args()
    print(
        "| burners | n | nice | round trips | round trip ms p50 / p99 / max | no ACK in 2 s | "
        "sim speed (1 = real time) | load |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for mode in a.modes.split(","):
        print(one(mode.strip(), a.burners, a.nice, a.seconds), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
