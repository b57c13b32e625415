"""The companion service: one asyncio process per drone (`swarm-companion run`).

One drone's data, end to end::

    autopilot --MAVLink--> Telemetry --geo.CoverageGrid.to_cell--> own cell --+
    camera --companion.perception--> InterestPoint (cell) --------------------+--> SharedMap <--MQTT--> peers
    planner tick: SharedMap + own cell -> companion.planner (observation -> policy -> next cell)
        -> companion.planner.waypoint_for (area check) -> Autopilot.goto(lat, lon, alt)

The mission runs in two phases inside the ``cover`` state. *Survey*: each drone flies
a boustrophedon over its own band of columns while its camera finds damaged buildings.
*Coverage* (the paper's problem): once every live drone has flown its survey route, the
shared policy sends the drones cell by cell until every found point is visited; a point
counts as visited when a drone stands on its cell during this phase. Then every drone
returns to launch. Missions with known interest points (or ``planner.survey = false``)
start with the coverage phase.

Safety: waypoints are made only by waypoint_for (never outside the area); every drone
has its own altitude layer; a lost autopilot link releases the drone's claims after
``safety.autopilot_timeout_s``; a lost bus keeps the drone flying on its last map (or
returns it, ``safety.bus_lost_action = "rtl"``); low battery returns the drone and
releases its points; SIGTERM/SIGINT leave an airborne vehicle in the abort action's mode
(RTL by default), never mid-command.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import logging
import math
import signal
import time
from collections import deque
from dataclasses import dataclass, field

from companion.config import ServiceConfig
from companion.errors import MissionError, ConfigError
from companion.mission import MissionStateMachine, State, TransitionError
from companion.planner import Planner, UnsafeTarget, canonical_agents, survey_route, waypoint_for

log = logging.getLogger("companion.service")

Cell = tuple[int, int]
STATUS_PERIOD_S = 1.0  # own state to the peers, status report to the operator


@dataclass
class CoverStats:
    """What the drone measured of the coverage phase (reported in its status/log)."""

    started: float | None = None  # time.time() the coverage phase began
    start_cell: Cell | None = None
    moves: int = 0  # cells moved by policy decisions
    finished: float | None = None
    visited_by_me: list[Cell] = field(default_factory=list)


class PoseHistory:
    """Recent camera poses by monotonic stamp, for geolocating frames taken a moment ago."""

    def __init__(self, maxlen: int = 600) -> None:
        self._stamps: deque[float] = deque(maxlen=maxlen)
        self._poses: deque = deque(maxlen=maxlen)

    def add(self, stamp: float, pose) -> None:
        if self._stamps and stamp <= self._stamps[-1]:
            return
        self._stamps.append(stamp)
        self._poses.append(pose)

    def at(self, stamp: float, max_gap: float = 1.0):
        if not self._stamps:
            return None
        i = bisect.bisect_left(self._stamps, stamp)
        best = min((j for j in (i - 1, i) if 0 <= j < len(self._stamps)),
                   key=lambda j: abs(self._stamps[j] - stamp))
        return self._poses[best] if abs(self._stamps[best] - stamp) <= max_gap else None


class Companion:
    """The service of one drone. ``run()`` until stopped; see the module docstring."""

    def __init__(self, cfg: ServiceConfig, mission=None, exit_when_done: bool = False) -> None:
        self.cfg = cfg
        self.me = cfg.drone.id
        self.mission = mission
        self.exit_when_done = exit_when_done
        self.sm = MissionStateMachine(self.me)
        self.ap = None
        self.bus = None
        self.smap = None
        self.grid = None
        self.planner: Planner | None = None
        self.cell: Cell | None = None
        self.target: Cell | None = None
        self.phase = "survey"
        self.routes: dict[str, list[Cell]] = {}
        self.survey_finished: set[str] = set()
        self.cover = CoverStats()
        self.poses = PoseHistory()
        self.stop = asyncio.Event()
        self.done = asyncio.Event()
        self._bus_down_since: float | None = None
        self._link_down_since: float | None = None
        self._released = False
        self._action_lock = asyncio.Lock()
        self._tasks: list[asyncio.Task] = []
        self._takeoff: asyncio.Task | None = None
        self._centres = None
        self.exit_code = 0

    # ------------------------------------------------------------------ set-up
    def _use_mission(self, mission) -> None:
        from companion.bus import SharedMap
        from world.policies import make_policy

        ids = list(mission.drone_ids)
        if self.me not in ids:
            raise ConfigError(f"drone {self.me!r} is not in the mission's drones ({', '.join(ids)})")
        self.mission = mission
        self.grid = mission.grid()
        nogo = self.grid.nogo
        try:
            policy = make_policy(self.cfg.planner.policy)
        except ValueError as exc:
            raise ConfigError(f"planner.policy: {exc}") from None
        swath = self._swath_cells()
        self.routes = {d: survey_route(self.grid.rows, self.grid.cols, nogo, i, len(ids), swath)
                       for i, d in enumerate(ids)}
        self.planner = Planner(self.grid.rows, self.grid.cols, nogo, policy, self.routes[self.me])
        known = mission.interest_cells()
        self.phase = "cover" if (known or not self.cfg.planner.survey) else "survey"
        if self.smap is None or (self.smap.rows, self.smap.cols) != (self.grid.rows, self.grid.cols):
            self.smap = SharedMap(self.grid.rows, self.grid.cols, owner=self.me)
        for cell in known:  # the same stamp on every drone: the entries are equal, nothing to repair
            self.smap.add_point(cell, 1.0, "mission", stamp=0.0)
        log.info("mission loaded", extra={"drone": self.me, "mission": mission.id,
                                          "grid": f"{self.grid.rows}x{self.grid.cols}",
                                          "policy": self.cfg.planner.policy, "phase": self.phase})

    def _swath_cells(self) -> int:
        """Columns one survey lane sees: the camera's cross-track footprint, 75 % of it for overlap."""
        spec = self.mission.drone(self.me)
        width = 2 * spec.cover_alt * math.tan(math.radians(self._camera().hfov_deg) / 2)
        return max(1, int(0.75 * width // self.grid.cell_size))

    def _camera(self):
        from geo import Camera

        if self.mission is not None and self.mission.camera is not None:
            return self.mission.camera
        c = self.cfg.camera
        return Camera.from_fov(c.width, c.height, c.hfov_deg)

    @property
    def altitude(self) -> float:
        return self.mission.drone(self.me).cover_alt

    # ------------------------------------------------------------------ running
    async def run(self) -> int:
        """Run until stopped (signal, or the mission's end with exit_when_done). Exit status."""
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self.stop.set)
        if self.mission is None and self.cfg.drone.mission:
            from companion.config import load_mission_for

            self.mission = load_mission_for(self.cfg, self.cfg.path(self.cfg.drone.mission))
        if self.mission is not None:
            self._use_mission(self.mission)
        a = self.cfg.autopilot
        while not self.stop.is_set():
            try:
                self.ap = await a.connect()
                break
            except ValueError as exc:
                raise ConfigError(f"autopilot: {exc}") from None
            except Exception as exc:  # noqa: BLE001 - keep trying: the autopilot may boot later
                log.warning("autopilot not reachable, retrying", extra={"url": a.url, "error": str(exc)})
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(self.stop.wait(), 2.0)
        if self.ap is None:
            return 0
        log.info("autopilot connected", extra={"drone": self.me, "url": a.url, "sysid": self.ap.sysid})
        try:
            await self._run_with_bus()
        finally:
            await self._shutdown()
        return self.exit_code

    async def _run_with_bus(self) -> None:
        from companion.bus import PeerBus, SharedMap

        if self.smap is None:
            self.smap = SharedMap(1, 1, owner=self.me)  # resized when a mission arrives
        self.bus = PeerBus(self.cfg.bus, self.me, self.smap)
        async with self.bus:
            self._tasks = [asyncio.create_task(coro, name=name) for name, coro in (
                ("telemetry", self._telemetry_loop()),
                ("commands", self._command_loop()),
                ("planner", self._planner_loop()),
                ("status", self._status_loop()),
                ("perception", self._perception_loop()),
            )]
            for t in self._tasks:
                t.add_done_callback(self._task_done)
            stop = asyncio.create_task(self.stop.wait())
            done = asyncio.create_task(self.done.wait())
            await asyncio.wait([stop, done], return_when=asyncio.FIRST_COMPLETED)
            for t in (stop, done, *self._tasks):
                t.cancel()
            await asyncio.gather(stop, done, *self._tasks, return_exceptions=True)
            if self.sm.airborne and self.sm.state not in (State.RETURNING, State.LANDING):
                log.warning("stopping while airborne: leaving the vehicle in the abort mode",
                            extra={"drone": self.me, "action": self.cfg.safety.abort_action})
                await self._abort(self.cfg.safety.abort_action, "service stopping")
            with contextlib.suppress(Exception):
                await self._publish_status()

    def _task_done(self, task: asyncio.Task) -> None:
        """A loop that dies stops the service (exit status 1); one that returns is fine."""
        if task.cancelled() or task.exception() is None:
            return
        log.error("task failed", extra={"drone": self.me, "task": task.get_name()}, exc_info=task.exception())
        if task.get_name() == "perception":
            return  # flying on: the drone still covers the points its peers find
        self.exit_code = 1
        self.stop.set()

    async def _shutdown(self) -> None:
        if self.ap is not None:
            with contextlib.suppress(Exception):
                await self.ap.close()

    # ------------------------------------------------------------------ loops
    async def _telemetry_loop(self) -> None:
        from geo import Pose

        while True:
            await asyncio.sleep(0.05)
            tel = self.ap.telemetry
            now = time.monotonic()
            if not self.ap.link_ok:
                self._link_down_since = self._link_down_since or now
                if now - self._link_down_since > self.cfg.safety.autopilot_timeout_s and not self._released:
                    log.warning("autopilot link lost: releasing claims", extra={"drone": self.me})
                    await self._release()
                continue
            if self._link_down_since is not None:
                log.info("autopilot link back", extra={"drone": self.me})
                self._link_down_since = None
                self._released = False if self.sm.state == State.COVER else self._released
            if not tel.has_position or self.grid is None:
                continue
            if math.isfinite(tel.alt_rel):
                self.poses.add(tel.position_stamp or tel.stamp, Pose(
                    tel.lat, tel.lon, max(tel.alt_rel, 0.0),
                    _finite(tel.roll), _finite(tel.pitch), _finite(tel.yaw)))
            cell = self.grid.to_cell(tel.lat, tel.lon)
            if cell is not None:
                self.cell = cell
                if self.sm.state == State.COVER and self.phase == "cover" and cell in self.smap.unvisited():
                    if self.smap.mark_visited(cell, self.me):
                        self.cover.visited_by_me.append(cell)
                        log.info("point visited", extra={"drone": self.me, "cell": cell})
            await self._check_battery(tel)
            await self._check_landed(tel)

    async def _check_battery(self, tel) -> None:
        low = self.cfg.safety.low_battery_pct
        if math.isfinite(tel.battery_pct) and tel.battery_pct < low and self.sm.can("low_battery") \
                and self.sm.state in (State.COVER, State.TAKEOFF, State.HOLDING):
            self.sm.fire("low_battery", f"battery {tel.battery_pct:.0f}% < {low:.0f}%")
            await self._release()
            await self._command("rtl")

    async def _check_landed(self, tel) -> None:
        if self.sm.state in (State.RETURNING, State.LANDING) and not tel.armed and tel.alt_rel < 1.0:
            self.sm.fire("landed")
            await self._publish_status()
            if self.exit_when_done:
                self.done.set()

    async def _command_loop(self) -> None:
        async for cmd in self.bus.commands():
            try:
                if cmd.action == "start":
                    await self._start(cmd.mission)
                elif cmd.action == "abort":
                    await self._abort(cmd.abort_action or self.cfg.safety.abort_action, "operator abort")
            except (ConfigError, ValueError) as exc:
                log.error("operator command refused", extra={"drone": self.me, "action": cmd.action,
                                                               "error": str(exc)})

    async def _start(self, mission_text: str) -> None:
        if mission_text:
            from companion.config import load_mission_for

            # self-contained (no local files), bounded, parsed off the event loop
            mission = await asyncio.to_thread(load_mission_for, self.cfg, text=mission_text,
                                              source="operator mission", files=False)
            if self.mission is None or mission.to_toml() != self.mission.to_toml():
                if self.sm.airborne:
                    raise ConfigError("a new mission cannot replace the one in flight")
                self._use_mission(mission)
                self.bus.smap = self.smap  # the bus resizes its digests and asks peers to resync
        if self.mission is None:
            raise ConfigError("no mission: give one in the config or with `mission start`")
        if not self.sm.can("start"):
            log.info("start ignored", extra={"drone": self.me, "state": str(self.sm.state)})
            return
        self.sm.fire("start", "operator start")
        self._takeoff = asyncio.create_task(self._fly_to_cover(), name="takeoff")

    async def _fly_to_cover(self) -> None:
        from companion.autopilot import AutopilotError

        try:
            tel = await self.ap.wait_for(lambda t: t.has_position and t.gps_fix >= 3, 30.0)
            if math.isfinite(tel.battery_pct) and tel.battery_pct < self.cfg.safety.low_battery_pct:
                raise MissionError(f"battery {tel.battery_pct:.0f}% below the return threshold")
            if self.grid.to_cell(tel.lat, tel.lon) is None:
                log.warning("launching from outside the grid", extra={"drone": self.me})
            async with self._action_lock:
                await self.ap.set_mode("GUIDED")
                await self.ap.arm()
                self.sm.fire("ready", "preflight passed")
                await self.ap.takeoff(self.altitude)
            await self.ap.wait_for(lambda t: t.alt_rel >= 0.9 * self.altitude, 120.0)
            if self.sm.state == State.TAKEOFF:
                self.sm.fire("airborne")
                if self.phase == "cover":
                    self._begin_cover()
        except (AutopilotError, MissionError, TimeoutError) as exc:
            log.error("preflight/takeoff failed", extra={"drone": self.me, "error": str(exc)})
            if self.sm.can("fail"):
                self.sm.fire("fail", str(exc))
            if self.sm.airborne:
                await self._abort(self.cfg.safety.abort_action, "takeoff failed")

    def _begin_cover(self) -> None:
        self.phase = "cover"
        self.target = None
        log.info("survey done", extra={"drone": self.me, "cell": self.cell,
                                       "points": len(self.smap.unvisited())})

    def _entry_cell(self, tel) -> Cell:
        """The flyable cell nearest to a drone that is outside the grid."""
        import numpy as np

        if self._centres is None:
            rr, cc = np.mgrid[0:self.grid.rows, 0:self.grid.cols]
            lat, lon = self.grid.cell_centers(rr.ravel(), cc.ravel())
            e, n = self.grid.to_local(lat, lon)
            free = ~np.asarray(self.grid.nogo).ravel()
            self._centres = (np.stack([e, n], 1)[free], np.stack([rr.ravel(), cc.ravel()], 1)[free])
        e, n = self.grid.to_local(tel.lat, tel.lon)
        pts, cells = self._centres
        k = int(np.hypot(pts[:, 0] - e, pts[:, 1] - n).argmin())
        return (int(cells[k][0]), int(cells[k][1]))

    async def _planner_loop(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.planner.tick_s)
            self._check_bus()
            if self.sm.state != State.COVER or self._released:
                continue
            tel = self.ap.telemetry
            if self.target is not None and not self._reached(tel, self.target):
                continue
            if self.cell is None or (self.grid.to_cell(tel.lat, tel.lon) is None and self.target is None):
                from companion.planner import Decision

                decision = Decision(self._entry_cell(tel), "entry")
            else:
                decision = self._decide()
            if decision is None:
                continue
            if decision.reason == "hold" and self.phase == "cover":
                self.cover.finished = time.time()
                self.sm.fire("complete", "every known point visited")
                log.info("coverage complete", extra={"drone": self.me, "moves": self.cover.moves})
                await self._release()
                await self._command("rtl")
                continue
            if decision.cell == self.target or (decision.reason == "hold"):
                continue
            try:
                wp = waypoint_for(self.grid, decision.cell, self.altitude)
            except UnsafeTarget as exc:
                log.error("unsafe target refused", extra={"drone": self.me, "error": str(exc)})
                continue
            if await self._command("goto", wp.lat, wp.lon, wp.alt_rel):
                if decision.reason == "policy":
                    self.cover.moves += 1
                self.target = decision.cell
                # decision latency: from the telemetry that showed the target reached to the goto sent
                latency = time.monotonic() - (tel.position_stamp or tel.stamp)
                log.info("waypoint", extra={"drone": self.me, "cell": decision.cell, "reason": decision.reason,
                                            "action": decision.action_name, "latency_ms": round(latency * 1e3, 2)})

    def _decide(self):
        assert self.planner is not None
        if self.phase == "survey":
            nxt = self.planner.survey_step(self.cell)
            if nxt is not None:
                from companion.planner import Decision

                return Decision(nxt, "survey")
            self.survey_finished.add(self.me)
            if self._survey_barrier():
                self._begin_cover()
            return None
        if self.cover.start_cell is None:
            self.cover.started, self.cover.start_cell = time.time(), self.cell
            log.info("coverage phase", extra={"drone": self.me, "cell": self.cell,
                                              "points": len(self.smap.unvisited())})
        agents, me = canonical_agents(self.smap.agent_cells(), self.me, self.cell)
        return self.planner.decide(agents, me, self.smap.unvisited(), allow_survey=False)

    def _survey_barrier(self) -> bool:
        """True once every live peer has flown its survey route (stale peers don't count)."""
        self.smap.stale(self.smap.clock.physical(), self.cfg.safety.peer_stale_s)  # the bus's clock: no wall steps
        live = self.smap.live_agents()
        for d, state in live.items():
            route = self.routes.get(d)
            if route and state.cell == tuple(route[-1]):
                self.survey_finished.add(d)
        pending = [d for d in self.routes if d not in self.survey_finished and d in live]
        return not pending

    def _reached(self, tel, cell: Cell) -> bool:
        lat, lon = self.grid.cell_center(*cell)
        e0, n0 = self.grid.to_local(lat, lon)
        e1, n1 = self.grid.to_local(tel.lat, tel.lon)
        return math.hypot(e1 - e0, n1 - n0) <= self.mission.acceptance_radius

    def _check_bus(self) -> None:
        now = time.monotonic()
        if self.bus.connected.is_set():
            self._bus_down_since = None
            return
        self._bus_down_since = self._bus_down_since or now
        if now - self._bus_down_since > self.cfg.safety.bus_timeout_s and self.sm.state == State.COVER \
                and self.cfg.safety.bus_lost_action == "rtl":
            log.warning("bus lost: returning", extra={"drone": self.me})
            asyncio.create_task(self._abort("rtl", "bus lost"))

    async def _status_loop(self) -> None:
        while True:
            await asyncio.sleep(STATUS_PERIOD_S)
            if self.grid is not None and self.cell is not None and not self._released:
                await self.bus.publish_state(self.cell, self.target)
            await self._publish_status()

    async def _publish_status(self) -> None:
        tel = self.ap.telemetry
        state = str(self.sm.state)
        if self.sm.state == State.COVER:
            state = f"cover:{self.phase}"
        await self.bus.publish_status(
            state=state, mode=tel.mode, cell=self.cell, battery_pct=_finite(tel.battery_pct, math.nan),
            link_age_s=float(self.ap.heartbeat_age), found=len(self.smap.found) if self.smap else 0,
            visited=len(self.smap.visited) if self.smap else 0)

    async def _perception_loop(self) -> None:
        while self.grid is None:
            await asyncio.sleep(0.5)
        source = self.cfg.camera.source or self.mission.drone(self.me).video
        if not source:
            return
        from companion.perception import Perception

        perception = Perception(source, self._camera(), self.grid, self.poses.at)
        async for ip in perception.points():
            if ip.cell is None or ip.confidence < self.cfg.camera.min_confidence:
                continue
            if self.sm.state != State.COVER:
                continue  # taking off or returning home: not looking for points
            if self.grid.nogo[ip.cell]:
                continue
            if self.smap.add_point(ip.cell, ip.confidence, self.me):
                log.info("point found", extra={"drone": self.me, "cell": ip.cell,
                                               "confidence": round(ip.confidence, 2), "track": ip.track_id})

    # ------------------------------------------------------------------ actions
    async def _release(self) -> None:
        """Leave the coverage: peers stop counting on this drone (its targets are released)."""
        self._released = True
        self.target = None
        with contextlib.suppress(Exception):
            await self.bus.goodbye()

    async def _abort(self, action: str, reason: str) -> None:
        if self._takeoff is not None and not self._takeoff.done() and self._takeoff is not asyncio.current_task():
            self._takeoff.cancel()
        try:
            self.sm.fire(f"abort:{action}", reason)
        except TransitionError as exc:
            log.error("abort refused", extra={"drone": self.me, "error": str(exc)})
            return
        if not self.sm.airborne and self.sm.state != State.HOLDING:
            return
        await self._release()
        ok = await self._command({"rtl": "rtl", "land": "land", "hold": "hold"}[action])
        log.info("abort commanded", extra={"drone": self.me, "action": action, "acknowledged": ok,
                                           "reason": reason})

    async def _command(self, name: str, *args) -> bool:
        """Send one autopilot command; errors are logged, not raised (the loops go on)."""
        from companion.autopilot import AutopilotError

        async with self._action_lock:
            try:
                await getattr(self.ap, name)(*args)
                return True
            except (AutopilotError, ValueError) as exc:
                log.error("autopilot command failed", extra={"drone": self.me, "command": name,
                                                             "error": str(exc)})
                return False


def _finite(x: float, default: float = 0.0) -> float:
    return float(x) if isinstance(x, (int, float)) and math.isfinite(x) else default
