"""A rig for the supervisor's fault tests and bench/bench_faults.py: one companion
in-process, its mock ArduCopter over real MAVLink (UDP), a real Mosquitto broker, and the
operator's client.

    async with FaultRig(tmp_path, safety=SafetySection(...)) as rig:
        await rig.start()                           # the operator's `mission start`
        await rig.until(lambda: rig.comp.sm.state == State.COVER)
        rig.faults.gps_loss(60)                     # sitl_harness/autopilot/faults.py
        ...
    rig.final                                       # the vehicle's VehicleState at the end

Leaving the block stops the companion, waits (bounded) for the vehicle to be disarmed on
the ground and records ``final``: fault tests assert ``not rig.final.armed`` (issue 14:
0 vehicles left armed in any fault test).
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time
from pathlib import Path

from companion.bus import BusConfig, OperatorClient
from companion.config import SafetySection, ServiceConfig
from companion.service import Companion
from sitl_harness.mock_autopilot import MockSwarm
from tests.brokers import Mosquitto

HOME = (47.397742, 8.545594, 488.0)
SPEEDUP = 4.0
M_PER_DEG = 111_320.0


def offset(east_m: float, north_m: float, origin=HOME) -> tuple[float, float]:
    lat, lon = origin[0], origin[1]
    return lat + north_m / M_PER_DEG, lon + east_m / (M_PER_DEG * math.cos(math.radians(lat)))


def mission_toml(
    grid: int = 6,
    cell: float = 20.0,
    points=((1.5, 2.5), (4.5, 3.5)),
    cover_alt: float = 20.0,
    transit_speed: float = 8.0,
    cover_speed: float = 5.0,
    mission_id: str = "faults",
) -> str:
    """A grid x grid area of `cell` m cells whose south-west corner is 10 m north and
    half the area west of HOME (the launch point is outside it, as in the sim), with
    known interest points at `points` (cell units east, north of that corner)."""
    w = grid * cell
    sw = (-w / 2, 10.0)
    corners = [offset(sw[0] + e, sw[1] + n) for e, n in ((0, 0), (w, 0), (w, w), (0, w))]
    poly = ", ".join(f"[{lat:.8f}, {lon:.8f}]" for lat, lon in corners)
    lines = [
        "[mission]",
        f'id = "{mission_id}"',
        "",
        "[area]",
        f"polygon = [{poly}]",
        "",
        "[grid]",
        f"cell_size = {cell}",
        "rotation = 0.0",
        "",
        "[altitudes]",
        f"transit = {cover_alt + 10}",
        f"cover = {cover_alt}",
        "layer_spacing = 3.0",
        "",
        "[speeds]",
        f"transit = {transit_speed}",
        f"cover = {cover_speed}",
        "",
        "[navigation]",
        "acceptance_radius = 2.0",
        "",
        "[home]",
        f"lat = {HOME[0]}",
        f"lon = {HOME[1]}",
        f"alt_amsl = {HOME[2]}",
        "",
        "[[drones]]",
        'id = "d1"',
        "sysid = 1",
        "",
    ]
    for e, n in points:
        lat, lon = offset(sw[0] + e * cell, sw[1] + n * cell)
        lines += ["[[interest_points]]", f"lat = {lat:.8f}", f"lon = {lon:.8f}", ""]
    return "\n".join(lines)


class FaultRig:
    def __init__(
        self,
        tmp_path: Path,
        safety: SafetySection | None = None,
        *,
        speedup: float = SPEEDUP,
        warmup=None,
        params: dict | None = None,
        mission: str | None = None,
        companion_cls=Companion,
        exit_when_done: bool = False,
    ) -> None:
        self.dir = Path(tmp_path)
        self.safety = safety or SafetySection()
        self.speedup = speedup
        self.warmup = warmup
        self.params = params
        self.mission = mission or mission_toml()
        self.companion_cls = companion_cls
        self.exit_when_done = exit_when_done
        self.final = None
        self.killed = False
        self.peer = None

    async def __aenter__(self) -> FaultRig:
        (self.dir / "mq").mkdir(parents=True, exist_ok=True)
        self.mq = Mosquitto(self.dir / "mq").start()
        self.swarm = MockSwarm(
            1, HOME, speedup=self.speedup, homes=[HOME], warmup=self.warmup, params=self.params
        ).start()
        # the bus state (replay windows, clock) in the test's own folder, never the user's
        self.bus = BusConfig(port=self.mq.port, mission="faults", state_dir=str(self.dir / "state"))
        cfg = ServiceConfig(base_dir=str(self.dir), bus=self.bus, safety=self.safety)
        cfg = dataclasses.replace(
            cfg,
            drone=dataclasses.replace(cfg.drone, id="d1"),
            autopilot=dataclasses.replace(cfg.autopilot, url=self.swarm.endpoint(0, "udp")),
        )
        self.comp = self.companion_cls(cfg, exit_when_done=self.exit_when_done)
        self.task = asyncio.create_task(self.comp.run())
        self.op = await OperatorClient(self.bus).__aenter__()
        await self.until(
            lambda: (
                self.comp.ap is not None
                and self.comp.bus is not None
                and self.comp.bus.connected.is_set()
            ),
            30.0,
        )
        return self

    async def __aexit__(self, *exc) -> None:
        try:
            if not self.killed:
                self.comp.stop.set()
                await asyncio.wait_for(self.task, 60)
            # the vehicle's own end: on the ground, disarmed (RTL/LAND take a while)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 60 and (self.state.armed or not self.state.landed):
                await asyncio.sleep(0.1)
            self.final = self.state
        finally:
            if self.peer is not None:
                await self.peer.__aexit__(None, None, None)
            await self.op.__aexit__(None, None, None)
            if not self.task.done():
                self.task.cancel()
            self.swarm.stop()
            self.mq.stop()

    # ---------------------------------------------------------------- helpers
    @property
    def faults(self):
        return self.swarm.faults(0)

    @property
    def state(self):
        return self.swarm.state(0)

    async def start(self, text: str | None = None) -> None:
        await self.op.start(text or self.mission)

    async def until(self, pred, timeout: float = 60.0, what: str = "condition") -> None:
        t0 = time.monotonic()
        while not pred():
            if self.task.done() and not self.killed:
                self.task.result()  # raise what killed the companion
                raise AssertionError(f"companion exited while waiting for {what}")
            if time.monotonic() - t0 > timeout:
                raise TimeoutError(
                    f"{what} not met; state {self.comp.sm.state} ({self.comp.sm.reason}), "
                    f"vehicle {self.state.mode} armed={self.state.armed}"
                )
            await asyncio.sleep(0.05)

    async def add_peer(self, grid: int = 6):
        """A second drone's bus ("d2") on the same mission: what the peers believe of d1."""
        from companion.bus import PeerBus, SharedMap

        self.peer = await PeerBus(self.bus, "d2", SharedMap(grid, grid, owner="d2")).__aenter__()
        return self.peer

    def d1_claims(self) -> bool:
        """True while the peer counts on d1 (live, with a claimed target)."""
        return self.peer is not None and "d1" in self.peer.smap.claimed_targets()

    async def kill(self) -> None:
        """The companion dies (no RTL, no goodbye): its task is cancelled, the link closed,
        its heartbeats stop."""
        self.killed = True
        self.task.cancel()
        await asyncio.gather(self.task, return_exceptions=True)
        if self.comp.ap is not None:
            await self.comp.ap.close()
