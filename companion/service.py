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

Supervision (companion/supervisor.py): 20 times a second the vehicle's reports are
compared with what the service commanded; each finding gets the reaction of one row of
supervisor.REACTIONS, applied in ``_react`` (docs/safety.md, "Fault matrix"). Every
background task is started by ``_spawn``: a failure is logged and becomes a state.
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
from companion.errors import ConfigError, MissionError
from companion.mission import AbortAction, MissionStateMachine, State, TransitionError
from companion.planner import (
    Planner,
    UnsafeTarget,
    canonical_agents,
    cell_centre,
    survey_route,
    waypoint_for,
)
from companion.supervisor import (
    EKF_PRED_POS_HORIZ_ABS,
    REACTIONS,
    Fault,
    Finding,
    Supervisor,
    is_prearm_text,
)
from geo import Pose
from geo.grid import Cell

log = logging.getLogger("companion.service")

STATUS_PERIOD_S = 1.0  # own state to the peers at least this often (a keep-alive)
# the operator's status report: on a change, at most every STATUS_MIN_S, else a heartbeat
STATUS_MIN_S = 0.5
STATUS_HEARTBEAT_S = 5.0
STATUS_CHECK_S = 0.25  # how often movement and heading are compared with the last report
STATUS_TURN_DEG = 10.0  # a heading change this large is a change (a quarter cell moved, too)
SUPERVISE_PERIOD_S = 0.05  # the vehicle's reports checked this often, pushed updates or none
RETRY_BASE_S = 0.5  # a failed goto is retried after 0.5, 1, 2, 4, 8 s ...
RETRY_MAX_S = 8.0
ARM_RETRY_MAX_S = (
    8.0  # arming refused: retried after 1, 2, 4, 8, 8 ... s until the preflight timeout
)
PREARM_TEXT_S = (
    35.0  # a pre-arm STATUSTEXT this recent is shown in status (ArduPilot repeats them every 30 s)
)


@dataclass
class CoverStats:
    """What the drone measured of the coverage phase (reported in its status/log)."""

    started: float | None = None  # time.time() the coverage phase began
    start_cell: Cell | None = None
    moves: int = 0  # cells moved by policy decisions
    finished: float | None = None
    visited_by_me: list[Cell] = field(default_factory=list)


#: Own geolocated points remembered for merging a building's second track into its first.
SEEN_POINTS = 256


class PoseHistory:
    """Recent camera poses by monotonic stamp, for geolocating frames taken a moment ago.

    ``at(stamp)`` interpolates linearly between the two poses around ``stamp`` (yaw the
    short way round), or returns the nearest one when ``stamp`` is outside the history but
    within ``max_gap`` seconds of it; None beyond that."""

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
        if 0 < i < len(self._stamps):
            t0, t1 = self._stamps[i - 1], self._stamps[i]
            if t1 - t0 <= max_gap:
                return _lerp_pose(self._poses[i - 1], self._poses[i], (stamp - t0) / (t1 - t0))
        j = min(i, len(self._stamps) - 1)
        return self._poses[j] if abs(self._stamps[j] - stamp) <= max_gap else None


def _lerp_pose(a, b, f: float):
    def lerp(x: float, y: float) -> float:
        return x + (y - x) * f

    dyaw = (b.yaw - a.yaw + math.pi) % (2 * math.pi) - math.pi
    return Pose(
        lerp(a.lat, b.lat),
        lerp(a.lon, b.lon),
        lerp(a.height, b.height),
        lerp(a.roll, b.roll),
        lerp(a.pitch, b.pitch),
        a.yaw + dyaw * f,
    )


