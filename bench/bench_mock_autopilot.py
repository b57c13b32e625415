"""Mock-autopilot capacity: how many vehicles sustain the companion's telemetry set.

    python bench/bench_mock_autopilot.py                      # sweep 1, 10, 25, 50, 100 vehicles
    python bench/bench_mock_autopilot.py --counts 50 --seconds 20

The mock runs as its own process through the real CLI (``swarm-companion harness
autopilots --count N``), so its CPU is measured alone (utime + stime from /proc).
This process is N lightweight GCS clients on UDP, one per vehicle: each sends a 1 Hz
heartbeat and asks, by SET_MESSAGE_INTERVAL, for what the companion's link asks for
(GLOBAL_POSITION_INT and ATTITUDE at 10 Hz, SYS_STATUS / GPS_RAW_INT /
POSITION_TARGET_GLOBAL_INT at 2 Hz, BATTERY_STATUS / EXTENDED_SYS_STATE / EKF_STATUS_REPORT
at 1 Hz, HOME_POSITION at 0.5 Hz, plus HEARTBEAT 1 Hz; as on ArduCopter,
POSITION_TARGET_GLOBAL_INT comes only once the gotos give a target). Packets are counted by
message id from the MAVLink 2 header, not decoded, so the clients stay cheap. A vehicle count is
"sustained" when every vehicle gets >= 95 % of the requested 10 Hz of both
GLOBAL_POSITION_INT and ATTITUDE. Meanwhile a separate client measures the
COMMAND_LONG (REQUEST_MESSAGE) -> COMMAND_ACK round trip to vehicle 1 at 20 Hz.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import resource
import selectors
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402
from tqdm import tqdm  # noqa: E402

M = mavlink
STREAMS = {  # what companion.autopilot asks for (msg id -> Hz)
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
    M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: 2.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 1.0,
}
FAST = (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_ATTITUDE)
CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process, in seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))] if s else math.nan


def start_mock(count: int) -> tuple[subprocess.Popen, list[tuple[int, tuple[str, int]]]]:
    cmd = [
        sys.executable,
        "-m",
        "swarm_companion.cli",
        "--log-level",
        "WARNING",
        "harness",
        "autopilots",
        "--count",
        str(count),
        "--param",
        "DISARM_DELAY=0",
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    endpoints = []
    assert proc.stdout is not None
    while len(endpoints) < count:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the mock exited early (status {proc.poll()})")
        m = re.match(r"sysid\s+(\d+)\s+udp udpout:([\d.]+):(\d+)", line)
        if m:
            endpoints.append((int(m.group(1)), (m.group(2), int(m.group(3)))))
    return proc, endpoints


def goto(gcs: mavlink.MAVLink, sysid: int, lat: float, lon: float) -> bytes:
    return gcs.set_position_target_global_int_encode(
        0,
        sysid,
        1,
        M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        0b110111111000,
        int(lat * 1e7),
        int(lon * 1e7),
        10.0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
    ).pack(gcs)


def run(count: int, seconds: float, warmup: float) -> dict:
    proc, endpoints = start_mock(count)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    sel = selectors.DefaultSelector()
    socks = []
    try:
        for sysid, addr in endpoints:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.setblocking(False)
            s.connect(addr)
            s.send(gcs.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(gcs))
            for msg_id, hz in STREAMS.items():
                s.send(
                    gcs.command_long_encode(
                        sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0
                    ).pack(gcs)
                )
            # fly: GUIDED, arm, take off to 10 m (then gotos below keep every vehicle moving)
            s.send(
                gcs.command_long_encode(
                    sysid,
                    1,
                    M.MAV_CMD_DO_SET_MODE,
                    0,
                    M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                    4,
                    0,
                    0,
                    0,
                    0,
                    0,
                ).pack(gcs)
            )
            s.send(
                gcs.command_long_encode(
                    sysid, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
                ).pack(gcs)
            )
            s.send(
                gcs.command_long_encode(
                    sysid, 1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 10
                ).pack(gcs)
            )
            sel.register(s, selectors.EVENT_READ, sysid)
            socks.append(s)
        rtt_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rtt_sock.setblocking(False)
        rtt_sock.connect(endpoints[0][1])
        sel.register(rtt_sock, selectors.EVENT_READ, "rtt")
        rtt_gcs = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
        request = rtt_gcs.command_long_encode(
            endpoints[0][0],
            1,
            M.MAV_CMD_REQUEST_MESSAGE,
            0,
            M.MAVLINK_MSG_ID_HOME_POSITION,
            0,
            0,
            0,
            0,
            0,
            0,
        )
        counts: dict[int, dict[int, int]] = {sysid: {} for sysid, _ in endpoints}
        rtts: list[float] = []
        alt_mm: dict[int, int] = {}
        t_start = time.monotonic()
        t_measure = t_start + warmup
        t_end = t_measure + seconds
        cpu0 = None
        next_hb = t_start + 1.0
        n_hb = 0
        home_lat, home_lon = (
            47.397742,
            8.545594,
        )  # the CLI's default home (vehicle 1; others 5 m east)
        next_cmd = t_start + warmup
        sent_at = None
        measuring = False
        while (now := time.monotonic()) < t_end:
            if not measuring and now >= t_measure:
                measuring = True
                cpu0 = cpu_seconds(proc.pid)
                self0 = resource.getrusage(resource.RUSAGE_SELF)
                wall0 = now
                counts = {sysid: {} for sysid, _ in endpoints}
            if now >= next_hb:
                hb = gcs.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(
                    gcs
                )
                n_hb += 1
                for (sysid, _), s in zip(endpoints, socks, strict=True):
                    s.send(hb)
                    if n_hb % 4 == 0:  # a new goto every 4 s: 20 m north or back
                        s.send(
                            goto(gcs, sysid, home_lat + (n_hb // 4 % 2) * 20 / 111_195.0, home_lon)
                        )
                rtt_sock.send(
                    rtt_gcs.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(
                        rtt_gcs
                    )
                )
                next_hb += 1.0
            if measuring and sent_at is None and now >= next_cmd:
                rtt_sock.send(request.pack(rtt_gcs))
                sent_at = time.monotonic()
                next_cmd = sent_at + 0.05
            for key, _ in sel.select(0.01):
                sock = key.fileobj
                while True:
                    try:
                        data = sock.recv(2048)
                    except BlockingIOError:
                        break
                    if len(data) < 10 or data[0] != 0xFD:
                        continue
                    msg_id = data[7] | data[8] << 8 | data[9] << 16
                    if key.data == "rtt":
                        if msg_id == M.MAVLINK_MSG_ID_COMMAND_ACK and sent_at is not None:
                            rtts.append(time.monotonic() - sent_at)
                            sent_at = None
                    elif measuring:
                        c = counts[key.data]
                        c[msg_id] = c.get(msg_id, 0) + 1
                        if msg_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:  # relative_alt, mm
                            payload = data[10 : 10 + data[1]].ljust(28, b"\0")
                            alt_mm[key.data] = max(
                                alt_mm.get(key.data, 0),
                                int.from_bytes(payload[16:20], "little", signed=True),
                            )
        wall = time.monotonic() - wall0
        cpu = cpu_seconds(proc.pid) - cpu0
        self1 = resource.getrusage(resource.RUSAGE_SELF)
        client_cpu = self1.ru_utime + self1.ru_stime - self0.ru_utime - self0.ru_stime
    finally:
        for s in socks:
            s.close()
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
    fast_rates = [c.get(m, 0) / wall for c in counts.values() for m in FAST]
    total = sum(sum(c.values()) for c in counts.values()) / wall
    return {
        "vehicles": count,
        "min_fast_hz": min(fast_rates),
        "mean_fast_hz": statistics.fmean(fast_rates),
        "packets_per_s": total,
        "mock_cpu_pct": 100.0 * cpu / wall,
        "client_cpu_pct": 100.0 * client_cpu / wall,
        "rtt_p50_ms": 1e3 * pct(rtts, 0.5),
        "rtt_p99_ms": 1e3 * pct(rtts, 0.99),
        "rtt_n": len(rtts),
        "airborne": sum(a > 5000 for a in alt_mm.values()),
        "sustained": min(fast_rates) >= 0.95 * 10.0,
    }


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--counts", default="1,10,25,50,100", help="vehicle counts to try (comma separated)"
    )
    ap.add_argument(
        "--seconds", type=float, default=10.0, help="measuring window per count (default 10)"
    )
    ap.add_argument(
        "--warmup", type=float, default=3.0, help="seconds before measuring (default 3)"
    )
    ap.add_argument("--json", default=None, help="also write the figures to this file")
    args = ap.parse_args()
    counts = [int(c) for c in args.counts.split(",")]
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    rows = []
    try:
        for n in tqdm(counts, desc="vehicle counts", file=sys.stderr):
            rows.append(run(n, args.seconds, args.warmup))
    except KeyboardInterrupt:
        print("interrupted; figures so far:", file=sys.stderr)
    print(
        "| vehicles | flying | min GPI/ATT rate (Hz) | packets/s received | mock CPU (% of a core) | "
        "client CPU | cmd->ack p50 / p99 (ms) | sustained |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['vehicles']} | {r['airborne']} | {r['min_fast_hz']:.2f} | {r['packets_per_s']:.0f} | {r['mock_cpu_pct']:.0f} | "
            f"{r['client_cpu_pct']:.0f} | {r['rtt_p50_ms']:.2f} / {r['rtt_p99_ms']:.2f} (n={r['rtt_n']}) | {'yes' if r['sustained'] else 'no'} |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
