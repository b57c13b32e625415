"""`swarm-companion mission start|abort|status`: the operator's commands over the bus."""

from __future__ import annotations

import argparse
import math
import sys
import time

from companion.mission import START_IN_S, AbortAction

ABORTS = [a.value for a in AbortAction]
STATUS_WAIT_S = 3.0  # `status` listens this long by default
WAIT_READY_S = 60.0  # `start --wait` without a start time: wait this long for every drone
CONFIRM_S = 3.0  # `start` without --wait: reports who confirmed after at most this long


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["start", "abort", "status"])
    p.add_argument("mission_file", nargs="?", help="mission file (TOML), for `start`")
    p.add_argument("--config", "-c", help="a TOML file with a [bus] table (as in drone.toml)")
    p.add_argument("--host", help="broker host (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="broker port (default 1883)")
    p.add_argument(
        "--mission-id", help="topic prefix swarm/<id>/ (default: the config's, or 'default')"
    )
    p.add_argument("--drone", default="", help="address one drone only (default: all)")
    p.add_argument(
        "--action",
        dest="abort_action",
        choices=ABORTS,
        default="rtl",
        help="what `abort` makes the drones do (default rtl)",
    )
    p.add_argument("--watch", action="store_true", help="`status`: refresh until Ctrl-C")
    p.add_argument(
        "--start-in",
        type=float,
        default=START_IN_S,
        metavar="SECONDS",
        help="`start`: the swarm enters coverage together this long after the start "
        f"(bus clock; default {START_IN_S:g}; 0: each drone as soon as it is airborne)",
    )
    p.add_argument(
        "--wait",
        type=float,
        nargs="?",
        const=-1.0,
        default=None,
        metavar="SECONDS",
        help=f"`status`: seconds to listen (default {STATUS_WAIT_S:g}); `start`: wait until "
        "every drone is ready, at most SECONDS (alone: until the start time; put it after "
        "the mission file), naming the "
        "ones that are not (exit status 1 then)",
    )


def bus_config(args: argparse.Namespace):
    """The [bus] table of ``--config`` (checked like the drones check theirs), with the
    command line's --host, --port, --mission-id on top (checked by the same rules)."""
    from pathlib import Path

    from companion.bus import BusConfig
    from companion.errors import ConfigError
    from geo import schema

    table: dict = {}
    where = schema.Where("", None, ConfigError)
    if args.config:
        where = schema.Where(Path(args.config).name, Path(args.config).parent, ConfigError)
        doc = schema.loads_toml(schema.read_text(args.config, where=where), where=where)
        table = doc.get("bus", {})
        if not isinstance(table, dict):
            raise where.fail("bus", f"must be a table, got {schema.kind(table)}")
        table = dict(table)
    for key, value in (("host", args.host), ("port", args.port), ("mission", args.mission_id)):
        if value is not None:
            table[key] = value
    return BusConfig.from_dict(table, where=where)


def render_table(reports: dict, now: float) -> str:
    """The operator's status table and a coverage progress bar."""
    head = f"{'drone':<10} {'state':<16} {'mode':<10} {'cell':<9} {'batt%':>6} {'link s':>7} {'found':>6} {'visited':>8} {'age s':>6}"
    lines = [head, "-" * len(head)]
    found = visited = 0
    for drone, rep in sorted(reports.items()):
        st = rep.status
        cell = "-" if st.cell is None else f"{st.cell[0]},{st.cell[1]}"
        batt = "-" if not math.isfinite(st.battery_pct) else f"{st.battery_pct:.0f}"
        link = "-" if not math.isfinite(st.link_age_s) else f"{st.link_age_s:.1f}"
        lines.append(
            f"{drone:<10} {st.state:<16} {st.mode:<10} {cell:<9} {batt:>6} {link:>7} "
            f"{st.found:>6} {st.visited:>8} {max(0.0, now - rep.stamp):>6.1f}"
        )
        found, visited = max(found, st.found), max(visited, st.visited)
    width = 30
    frac = visited / found if found else 0.0
    bar = "#" * round(frac * width) + "." * (width - round(frac * width))
    from companion.bus.operator import is_ready

    ready = sorted(d for d, rep in reports.items() if is_ready(rep.status.state))
    waiting = sorted(set(reports) - set(ready))
    lines.append(
        f"ready {len(ready)}/{len(reports)}"
        + (f"; not ready: {' '.join(waiting)}" if waiting else "")
    )
    lines.append(f"coverage [{bar}] {visited}/{found} points visited")
    return "\n".join(lines)


def render_start(
    sent, drones: list[str], confirmed: list[str], ready: list[str], waiting: dict, now_s: float
) -> str:
    """Who confirmed a start, who is ready, who is not (and in which state)."""
    from companion.bus.clock import to_s

    n = len(drones)
    if sent.start_at_us:
        at = to_s(sent.start_at_us)
        when = time.strftime("%H:%M:%S", time.gmtime(at))
        left = at - now_s
        lines = [
            f"the swarm enters coverage at {when} UTC (bus clock), "
            + (f"in {left:.0f} s" if left >= 0 else f"{-left:.0f} s ago")
        ]
    else:
        lines = ["no start time: each drone enters coverage as soon as it is ready"]
    lines.append(f"confirmed {len(confirmed)}/{n}: {' '.join(confirmed) or '-'}")
    lines.append(f"ready {len(ready)}/{n}: {' '.join(ready) or '-'}")
    if waiting:
        lines.append("not ready: " + ", ".join(f"{d} ({why})" for d, why in waiting.items()))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import asyncio

    from companion.bus import OperatorClient
    from companion.bus.operator import check_mission_text
    from geo.schema import Rule, check_args
    from swarm_companion.errors import UsageError

    rules = {"start_in": (float, Rule(ge=0.0, lt=3600.0))}
    if args.wait is not None and args.wait != -1.0:
        rules["wait"] = (float, Rule(ge=0.0))
    check_args(args, rules, error=UsageError)
    cfg = bus_config(args)
    if args.action == "start":
        if not args.mission_file:
            raise UsageError("mission start needs a mission file")
        from geo.mission import load_mission

        # checked as `mission-file check` and the drones check it (area.file relative to the
        # mission's folder, the grid against this bus's summary_k); the swarm gets the
        # self-contained copy, which a drone loads without touching its own files
        mission = load_mission(args.mission_file, summary_k=cfg.summary_k)
        if args.drone:
            mission.drone(args.drone)  # GeoError (exit 2) for a drone the mission does not have
        text = mission.to_toml()
        check_mission_text(text)
        drones = [args.drone] if args.drone else list(mission.drone_ids)

    async def main() -> int:
        async with OperatorClient(cfg) as op:
            if not await op.wait_connected(cfg.connect_timeout_s):
                raise UsageError(
                    op.refused
                    or f"no broker at {cfg.host}:{cfg.port} ({op.last_error or 'timeout'})"
                )
            if args.action == "start":
                return await start(op, text, drones)
            if args.action == "abort":
                await op.abort(args.abort_action, drones=args.drone)
                print(
                    f"abort ({args.abort_action}) sent to {args.drone or 'all drones'} on {cfg.prefix}"
                )
                return 0
            reports: dict = {}
            wait = STATUS_WAIT_S if args.wait is None or args.wait < 0 else args.wait
            deadline = time.time() + wait

            async def collect() -> None:
                async for rep in op.status():
                    reports[rep.drone] = rep

            task = asyncio.create_task(collect())
            try:
                while args.watch or time.time() < deadline:
                    await asyncio.sleep(
                        min(1.0, max(0.0, deadline - time.time())) if not args.watch else 1.0
                    )
                    if args.watch:
                        sys.stdout.write(
                            "\x1b[2J\x1b[H" + render_table(reports, time.time()) + "\n"
                        )
                        sys.stdout.flush()
            finally:
                task.cancel()
            if not args.watch:
                print(render_table(reports, time.time()))
            return 0 if reports else 1

    async def start(op, text: str, drones: list[str]) -> int:
        """Send the start, then say who confirmed and who is ready (with --wait: until all
        are ready or the timeout; exit status 1 if some are not)."""
        from companion.bus.clock import to_s
        from companion.bus.operator import start_progress

        sent = await op.start(text, drones=args.drone, start_in=args.start_in or None)
        print(f"mission start sent to {args.drone or 'all drones'} on {cfg.prefix}")
        if args.wait is None:
            deadline = time.monotonic() + CONFIRM_S
        elif args.wait < 0:  # --wait alone: until the start time (none: WAIT_READY_S)
            left = to_s(sent.start_at_us) - op.clock.now() if sent.start_at_us else WAIT_READY_S
            deadline = time.monotonic() + max(0.0, left)
        else:
            deadline = time.monotonic() + args.wait
        while True:
            confirmed, ready, waiting = start_progress(op.latest, drones, sent.stamp_us)
            done = not waiting if args.wait is not None else len(confirmed) == len(drones)
            if done or time.monotonic() >= deadline:
                break
            await asyncio.sleep(0.2)
        print(render_start(sent, drones, confirmed, ready, waiting, op.clock.now()))
        if args.wait is not None and waiting:
            print(
                f"not ready: {', '.join(waiting)}",
                file=sys.stderr,
            )
            return 1
        return 0

    return asyncio.run(main())
