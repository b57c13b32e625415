"""Fault matrix benchmark (issue 14): time from a fault to the companion's reaction.

    python bench/bench_faults.py                  # every fault once
    python bench/bench_faults.py --runs 3 --only failsafe_land,external_mode --json out.json

One companion in-process, its mock ArduCopter (speed-up 4) over real MAVLink (UDP) and a
real Mosquitto broker (tests/service/fault_rig.py). The drone is flown to ``cover``, the
fault injected, and three instants are taken on the companion's monotonic clock:

  noticed   the supervisor's finding (or, for a lost link, the link-loss path's)
  released  the bus goodbye (peers take the drone's points)
  state     the mission state that says so (preempted, failsafe, failed, returning)

Times are wall seconds from the fault as the companion sees it: for faults the autopilot
itself turns into a mode change (GPS loss -> EKF failsafe LAND) from that mode change
(polled from the mock's truth every 5 ms); for a reboot from the injection and, second
figure, from the autopilot talking again; for a dead companion, the time its vehicle
takes to enter RTL by its own GCS failsafe (FS_GCS_TIMEOUT, simulated seconds / 4).
Every run ends with the vehicle's own state: "armed after" must be 0.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import logging
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion.autopilot import CommandTimeout  # noqa: E402
from companion.config import SafetySection  # noqa: E402
from companion.mission import State  # noqa: E402
from companion.supervisor import Fault  # noqa: E402
from tests.service.fault_rig import SPEEDUP, FaultRig  # noqa: E402

# the finding that counts as "noticed" for each fault
KIND = {
    "failsafe_land": Fault.AUTOPILOT_FAILSAFE,
    "external_mode": Fault.EXTERNAL_MODE,
    "external_land": Fault.EXTERNAL_MODE,
    "external_disarm": Fault.EXTERNAL_DISARM,
    "reboot_2s": Fault.REBOOT,
    "reboot_8s": Fault.REBOOT,
    "link_lost": Fault.TELEMETRY_STALE,
    "command_failing": Fault.COMMAND_FAILING,
}
FAULTS = (
    "failsafe_land",
    "external_mode",
    "external_land",
    "external_disarm",
    "reboot_2s",
    "reboot_8s",
    "link_lost",
    "command_failing",
    "dead_companion",
)


@dataclasses.dataclass
class Result:
    fault: str
    noticed_s: float | None
    released_s: float | None
    state_s: float | None
    state: str
    after_back_s: float | None  # reboot: noticed, from the autopilot talking again
    armed_after: bool


async def _poll(pred, timeout: float = 60.0, period: float = 0.005) -> float:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise TimeoutError("condition not met")
        await asyncio.sleep(period)
    return time.monotonic()


def _state_time(
    comp, since_wall: float, since_mono: float, states: tuple[State, ...]
) -> float | None:
    for t, st, _ in comp.sm.history:
        if t >= since_wall and st in states:
            return t - since_wall
    return None


async def run_one(fault: str, tmp: Path) -> Result:
    safety = SafetySection(gcs_failsafe_timeout_s=10.0)
    async with FaultRig(tmp, safety=safety) as rig:
        await rig.start()
        await rig.until(
            lambda: rig.comp.sm.state == State.COVER and rig.comp.target is not None, 90, "cover"
        )
        comp, f = rig.comp, rig.faults
        t0, w0, back = time.monotonic(), time.time(), None
        states: tuple[State, ...] = (State.PREEMPTED,)
        if fault == "failsafe_land":
            f.gps_loss(600)
            t0 = await _poll(lambda: rig.state.mode == "LAND")
            w0 = time.time()
            states = (State.FAILSAFE,)
        elif fault == "external_mode":
            f.external_mode("LOITER")
        elif fault == "external_land":
            f.external_land()
        elif fault == "external_disarm":
            f.external_disarm(force=True)
        elif fault.startswith("reboot"):
            f.reboot((2.0 if fault == "reboot_2s" else 8.0) * SPEEDUP)
            states = (State.FAILED,)
            await _poll(lambda: rig.state.rebooting, 5)
            back = await _poll(lambda: not rig.state.rebooting, 30)
        elif fault == "link_lost":
            f.link_drop(12.0 * SPEEDUP)
            states = ()
        elif fault == "command_failing":

            async def refuse(*args):
                raise CommandTimeout("goto (SET_POSITION_TARGET_GLOBAL_INT echo)", 4, 1.0)

            comp.ap.goto = refuse
            states = (State.RETURNING,)
        elif fault == "dead_companion":
            await rig.kill()
            t_rtl = await _poll(lambda: rig.state.mode == "RTL", 60, 0.01)
            await rig.until(lambda: not rig.state.armed, 120, "landed")
            return Result(fault, t_rtl - t0, None, None, "vehicle RTL (GCS failsafe)", None, False)
        await rig.until(
            lambda: comp.released_at is not None and comp.released_at >= t0, 60, "released"
        )
        if fault.startswith("reboot"):
            await rig.until(lambda: comp.sm.state == State.FAILED, 30, "failed")
        noticed = [t for t, found in comp.sup.findings if t >= t0 and found.fault == KIND[fault]]
        noticed_s = noticed[0] - t0 if noticed else comp.released_at - t0
        state_s = _state_time(comp, w0, t0, states) if states else None
        if states and state_s is None:
            await rig.until(lambda: comp.sm.state in states, 30, "state")
            state_s = _state_time(comp, w0, t0, states)
        res = Result(
            fault,
            noticed_s,
            comp.released_at - t0,
            state_s,
            str(comp.sm.state),
            (noticed[0] - back) if (back and noticed) else None,
            False,
        )
        if (
            comp.sm.state in (State.PREEMPTED, State.COVER)
            and rig.state.armed
            and not rig.state.landed
        ):
            await rig.op.abort("rtl")  # the operator ends it (obeyed in preempted too)
    res.armed_after = bool(rig.final.armed)
    return res


def fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


async def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--only", default="", help="comma-separated subset of: " + ", ".join(FAULTS))
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    faults = [x for x in args.only.split(",") if x] or list(FAULTS)
    bad = set(faults) - set(FAULTS)
    if bad:
        ap.error(f"unknown fault(s): {', '.join(sorted(bad))}")
    results: list[Result] = []
    with tempfile.TemporaryDirectory() as d:
        for fault in faults:
            for k in range(args.runs):
                r = await run_one(fault, Path(d) / f"{fault}-{k}")
                results.append(r)
                print(
                    f"  {fault:16s} run {k + 1}: noticed {fmt(r.noticed_s)} s, released {fmt(r.released_s)} s, "
                    f"state {fmt(r.state_s)} s -> {r.state}",
                    file=sys.stderr,
                    flush=True,
                )
    print(
        f"# bench_faults: {platform.node()} {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, mock speed-up {SPEEDUP:g}, {args.runs} run(s) each (median, max)\n"
    )
    print("| fault | noticed s | released s | state s | state | armed after |")
    print("|---|---|---|---|---|---|")
    for fault in faults:
        rs = [r for r in results if r.fault == fault]

        def agg(name: str, rs: list[Result] = rs) -> str:
            xs = [getattr(r, name) for r in rs if getattr(r, name) is not None]
            return (
                "-"
                if not xs
                else (
                    f"{statistics.median(xs):.2f}"
                    if len(xs) == 1
                    else f"{statistics.median(xs):.2f} ({max(xs):.2f})"
                )
            )

        extra = ""
        if any(r.after_back_s is not None for r in rs):
            extra = f" ({agg('after_back_s')} after it talked again)"
        print(
            f"| {fault} | {agg('noticed_s')}{extra} | {agg('released_s')} | {agg('state_s')} | "
            f"{rs[-1].state} | {sum(r.armed_after for r in rs)} |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps([dataclasses.asdict(r) for r in results], indent=1))
    return 0 if not any(r.armed_after for r in results) else 1


if __name__ == "__main__":
    sys.exit(asyncio.run(main()))
