"""`swarm-companion harness autopilots`: run N mock ArduCopters until Ctrl-C.

Prints one line per vehicle with its system id and endpoints, so MAVProxy,
QGroundControl, MAVSDK or the companion can connect (UDP: send to the port, the mock
answers the sender; TCP: connect).
"""

from __future__ import annotations

import argparse

from swarm_companion.errors import UsageError


def _key(text: str) -> bytes:
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise UsageError("--signing-key must be 64 hex digits (a 32-byte key)") from None
    if len(key) != 32:
        raise UsageError("--signing-key must be 64 hex digits (a 32-byte key)")
    return key


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--count", type=int, default=5, help="number of vehicles (default 5)")
    parser.add_argument(
        "--home",
        default="47.397742,8.545594,488.0",
        help="LAT,LON,ALT_AMSL of vehicle 1's home (default Zurich SITL home)",
    )
    parser.add_argument(
        "--spacing", type=float, default=5.0, help="metres east between homes (default 5)"
    )
    parser.add_argument(
        "--speedup", type=float, default=1.0, help="simulated seconds per wall second (default 1)"
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    parser.add_argument(
        "--base-port",
        type=int,
        default=None,
        help="vehicle i: UDP BASE+10i, TCP BASE+10i+1 (default: ephemeral ports)",
    )
    parser.add_argument(
        "--sysid-base", type=int, default=1, help="system id of the first vehicle (default 1)"
    )
    parser.add_argument(
        "--signing-key",
        default=None,
        help="64 hex digits: sign and require signing on all vehicles",
    )
    parser.add_argument(
        "--gps-lock",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="boot without a GPS fix (and home) for this long, like SITL (default 0)",
    )
    parser.add_argument(
        "--warmup",
        action="store_true",
        help="boot cold like ArduCopter 4.7 SITL: fix ~10 s, home ~18 s, armable ~40 s",
    )
    parser.add_argument("--tlog-dir", default=None, help="write vehicle_<sysid>.tlog files here")
    parser.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a parameter on every vehicle (repeatable), e.g. DISARM_DELAY=0",
    )


def _parse(args: argparse.Namespace) -> dict:
    try:
        lat, lon, alt = (float(x) for x in args.home.split(","))
    except ValueError:
        raise UsageError("--home must be LAT,LON,ALT_AMSL, e.g. 47.397742,8.545594,488") from None
    params: dict[str, float] = {}
    for item in args.param:
        name, sep, value = item.partition("=")
        try:
            params[name.strip().upper()] = float(value)
        except ValueError:
            raise UsageError(f"--param {item!r}: expected NAME=NUMBER") from None
        if not sep:
            raise UsageError(f"--param {item!r}: expected NAME=NUMBER")
    if args.base_port is not None and not 1024 <= args.base_port <= 65535 - 10 * args.count:
        raise UsageError("--base-port must leave room for 10 ports per vehicle below 65536")
    return dict(
        count=args.count,
        home=(lat, lon, alt),
        speedup=args.speedup,
        spacing_m=args.spacing,
        host=args.host,
        base_port=args.base_port,
        sysid_base=args.sysid_base,
        signing_keys=_key(args.signing_key) if args.signing_key else None,
        params=params or None,
        tlog_dir=args.tlog_dir,
        gps_lock_s=args.gps_lock,
        warmup=args.warmup,
    )


def run(args: argparse.Namespace) -> int:
    import signal
    import threading

    from sitl_harness.mock_autopilot import MockSwarm

    kwargs = _parse(args)
    try:
        swarm = MockSwarm(**kwargs)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"cannot bind the mock's ports: {exc}") from None
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    swarm.start()
    try:
        print(
            f"{len(swarm.vehicles)} mock ArduCopter(s), speedup x{swarm.speedup:g}; Ctrl-C to stop",
            flush=True,
        )
        for i, v in enumerate(swarm.vehicles):
            print(
                f"sysid {v.sysid:3d}  udp {swarm.endpoint(i, 'udp')}  tcp {swarm.endpoint(i, 'tcp')}"
                f"  mavsdk {swarm.endpoint(i, 'udp', 'mavsdk')}",
                flush=True,
            )
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        swarm.stop()
    return 0