class Wake(asyncio.Event):
    """An Event that remembers when it was first set since it was last cleared: the
    planner's trigger (target reached, a peer's change), from which the decision latency
    is measured. ``set(at)`` takes the trigger's own stamp (time.monotonic())."""

    def __init__(self) -> None:
        super().__init__()
        self.since: float | None = None

    def set(self, at: float | None = None) -> None:
        if self.since is None:
            self.since = time.monotonic() if at is None else at
        super().set()

    def clear(self) -> None:
        self.since = None
        super().clear()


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
        self._bus_refused_seen = False
        self.sup = Supervisor(stale_s=cfg.safety.telemetry_stale_s)
        self.note = (
            ""  # what the status shows after the state: pre-arm messages, the reason of a fault
        )
        self._starts = 0
        self._background: set[asyncio.Task] = set()
        self._rejoin_pending = False
        self._goto_failures = 0
        self._retry_at = 0.0
        self._speed_sent: float | None = None  # the DO_CHANGE_SPEED in force (None: WPNAV_SPEED)
        self._fast_since: float | None = None
        self._text_seen = 0  # the last STATUSTEXT logged
        self._prearm: tuple[float, str] | None = None  # the latest pre-arm message (stamp, text)
        self._last_error = ""  # of the last autopilot command that failed
        self.released_at: float | None = None
        self._start_at_us = 0  # the swarm's coordinated start (HLC us); 0: enter when airborne
        self._status_sent: tuple | None = None  # (when, _status_key, lat, lon, heading) last sent
        self.wake = Wake()  # the planner decides when this is set (or at the slow tick)
        self._at_target = False
        self._state_changed = asyncio.Event()  # own cell or target changed: tell the peers now
        self._pipeline = None  # perception weights, loaded and checked at start-up (run)
        self._weights: asyncio.Future | None = None  # their loading, alongside the connect
        self._fatal: ConfigError | None = None  # bad weights found after the bus came up

    # ------------------------------------------------------------------ set-up
    def _use_mission(self, mission, fresh: bool = False) -> None:
        from companion.bus import SharedMap
        from models.registry import parse_policy

        ids = list(mission.drone_ids)
        if self.me not in ids:
            raise ConfigError(
                f"drone {self.me!r} is not in the mission's drones ({', '.join(ids)})"
            )
        self.mission = mission
        self.grid = mission.grid()
        nogo = self.grid.nogo
        try:
            policy = parse_policy(self.cfg.planner.policy).for_grid(self.grid.rows, self.grid.cols)
        except ValueError as exc:
            raise ConfigError(f"planner.policy: {exc}") from None
        swath = self._swath_cells()
        self.routes = {
            d: survey_route(self.grid.rows, self.grid.cols, nogo, i, len(ids), swath)
            for i, d in enumerate(ids)
        }
        self.planner = Planner(
            self.grid.rows,
            self.grid.cols,
            nogo,
            policy,
            self.routes[self.me],
            spare_factor=self.cfg.planner.spare_factor,
        )
        known = mission.interest_cells()
        self.phase = "cover" if (known or not self.cfg.planner.survey) else "survey"
        if (
            fresh
            or self.smap is None
            or (self.smap.rows, self.smap.cols) != (self.grid.rows, self.grid.cols)
        ):
            self.smap = SharedMap(self.grid.rows, self.grid.cols, owner=self.me)
            if self.bus is not None:
                self.bus.smap = self.smap  # the bus resizes its digests and asks peers to resync
        for (
            cell
        ) in known:  # the same stamp on every drone: the entries are equal, nothing to repair
            self.smap.add_point(cell, 1.0, "mission", stamp=0.0)
        log.info(
            "mission loaded",
            extra={
                "drone": self.me,
                "mission": mission.id,
                "grid": f"{self.grid.rows}x{self.grid.cols}",
                "policy": self.cfg.planner.policy,
                "phase": self.phase,
            },
        )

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
        from companion.perception import perception_needed, pipeline_for

        if perception_needed(self.cfg, self.mission):
            # loaded while the autopilot and the bus connect (seconds of torch on a slow
            # companion); bad weights are one ConfigError, always before any takeoff
            self._weights = asyncio.ensure_future(asyncio.to_thread(pipeline_for, self.cfg))
        try:
            self.ap = await self._connect_autopilot()
        finally:
            if self.ap is None and self._weights is not None:
                self._weights.cancel()
        if self.ap is None:
            return 0
        log.info(
            "autopilot connected",
            extra={"drone": self.me, "url": self.cfg.autopilot.url, "sysid": self.ap.sysid},
        )
        fl = getattr(self.ap, "flavour", None)
        if (
            fl is not None
        ):  # the failsafe modes by the flavour's names too (PX4: AUTO.RTL, AUTO.LAND)
            self.sup.failsafe_modes = self.sup.failsafe_modes | {fl.rtl_mode, fl.land_mode}
        try:
            await self._run_with_bus()
        finally:
            await self._shutdown()
        if self._fatal is not None:
            raise self._fatal
        return self.exit_code

    async def _connect_autopilot(self):
        """The autopilot link, retried until it answers (it may boot later); weights that
        fail to load meanwhile stop the start-up with their ConfigError."""
        a = self.cfg.autopilot
        while not self.stop.is_set():
            attempt = asyncio.ensure_future(a.connect())
            try:
                while not attempt.done():
                    waits = {attempt}
                    if self._weights is not None and not self._weights.done():
                        waits.add(self._weights)
                    await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
                    self._weights_loaded()
                return attempt.result()
            except ConfigError:
                raise
            except ValueError as exc:
                raise ConfigError(f"autopilot: {exc}") from None
            except Exception as exc:  # noqa: BLE001 - keep trying: the autopilot may boot later
                log.warning(
                    "autopilot not reachable, retrying", extra={"url": a.url, "error": str(exc)}
                )
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(self.stop.wait(), 2.0)
            finally:
                attempt.cancel()
        return None

    def _weights_loaded(self) -> bool:
        """True once the perception weights are loaded (or none are needed); ConfigError if
        they were refused."""
        if self._weights is None or self._pipeline is not None:
            return True
        if not self._weights.done():
            return False
        self._pipeline = self._weights.result()
        return True

    async def _await_weights(self) -> None:
        """Bad weights found once the bus is up: the service stops with their ConfigError
        (exit status 2, one line); no start is obeyed before the weights are loaded."""
        assert self._weights is not None
        try:
            self._pipeline = await asyncio.shield(self._weights)
        except ConfigError as exc:
            log.error("perception weights refused", extra={"drone": self.me, "error": str(exc)})
            self._fatal = exc
            self.stop.set()

    async def _run_with_bus(self) -> None:
        from companion.bus import PeerBus, SharedMap

        if self.smap is None:
            self.smap = SharedMap(1, 1, owner=self.me)  # resized when a mission arrives
        self.bus = PeerBus(self.cfg.bus, self.me, self.smap)
        self.bus.changed = self.wake  # a peer's state or the map changed: decide on it at once
        async with self.bus:
            if not self._weights_loaded():
                self._spawn("weights", self._await_weights())
            self._tasks = [
                self._spawn(name, coro)
                for name, coro in (
                    ("telemetry", self._telemetry_loop()),
                    ("commands", self._command_loop()),
                    ("planner", self._planner_loop()),
                    ("status", self._status_loop()),
                    ("perception", self._perception_loop()),
                )
            ]
            stop = asyncio.create_task(self.stop.wait())
            done = asyncio.create_task(self.done.wait())
            await asyncio.wait([stop, done], return_when=asyncio.FIRST_COMPLETED)
            others = [t for t in self._background if t not in self._tasks]
            for t in (stop, done, *self._tasks, *others):
                t.cancel()
            await asyncio.gather(stop, done, *self._tasks, *others, return_exceptions=True)
            if self.sm.airborne and self.sm.state not in (State.RETURNING, State.LANDING):
                log.warning(
                    "stopping while airborne: leaving the vehicle in the abort mode",
                    extra={"drone": self.me, "action": self.cfg.safety.abort_action},
                )
                await self._abort(self.cfg.safety.abort_action, "service stopping")
            with contextlib.suppress(Exception):
                await self._publish_status()

    LOOPS = ("telemetry", "commands", "planner", "status")

    def _spawn(self, name: str, coro) -> asyncio.Task:
        """Every background task starts here: its failure is logged and becomes a state."""
        task = asyncio.create_task(coro, name=name)
        self._background.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task) -> None:
        """A loop that dies stops the service (exit status 1; an airborne vehicle is left in
        the abort mode); a one-off task that dies (takeoff, an abort, a reaction) fails the
        mission with its reason, or aborts it in the air. Perception dying: flying on."""
        self._background.discard(task)
        if task.cancelled() or task.exception() is None:
            return
        exc, name = task.exception(), task.get_name()
        log.error(
            "task failed",
            extra={"drone": self.me, "task": name, "state": str(self.sm.state)},
            exc_info=exc,
        )
        reason = f"task {name} failed: {exc!r}"[:200]
        if name == "perception":
            return  # flying on: the drone still covers the points its peers find
        self.note = reason
        if name in self.LOOPS:
            self.exit_code = 1
            self.stop.set()
        elif self.sm.airborne and name != "abort":
            self._spawn("abort", self._abort(self.cfg.safety.abort_action, reason))
        elif self.sm.can("fail"):
            self.sm.fire("fail", reason)

    async def _shutdown(self) -> None:
        if self.ap is not None:
            with contextlib.suppress(Exception):
                await self.ap.close()

    # ------------------------------------------------------------------ loops
    async def _telemetry_loop(self) -> None:
        """Consumes the autopilot's pushed snapshots (``telemetry_updates``) as they come;
        supervision runs every SUPERVISE_PERIOD_S whatever comes, so a silent autopilot is
        still found out (its heartbeat and position go stale)."""
        updates = aiter(self.ap.telemetry_updates())
        pending: asyncio.Future | None = None
        checked, fresh = -math.inf, False
        try:
            while True:
                pending = pending or asyncio.ensure_future(anext(updates))
                done, _ = await asyncio.wait({pending}, timeout=SUPERVISE_PERIOD_S)
                if done:
                    tel, pending = pending.result(), None
                else:
                    tel = self.ap.telemetry  # nothing new: supervise what we have
                now = time.monotonic()
                if now - checked >= SUPERVISE_PERIOD_S:
                    checked = now
                    await self._supervise(tel, now)
                    fresh = await self._check_link(now)
                if fresh:
                    await self._on_telemetry(tel)
        finally:
            if pending is not None:
                pending.cancel()

    async def _on_telemetry(self, tel) -> None:
        """One fresh snapshot: pose history, own cell, visits, target reached, battery, landed."""
        if tel.has_position and self.grid is not None:
            if math.isfinite(tel.alt_rel):
                self.poses.add(
                    tel.position_stamp or tel.stamp,
                    Pose(
                        tel.lat,
                        tel.lon,
                        max(tel.alt_rel, 0.0),
                        _finite(tel.roll),
                        _finite(tel.pitch),
                        _finite(tel.yaw),
                    ),
                )
            self._on_position(tel)
        await self._check_battery(tel)
        await self._check_landed(tel)

    def _on_position(self, tel) -> None:
        """The own cell (a new one goes to the peers at once, with any visit), and the
        planner woken the moment the target is reached (or there is none to fly to)."""
        cell = self.grid.to_cell(tel.lat, tel.lon)
        if cell is not None:
            if cell != self.cell:
                self.cell = cell
                self._state_changed.set()
            if (
                self.sm.state == State.COVER
                and self.phase == "cover"
                and not self._released
                and cell in self.smap.unvisited()
            ):
                if self.smap.mark_visited(cell, self.me):
                    self.cover.visited_by_me.append(cell)
                    log.info("point visited", extra={"drone": self.me, "cell": cell})
        if self.sm.state != State.COVER:
            self._at_target = False
            return
        at = self.target is None or self._reached(tel, self.target)
        if at and not self._at_target:
            self.wake.set(tel.position_stamp or tel.stamp)
        self._at_target = at

    # ------------------------------------------------------------------ supervision
    async def _supervise(self, tel, now: float) -> None:
        """The vehicle's reports against what we commanded; each finding gets its row of
        supervisor.REACTIONS (see _react)."""
        texts = getattr(self.ap, "status_texts", ())
        for t in texts:
            if t.seq > self._text_seen:
                self._text_seen = t.seq
                prearm = is_prearm_text(t.text)
                if prearm:
                    self._prearm = (t.stamp, t.text)
                level = logging.WARNING if t.severity <= 4 or prearm else logging.INFO
                log.log(
                    level,
                    "autopilot says",
                    extra={"drone": self.me, "text": t.text, "severity": t.severity},
                )
        supervising = self.sm.state in (State.TAKEOFF, State.READY, State.COVER, State.HOLDING)
        findings = self.sup.check(
            tel, self.ap.link_ok, self.ap.heartbeat_age, texts, now, supervising
        )
        if self.sup.want_streams(now):
            self._spawn("streams", self._request_streams())
        findings += self._check_speed(tel, now)
        for f in findings:
            await self._react(f)

    def _check_speed(self, tel, now: float) -> list[Finding]:
        """The commanded speed obeyed? Ground speed well above it for 3 s: say so, send it again."""
        if self.sm.state != State.COVER or self._speed_sent is None or not math.isfinite(tel.vn):
            self._fast_since = None
            return []
        if math.hypot(tel.vn, tel.ve) <= 1.25 * self._speed_sent + 0.5:
            self._fast_since = None
            self.sup.clear(Fault.SPEED_NOT_OBEYED)
            return []
        self._fast_since = self._fast_since or now
        if now - self._fast_since < 3.0:
            return []
        found = self.sup.note(
            Fault.SPEED_NOT_OBEYED,
            f"ground speed {math.hypot(tel.vn, tel.ve):.1f} m/s "
            f"against {self._speed_sent:g} m/s commanded",
        )
        return [found] if found else []

    async def _react(self, f: Finding) -> None:
        """One row of supervisor.REACTIONS: the only place a supervisor finding acts."""
        r = REACTIONS[f.fault]
        log.warning(
            f"supervisor: {f.fault}",
            extra={
                "drone": self.me,
                "fault": str(f.fault),
                "reason": f.reason,
                "state": str(self.sm.state),
                "reaction": r.text,
            },
        )
        if r.request_streams:
            self._spawn("streams", self._request_streams())
        if f.fault == Fault.SPEED_NOT_OBEYED:
            self._speed_sent = None  # the planner sends it again with the next waypoint
            return
        if f.fault == Fault.EKF_POSITION_LOST:
            self.note = f.reason
            return
        if f.fault == Fault.REBOOT and not self.sm.airborne:
            return  # on the ground (or not ours): nothing was flying on it; preflight starts afresh
        if r.stop_commanding:
            self.sup.expect_mode(None)
            self.sup.expect_armed(None)
            if (
                self._takeoff is not None
                and not self._takeoff.done()
                and self._takeoff is not asyncio.current_task()
            ):
                self._takeoff.cancel()
        if r.release and not self._released:
            await self._release()
        if r.event == "abort":
            await self._abort(self.cfg.safety.abort_action, f.reason)
        elif r.event and self.sm.can(r.event):
            self.sm.fire(r.event, f.reason)
            self.note = f.reason
            await self._publish_status()

    async def _request_streams(self) -> None:
        """Ask for the telemetry streams and home again (a rebooted autopilot forgets them)."""
        request = getattr(self.ap, "request_streams", None)
        if request is not None and self.ap.link_ok:
            await request()

    async def _check_link(self, now: float) -> bool:
        """The link-loss path: heartbeat lost, or the position stale with the heartbeat there,
        for safety.autopilot_timeout_s releases the claims; once it is back (and no reboot
        is suspected) a drone still covering rejoins. True while the telemetry is fresh."""
        if self.ap.link_ok and not self.sup.position_stale:
            if self._link_down_since is not None:
                log.info("autopilot link back", extra={"drone": self.me})
                self._link_down_since = None
            if self._rejoin_pending and not self.sup.reboot_suspected:
                self._rejoin_pending = False
                if self.sm.state == State.COVER:
                    self._released = False
                    log.info("rejoining the coverage", extra={"drone": self.me})
            return True
        self._link_down_since = self._link_down_since or now
        if now - self._link_down_since > self.cfg.safety.autopilot_timeout_s and not self._released:
            why = "heartbeat lost" if not self.ap.link_ok else "position stale"
            await self._react(
                Finding(Fault.LINK_LOST, f"{why} for {now - self._link_down_since:.1f} s")
            )
            self._rejoin_pending = self.sm.state == State.COVER
        return False

    async def _check_battery(self, tel) -> None:
        low = self.cfg.safety.low_battery_pct
        if (
            math.isfinite(tel.battery_pct)
            and tel.battery_pct < low
            and self.sm.can("low_battery")
            and self.sm.state in (State.COVER, State.TAKEOFF, State.READY, State.HOLDING)
        ):
            self.sm.fire("low_battery", f"battery {tel.battery_pct:.0f}% < {low:.0f}%")
            await self._release()
            await self._command("rtl")

    async def _check_landed(self, tel) -> None:
        if (
            self.sm.state in (State.RETURNING, State.LANDING)
            and not tel.armed
            and tel.alt_rel < 1.0
        ):
            self.sm.fire("landed")
            await self._publish_status()
            if self.exit_when_done:
                self.done.set()
        elif (
            self.exit_when_done
            and self._starts
            and self.sm.state in (State.PREEMPTED, State.FAILSAFE, State.FAILED)
            and not tel.armed
            and tel.alt_rel < 1.0
        ):
            await (
                self._publish_status()
            )  # the mission ended here, the vehicle is down: the state says why
            self.done.set()

    async def _command_loop(self) -> None:
        async for cmd in self.bus.commands():
            try:
                if cmd.action == "start":
                    await self._start(cmd.mission, cmd.start_at_us)
                elif cmd.action == "abort":
                    await self._abort(
                        cmd.abort_action or self.cfg.safety.abort_action, "operator abort"
                    )
            except (ConfigError, ValueError) as exc:
                log.error(
                    "operator command refused",
                    extra={"drone": self.me, "action": cmd.action, "error": str(exc)},
                )

    async def _start(self, mission_text: str, start_at_us: int = 0) -> None:
        """Start a mission: take off, climb to the cover altitude and enter the coverage;
        with ``start_at_us`` (an HLC time, the swarm's coordinated start) hold there in
        ``ready`` until the bus clock reaches it."""
        mission = self.mission
        if mission_text:
            from companion.config import load_mission_for

            # self-contained (no local files), bounded, parsed off the event loop
            mission = await asyncio.to_thread(
                load_mission_for,
                self.cfg,
                text=mission_text,
                source="operator mission",
                files=False,
            )
        if mission is None:
            raise ConfigError("no mission: give one in the config or with `mission start`")
        if not self.sm.can("start"):
            log.info("start ignored", extra={"drone": self.me, "state": str(self.sm.state)})
            return
        tel = self.ap.telemetry
        if tel.armed and not _on_ground(tel):
            raise ConfigError("the vehicle is flying under someone else's control: not starting")
        changed = self.mission is None or mission.to_toml() != self.mission.to_toml()
        if (
            changed or self._starts
        ):  # every mission after the first starts from a clean planner and map
            self._use_mission(mission, fresh=True)
        self._new_run()
        self._start_at_us = start_at_us
        self._starts += 1
        self.sm.fire("start", "operator start")
        self._takeoff = self._spawn("takeoff", self._fly_to_cover())

    def _new_run(self) -> None:
        """What one mission run learns is forgotten before the next one."""
        self.target = None
        self.survey_finished = set()
        self.cover = CoverStats()
        self._released = self._rejoin_pending = False
        self._goto_failures, self._retry_at = 0, 0.0
        self._speed_sent = self._fast_since = None
        self.note = ""
        self.sup.reset(self.ap.telemetry.reboots)

    async def _fly_to_cover(self) -> None:
        try:
            if not self._weights_loaded():  # still loading (a slow companion): no takeoff before
                self.note = "loading the perception weights"
                await asyncio.shield(self._weights)
                self._weights_loaded()
                self.note = ""
            await self._preflight()
            async with self._action_lock:
                self.sm.fire("ready", "preflight passed")
                self._speed_sent = None  # a takeoff starts at the autopilot's own speeds
                await self.ap.takeoff(self.altitude)
            await self.ap.wait_for(lambda t: t.alt_rel >= 0.9 * self.altitude, 120.0)
            if self.sm.state == State.TAKEOFF and self._start_at_us:
                self.sm.fire("climbed", "at the cover altitude, waiting for the start time")
                await self._publish_status()  # the operator sees who is ready
                await self._wait_start()
            if self.sm.state in (State.TAKEOFF, State.READY):
                self.sm.fire("airborne" if self.sm.state == State.TAKEOFF else "go")
                if self.phase == "cover":
                    self._begin_cover()
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # noqa: BLE001 - whatever it was, it becomes a state (issue 14, item 7)
            reason = (
                (str(exc) or type(exc).__name__)
                if not isinstance(exc, TimeoutError)
                else "timed out waiting for the takeoff altitude"
            )
            log.error(
                "preflight/takeoff failed",
                extra={"drone": self.me, "state": str(self.sm.state), "error": reason},
            )
            self.note = reason
            if self.sm.state not in (State.PREFLIGHT, State.TAKEOFF):
                return  # the supervisor or an abort has moved on already
            tel = self.ap.telemetry
            if not tel.armed or _on_ground(tel):
                if tel.armed:  # armed on the ground, not taking off: disarm (0 vehicles left armed)
                    await self._command("disarm")
                    self.sup.expect_armed(None)
                self.sm.fire("fail", reason)
            else:
                await self._abort(self.cfg.safety.abort_action, f"takeoff failed: {reason}")

    async def _wait_start(self) -> None:
        """Hold until the bus clock (the HLC that stamps and checks every bus message) reaches
        the start time, or the state leaves ``ready`` (an abort, a fault). At once when the
        start time has passed: a late drone joins the others as they are."""
        clock = self.smap.clock
        while self.sm.state == State.READY and (left := self._start_at_us - clock.peek_us()) > 0:
            await asyncio.sleep(min(left / 1e6, 0.25))  # re-read: peers' stamps may advance it
        start_at_us = self._start_at_us
        log.info(
            "start time reached",
            extra={
                "drone": self.me,
                "state": str(self.sm.state),
                "late_ms": round((clock.peek_us() - start_at_us) / 1e3, 1),
            },
        )

    async def _preflight(self) -> None:
        """Arming as a ground station does: wait for a fix, home and the autopilot's position
        estimate (EKF_STATUS_REPORT), switch to the guided mode, wait for its pre-arm checks
        (SYS_STATUS pre-arm bit), check the autopilot's failsafe for a dead companion, arm;
        a refused arm is retried with backoff. Every wait ends at safety.preflight_timeout_s
        with MissionError naming what was missing and the autopilot's last pre-arm message."""
        from companion.autopilot import AutopilotError

        s = self.cfg.safety
        deadline = time.monotonic() + s.preflight_timeout_s
        await self._wait_ready(deadline, lambda t: _not_ready(t, prearm=False))
        tel = self.ap.telemetry
        if math.isfinite(tel.battery_pct) and tel.battery_pct < s.low_battery_pct:
            raise MissionError(f"battery {tel.battery_pct:.0f}% below the return threshold")
        if self.grid.to_cell(tel.lat, tel.lon) is None:
            log.warning("launching from outside the grid", extra={"drone": self.me})
        await self._check_gcs_failsafe()
        guided = self.ap.flavour.guided
        attempt = 0
        while True:
            try:
                async with self._action_lock:
                    self.sup.expect_mode(guided)
                    await self.ap.set_mode(guided)
                with contextlib.suppress(
                    MissionError
                ):  # not reported / slow: the arm attempt tells
                    await self._wait_ready(
                        min(deadline, time.monotonic() + 2.0), lambda t: _not_ready(t, prearm=True)
                    )
                async with self._action_lock:
                    await self.ap.arm()
                    self.sup.expect_armed(True)
                self.note = ""
                return
            except AutopilotError as exc:
                attempt += 1
                reason = self._with_prearm(str(exc))
                wait = min(2.0 ** (attempt - 1), ARM_RETRY_MAX_S)
                if time.monotonic() + wait > deadline:
                    raise MissionError(
                        f"arming refused for {s.preflight_timeout_s:g} s ({attempt} attempts): "
                        f"{reason}"
                    ) from None
                self.note = f"arming refused ({attempt}x): {reason}"
                log.warning(
                    "arming refused, retrying",
                    extra={
                        "drone": self.me,
                        "attempt": attempt,
                        "retry_in_s": wait,
                        "error": reason,
                    },
                )
                await asyncio.sleep(wait)

    async def _wait_ready(self, deadline: float, missing_of) -> None:
        """Wait until ``missing_of(telemetry)`` is empty; MissionError at ``deadline``."""
        while missing := missing_of(self.ap.telemetry):
            note = self._with_prearm("waiting for " + ", ".join(missing))
            if note != self.note:
                self.note = note
                log.info("preflight", extra={"drone": self.me, "note": note})
            if time.monotonic() >= deadline:
                raise MissionError(
                    f"not ready after {self.cfg.safety.preflight_timeout_s:g} s: {note}"
                )
            with contextlib.suppress(TimeoutError):
                await self.ap.wait_for(
                    lambda t: not missing_of(t), max(0.05, min(1.0, deadline - time.monotonic()))
                )

    def _with_prearm(self, text: str) -> str:
        """``text`` and the autopilot's latest pre-arm message, if recent."""
        if self._prearm is not None and time.monotonic() - self._prearm[0] <= PREARM_TEXT_S:
            return f"{text} (autopilot: {self._prearm[1]})"
        return text

    async def _check_gcs_failsafe(self) -> None:
        """The autopilot's own guard for a dead companion (safety.gcs_failsafe). ArduPilot:
        FS_GCS_ENABLE != 0, FS_GCS_TIMEOUT, and SYSID_MYGCS = the system id our heartbeats
        come from (the GCS failsafe counts that system's heartbeats only); "set" writes
        what is missing, "require" refuses to fly without it, "warn" logs and flies.
        PX4's data-link-loss failsafe watches ground stations, not an onboard companion:
        there it is checked (NAV_DLL_ACT) and reported, never set."""
        from companion.autopilot import AutopilotError

        s = self.cfg.safety
        if s.gcs_failsafe == "off":
            return
        ap = self.ap
        problems: list[str] = []
        fixes: dict[str, float] = {}
        try:
            if not hasattr(ap, "get_param"):
                raise AutopilotError(
                    f"the {getattr(ap, 'backend', '?')} backend cannot read parameters"
                )
            if ap.flavour.name == "px4":
                if not await ap.get_param("NAV_DLL_ACT"):
                    problems.append("NAV_DLL_ACT is 0 (no data-link-loss failsafe)")
            else:
                ours = ap.link.source_system
                enable = await ap.get_param("FS_GCS_ENABLE")
                timeout = await ap.get_param("FS_GCS_TIMEOUT")
                gcs_name = "SYSID_MYGCS"
                try:
                    mygcs = await ap.get_param(gcs_name)
                except AutopilotError:  # ArduPilot 4.7 may call it MAV_GCS_SYSID
                    gcs_name = "MAV_GCS_SYSID"
                    mygcs = await ap.get_param(gcs_name)
                if not enable:
                    problems.append("FS_GCS_ENABLE is 0 (no GCS failsafe)")
                    fixes["FS_GCS_ENABLE"] = s.gcs_failsafe_action
                if timeout < s.gcs_failsafe_timeout_s:
                    fixes["FS_GCS_TIMEOUT"] = (
                        s.gcs_failsafe_timeout_s
                    )  # a longer grace, not a problem
                if int(mygcs) != ours:
                    problems.append(
                        f"{gcs_name} is {int(mygcs)}, the companion's heartbeats come from {ours}"
                    )
                    fixes[gcs_name] = ours
        except AutopilotError as exc:
            problems.append(f"cannot read the failsafe parameters: {exc}")
            fixes = {}
        if not problems and not fixes:
            log.info("autopilot failsafe for a dead companion in place", extra={"drone": self.me})
            return
        text = "; ".join(problems)
        if s.gcs_failsafe == "set" and (fixes or not problems) and ap.flavour.name != "px4":
            try:
                for name, value in fixes.items():
                    await ap.set_param(name, value)
            except AutopilotError as exc:
                raise MissionError(
                    f"cannot set the autopilot's GCS failsafe ({', '.join(fixes)}): {exc}"
                ) from None
            log.info(
                "autopilot failsafe for a dead companion set", extra={"drone": self.me, **fixes}
            )
            return
        if not problems:
            return
        if s.gcs_failsafe == "require":
            raise MissionError(
                f"the autopilot's failsafe for a dead companion is not in place: {text}"
            )
        log.warning(
            "the autopilot's failsafe for a dead companion is not in place: flying anyway",
            extra={
                "drone": self.me,
                "problems": text,
                "option": f"safety.gcs_failsafe = {s.gcs_failsafe}",
            },
        )

    def _begin_cover(self) -> None:
        self.phase = "cover"
        self.target = None
        self.wake.set()  # the coverage phase starts now, not at the next tick
        log.info(
            "survey done",
            extra={"drone": self.me, "cell": self.cell, "points": len(self.smap.unvisited())},
        )

    def _entry_cell(self, tel) -> Cell:
        """The flyable cell nearest to a drone that is outside the grid."""
        import numpy as np

        if self._centres is None:
            rr, cc = np.mgrid[0 : self.grid.rows, 0 : self.grid.cols]
            lat, lon = self.grid.cell_centers(rr.ravel(), cc.ravel())
            e, n = self.grid.to_local(lat, lon)
            free = ~np.asarray(self.grid.nogo).ravel()
            self._centres = (np.stack([e, n], 1)[free], np.stack([rr.ravel(), cc.ravel()], 1)[free])
        e, n = self.grid.to_local(tel.lat, tel.lon)
        pts, cells = self._centres
        k = int(np.hypot(pts[:, 0] - e, pts[:, 1] - n).argmin())
        return (int(cells[k][0]), int(cells[k][1]))

    async def _planner_loop(self) -> None:
        """Decides when woken (the telemetry shows the target reached, a peer's state or the
        map changed, the coverage began) and at the slow ``planner.tick_s`` otherwise (bus
        checks, retries, a survey barrier)."""
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.wake.wait(), self.cfg.planner.tick_s)
            trigger = self.wake.since
            self.wake.clear()
            self._check_bus()
            if self.phase == "survey" and self.smap is not None:
                self._note_survey_ends()
            if (
                self.sm.state != State.COVER
                or self._released
                or self.sup.reboot_suspected
                or time.monotonic() < self._retry_at
            ):
                continue
            tel = self.ap.telemetry
            if self.target is not None and not self._reached(tel, self.target):
                continue
            if self.target is not None and not self._at_target:
                # reached, seen here before the telemetry loop said so: the trigger is the
                # telemetry that shows it (its receipt), not whatever woke the planner
                trigger = tel.position_stamp or tel.stamp
            if self.cell is None or (
                self.target is None and self.grid.to_cell(tel.lat, tel.lon) is None
            ):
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
            if decision.cell == self.target or decision.reason in ("hold", "spare"):
                continue  # spare: more drones than points, this one stays where it is
            try:
                wp = waypoint_for(self.grid, decision.cell, self.altitude)
            except UnsafeTarget as exc:
                log.error("unsafe target refused", extra={"drone": self.me, "error": str(exc)})
                continue
            if not await self._command("goto", wp.lat, wp.lon, wp.alt_rel):
                await self._goto_failed()
                continue
            self._goto_failures = 0
            if decision.reason == "policy":
                self.cover.moves += 1
            self.target = decision.cell
            self._at_target = False
            self._state_changed.set()
            # decision latency: from the trigger (the telemetry that showed the target
            # reached, or a peer's change) to the goto written to the link (not to the
            # vehicle's confirmation; where the backend does not say, to now); on the slow
            # tick, from the telemetry the decision was made on
            sent = getattr(self.ap, "goto_sent_at", None) or time.monotonic()
            latency = sent - (trigger or tel.position_stamp or tel.stamp)
            log.info(
                "waypoint",
                extra={
                    "drone": self.me,
                    "cell": decision.cell,
                    "reason": decision.reason,
                    "action": decision.action_name,
                    "latency_ms": round(latency * 1e3, 2),
                },
            )
            await self._ensure_speed(decision.reason)

    async def _goto_failed(self) -> None:
        """Bounded retries with backoff (0.5, 1, 2, 4, 8 s), then the supervisor's
        command_failing row (the abort action, with the reason): never a loop."""
        self._goto_failures += 1
        n = self._goto_failures
        if n < self.cfg.safety.command_failures:
            self._retry_at = time.monotonic() + min(RETRY_BASE_S * 2 ** (n - 1), RETRY_MAX_S)
            return
        found = self.sup.note(
            Fault.COMMAND_FAILING, f"goto failed {n} times in a row: {self._last_error}"
        )
        if found is not None:
            await self._react(found)

    async def _ensure_speed(self, reason: str) -> None:
        """The mission's speed, commanded (DO_CHANGE_SPEED): transit to the area, cover over it.
        Sent after a goto, as ArduCopter forgets a speed given before its first position target."""
        sp = self.mission.speeds
        want = sp.transit if reason == "entry" else sp.cover
        if self._speed_sent == want or not hasattr(self.ap, "change_speed"):
            return
        self._speed_sent = want  # one try per speed: a refusal is logged, not looped on
        if await self._command("change_speed", want):
            log.info("speed commanded", extra={"drone": self.me, "speed_m_s": want, "leg": reason})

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
            log.info(
                "coverage phase",
                extra={"drone": self.me, "cell": self.cell, "points": len(self.smap.unvisited())},
            )
        agents, me = canonical_agents(
            self.smap.agent_cells(), self.me, self.cell, self.smap.claimed_targets()
        )
        return self.planner.decide(agents, me, self.smap.unvisited(), allow_survey=False)

    def _note_survey_ends(self) -> None:
        """Peers seen at the end of their survey route have flown it. Noted on every wake
        and tick of the survey, not only when this drone's own route is done: a peer that
        finished first may have moved on by then (and this drone then waited for it until
        the end of the mission)."""
        for d, state in self.smap.live_agents().items():
            route = self.routes.get(d)
            if route and state.cell == tuple(route[-1]):
                self.survey_finished.add(d)

    def _survey_barrier(self) -> bool:
        """True once every live peer has flown its survey route (stale peers don't count)."""
        self.smap.stale(
            self.smap.clock.physical(), self.cfg.safety.peer_stale_s
        )  # the bus's clock: no wall steps
        self._note_survey_ends()
        live = self.smap.live_agents()
        pending = [d for d in self.routes if d not in self.survey_finished and d in live]
        return not pending

    def _reached(self, tel, cell: Cell) -> bool:
        lat, lon = cell_centre(self.grid, cell)  # cached: this runs on every snapshot
        e0, n0 = self.grid.to_local(lat, lon)
        e1, n1 = self.grid.to_local(tel.lat, tel.lon)
        return math.hypot(e1 - e0, n1 - n0) <= self.mission.acceptance_radius

    def _check_bus(self) -> None:
        if self.bus.refused:
            self._bus_refused()
            return
        now = time.monotonic()
        if self.bus.connected.is_set():
            self._bus_down_since = None
            return
        self._bus_down_since = self._bus_down_since or now
        if (
            now - self._bus_down_since > self.cfg.safety.bus_timeout_s
            and self.sm.state in (State.COVER, State.READY)
            and self.cfg.safety.bus_lost_action == "rtl"
        ):
            log.warning("bus lost: returning", extra={"drone": self.me})
            self._spawn("abort", self._abort("rtl", "bus lost"))

    def _bus_refused(self) -> None:
        """The broker refused this drone for good (credentials, ACL): no operator and no peers
        will ever be heard, so a flying vehicle takes the abort action and a grounded
        companion stops (exit status 2, the configuration's fault). Once."""
        if self._bus_refused_seen:
            return
        self._bus_refused_seen = True
        log.error("bus refused for good", extra={"drone": self.me, "error": self.bus.refused})
        if self.sm.airborne and self.sm.state not in (State.RETURNING, State.LANDING):
            self._spawn("abort", self._abort(self.cfg.safety.abort_action, "bus refused"))
            return
        self.exit_code = ConfigError.exit_code
        self.stop.set()

    async def _status_loop(self) -> None:
        """The own state to the peers when the cell or target changes (with the map's
        deltas: a visit travels with the move onto its cell) and every STATUS_PERIOD_S;
        the status report to the operator when it changed (``_status_due``)."""
        next_state = 0.0
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._state_changed.wait(), STATUS_CHECK_S)
            now = time.monotonic()
            if self._state_changed.is_set() or now >= next_state:
                self._state_changed.clear()
                next_state = now + STATUS_PERIOD_S
                if self.grid is not None and self.cell is not None and not self._released:
                    await self.bus.publish_state(self.cell, self.target)
            if self._status_due(now):
                await self._publish_status()

    def _status_state(self) -> str:
        state = str(self.sm.state)
        if self.sm.state == State.COVER:
            return f"cover:{self.phase}"
        if self.note and self.sm.state in (
            State.PREFLIGHT,
            State.FAILED,
            State.PREEMPTED,
            State.FAILSAFE,
        ):
            return f"{state}: {self.note}"[:160]  # why: pre-arm messages, the fault, the error
        return state

    def _status_key(self, tel) -> tuple:
        """The discrete fields of the status report: any change is reported."""
        return (
            self._status_state(),
            tel.mode,
            self.cell,
            self.target,
            len(self.smap.found) if self.smap else 0,
            len(self.smap.visited) if self.smap else 0,
            int(tel.battery_pct) if math.isfinite(tel.battery_pct) else None,
        )

    def _status_due(self, now: float) -> bool:
        """A status report is due: a discrete field changed, or the drone moved a quarter
        cell or turned STATUS_TURN_DEG since the last one (at most every STATUS_MIN_S);
        otherwise a heartbeat every STATUS_HEARTBEAT_S. (State changes that matter, such as
        ``landed``, are sent at once by their own code, whatever this says.)"""
        last = self._status_sent
        if last is None:
            return True
        at, key, lat, lon, heading = last
        if now - at >= STATUS_HEARTBEAT_S:
            return True
        if now - at < STATUS_MIN_S:
            return False
        tel = self.ap.telemetry
        if self._status_key(tel) != key:
            return True
        quarter = (self.grid.cell_size if self.grid is not None else 20.0) / 4
        if math.isfinite(tel.lat) and math.isfinite(lat):
            from companion.autopilot.base import distance_m

            if distance_m(lat, lon, tel.lat, tel.lon) >= quarter:
                return True
        if math.isfinite(tel.yaw) and math.isfinite(heading):
            turn = abs((math.degrees(tel.yaw) - heading + 180.0) % 360.0 - 180.0)
            if turn >= STATUS_TURN_DEG:
                return True
        return False

    async def _publish_status(self) -> None:
        tel = self.ap.telemetry
        heading = math.degrees(tel.yaw) % 360.0 if math.isfinite(tel.yaw) else math.nan
        lat, lon = _finite(tel.lat, math.nan), _finite(tel.lon, math.nan)
        self._status_sent = (time.monotonic(), self._status_key(tel), lat, lon, heading)
        await self.bus.publish_status(
            state=self._status_state(),
            mode=tel.mode,
            cell=self.cell,
            battery_pct=_finite(tel.battery_pct, math.nan),
            link_age_s=float(self.ap.heartbeat_age),
            found=len(self.smap.found) if self.smap else 0,
            visited=len(self.smap.visited) if self.smap else 0,
            target=self.target,
            lat=lat,
            lon=lon,
            alt_rel=_finite(tel.alt_rel, math.nan),
            heading_deg=heading,
        )

    async def _perception_loop(self) -> None:
        while self.grid is None:
            await asyncio.sleep(0.5)
        source = self.cfg.camera.source or self.mission.drone(self.me).video
        if not source:
            return
        if self._weights is not None:
            with contextlib.suppress(ConfigError):  # refused: _await_weights stops the service
                self._pipeline = await asyncio.shield(self._weights)
        from companion.perception import Perception, same_building

        perception = Perception(
            source,
            self._camera(),
            self.grid,
            self.poses.at,
            pipeline=self._pipeline,
            delay_s=self.cfg.camera.delay_s,
            estimate_delay=self.cfg.camera.estimate_delay,
        )
        seen: list[tuple[float, float, tuple[int, int]]] = []  # own points: lat, lon, cell
        async for ip in perception.points():
            if ip.cell is None or ip.confidence < self.cfg.camera.min_confidence:
                continue
            if self.sm.state != State.COVER:
                continue  # taking off or returning home: not looking for points
            if self.grid.nogo[ip.cell]:
                continue
            if ip.cell not in self.smap.found:
                near = same_building(
                    self.grid, ip.lat, ip.lon, self.smap.found, self.cfg.perception.merge_m, seen
                )
                if near is not None:
                    log.info(
                        "point merged",
                        extra={
                            "drone": self.me,
                            "cell": ip.cell,
                            "into": near,
                            "track": ip.track_id,
                        },
                    )
                    continue
            seen.append((ip.lat, ip.lon, ip.cell))
            del seen[:-SEEN_POINTS]
            if self.smap.add_point(ip.cell, ip.confidence, self.me):
                log.info(
                    "point found",
                    extra={
                        "drone": self.me,
                        "cell": ip.cell,
                        "confidence": round(ip.confidence, 2),
                        "track": ip.track_id,
                        "lat": round(ip.lat, 7),
                        "lon": round(ip.lon, 7),
                    },
                )

    # ------------------------------------------------------------------ actions
    async def _release(self) -> None:
        """Leave the coverage: peers stop counting on this drone (its targets are released)."""
        self._released = True
        self.released_at = time.monotonic()  # for bench/bench_faults.py
        self.target = None
        with contextlib.suppress(Exception):
            await self.bus.goodbye()

    async def _abort(self, action: str, reason: str) -> None:
        if (
            self._takeoff is not None
            and not self._takeoff.done()
            and self._takeoff is not asyncio.current_task()
        ):
            self._takeoff.cancel()
        if self.sm.state in (State.FAILED, State.PREEMPTED, State.FAILSAFE):
            tel = self.ap.telemetry
            if not tel.armed or _on_ground(tel):
                log.info(
                    "abort: the vehicle is on the ground, nothing to command",
                    extra={"drone": self.me, "state": str(self.sm.state), "reason": reason},
                )
                return
            # still flying, whoever flew it: the operator's abort is obeyed (it commands it again)
        if self.sm.state == State.PREFLIGHT and not self.ap.telemetry.armed:
            on_ground = (
                "land" if action == "hold" else action
            )  # returning | landing -> landed at the next check
            self.sm.fire(f"abort:{on_ground}", f"{reason} before takeoff")
            log.info(
                "abort before takeoff: nothing to command",
                extra={"drone": self.me, "reason": reason},
            )
            return
        try:
            self.sm.fire(f"abort:{action}", reason)
        except TransitionError as exc:
            log.error("abort refused", extra={"drone": self.me, "error": str(exc)})
            return
        if not self.sm.airborne and self.sm.state != State.HOLDING:
            return
        await self._release()
        ok = await self._command(AbortAction(action).value)  # rtl, land, hold: Autopilot methods
        log.info(
            "abort commanded",
            extra={"drone": self.me, "action": action, "acknowledged": ok, "reason": reason},
        )

    async def _command(self, name: str, *args) -> bool:
        """Send one autopilot command; errors are logged, not raised (the loops go on)."""
        from companion.autopilot import AutopilotError

        fl = getattr(self.ap, "flavour", None)
        expected = {"rtl": "rtl_mode", "land": "land_mode", "hold": "hold_mode"}.get(name)
        async with self._action_lock:
            if expected and fl is not None:
                self.sup.expect_mode(
                    getattr(fl, expected)
                )  # before sending: its heartbeat may come first
            try:
                await getattr(self.ap, name)(*args)
                return True
            except (AutopilotError, ValueError) as exc:
                self._last_error = str(exc)
                log.error(
                    "autopilot command failed",
                    extra={"drone": self.me, "command": name, "error": str(exc)},
                )
                return False


def _on_ground(tel) -> bool:
    """On the ground by EXTENDED_SYS_STATE (1 ON_GROUND), or, where it is not reported, by altitude."""
    if tel.landed_state:
        return tel.landed_state == 1
    return not math.isfinite(tel.alt_rel) or tel.alt_rel < 1.0


def _not_ready(tel, prearm: bool) -> list[str]:
    """What a ground station would wait for before arming (empty: ready)."""
    missing = []
    if tel.gps_fix < 3:
        missing.append("a 3D GPS fix")
    if not tel.has_position:
        missing.append("a position")
    if tel.home is None:
        missing.append("home (HOME_POSITION)")
    if tel.ekf_flags is not None and not tel.ekf_flags & EKF_PRED_POS_HORIZ_ABS:
        missing.append("the EKF's position estimate")
    if prearm and tel.prearm_ok is False:
        missing.append("the pre-arm checks (SYS_STATUS)")
    return missing


def _finite(x: float, default: float = 0.0) -> float:
    return float(x) if isinstance(x, (int, float)) and math.isfinite(x) else default
