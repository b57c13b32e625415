"""`swarm-companion link`: connect to an autopilot and show what the link sees.

    swarm-companion link udpout:127.0.0.1:14550 [--seconds 5] [--flavour px4]
                         [--backend mavsdk] [--signing-key HEX] [--tlog out.tlog]

Prints one telemetry line per second, then the link counters. Exit status 1 when
nothing answers (no heartbeat within --connect-timeout), 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "url", help="connection string: udpin:, udpout:, tcp:, tcpin:HOST:PORT or /dev/tty...,BAUD"
    )
    parser.add_argument(
        "--flavour", default="ardupilot", help="ardupilot or px4 (default ardupilot)"
    )
    parser.add_argument(
        "--backend", default="pymavlink", help="pymavlink or mavsdk (default pymavlink)"
    )
    parser.add_argument("--signing-key", default="", help="MAVLink 2 signing key, 64 hex digits")
    parser.add_argument("--seconds", type=float, default=5.0, help="how long to watch (default 5)")
    parser.add_argument(
        "--connect-timeout", type=float, default=10.0, help="seconds to wait for a heartbeat"
    )
    parser.add_argument(
        "--tlog", default="", help="record the link to this .tlog (pymavlink backend)"
    )


def _fmt(x: float, nd: int = 1) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{nd}f}"


async def _watch(args: argparse.Namespace) -> int:
    from companion.autopilot import LinkConfig, NotConnected

    cfg = LinkConfig.from_mapping(
        {
            "url": args.url,
            "flavour": args.flavour,
            "backend": args.backend,
            "signing_key": args.signing_key,
            "tlog": args.tlog,
            "connect_timeout": args.connect_timeout,
        }
    )
    try:
        ap = await cfg.connect()
    except NotConnected as exc:
        print(f"swarm-companion: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        from swarm_companion.errors import UsageError

        raise UsageError(str(exc)) from None
    try:
        print(f"connected: sysid {ap.sysid} via {cfg.url} ({cfg.backend}, {cfg.flavour})")
        loop = asyncio.get_running_loop()
        end = loop.time() + args.seconds
        while (left := end - loop.time()) > 0:
            await asyncio.sleep(min(1.0, left))
            t = ap.telemetry
            print(
                f"mode={t.mode} armed={t.armed} lat={_fmt(t.lat, 7)} lon={_fmt(t.lon, 7)} "
                f"alt_rel={_fmt(t.alt_rel)} m yaw={_fmt(math.degrees(t.yaw) if math.isfinite(t.yaw) else t.yaw)} deg "
                f"battery={_fmt(t.battery_pct, 0)}% {_fmt(t.battery_v, 2)} V gps_fix={t.gps_fix} "
                f"link_ok={ap.link_ok} heartbeat_age={ap.heartbeat_age:.2f} s"
            )
        s = ap.stats
        print(
            f"received={s.received} sent={s.sent} bad_data={s.bad_data} bad_signature={s.bad_signature} "
            f"parse_errors={s.parse_errors} foreign={s.foreign} link_losses={s.link_losses}"
        )
    finally:
        await ap.close()
    return 0


def run(args: argparse.Namespace) -> int:
    from swarm_companion.errors import UsageError

    if not (args.seconds >= 0 and math.isfinite(args.seconds)):
        raise UsageError("--seconds must be a number >= 0")
    return asyncio.run(_watch(args))
