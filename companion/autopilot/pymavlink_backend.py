"""The Autopilot interface over pymavlink: link + telemetry + commands + mission + flavour.

Confirmation rules (what each call's return means):
  arm/disarm     COMMAND_ACK accepted, then a HEARTBEAT showing the new armed state
  set_mode/hold  COMMAND_ACK accepted (or SET_MODE where DO_SET_MODE is unsupported),
                 then a HEARTBEAT showing the mode
  takeoff, rtl, land, start_mission   COMMAND_ACK accepted (start_mission: the mode too)
  goto           see GotoResult: PX4 -> DO_REPOSITION's COMMAND_ACK; ArduPilot ->
                 SET_POSITION_TARGET_GLOBAL_INT, confirmed by a POSITION_TARGET_GLOBAL_INT
                 echo of the same target (asked for at once with REQUEST_MESSAGE), or
                 "sent" when the vehicle has shown it never sends that message
  upload_mission the final MISSION_ACK(MAV_MISSION_ACCEPTED)
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import AsyncIterator, Callable, Iterable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.autopilot import mission as mission_proto
from companion.autopilot import signing as signing_mod
from companion.autopilot.base import (
    AutopilotError,
    CommandResult,
    CommandTimeout,
    GotoResult,
    LinkStats,
    MissionItem,
    NotConnected,
    StatusText,
    Telemetry,
    WrongMode,
    as_mission_items,
    check_target,
)
from companion.autopilot.commands import Commander, command_name
from companion.autopilot.connection import open_mavfile, parse
from companion.autopilot.flavours import Flavour
from companion.autopilot.link import MavlinkLink
from companion.autopilot.telemetry import DATA_STREAMS, STREAMS, TelemetryTracker

log = logging.getLogger("companion.autopilot")

MAV_CMD_NAV_WAYPOINT = mavlink.MAV_CMD_NAV_WAYPOINT
MAV_CMD_NAV_RETURN_TO_LAUNCH = mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH
MAV_CMD_NAV_LAND = mavlink.MAV_CMD_NAV_LAND
MAV_CMD_NAV_TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
MAV_CMD_DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
MAV_CMD_DO_CHANGE_SPEED = mavlink.MAV_CMD_DO_CHANGE_SPEED
MAV_CMD_DO_REPOSITION = mavlink.MAV_CMD_DO_REPOSITION
MAV_CMD_COMPONENT_ARM_DISARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
MAV_CMD_SET_MESSAGE_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
MAV_CMD_REQUEST_MESSAGE = mavlink.MAV_CMD_REQUEST_MESSAGE
MAV_FRAME_GLOBAL = mavlink.MAV_FRAME_GLOBAL
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
MAV_DO_REPOSITION_FLAGS_CHANGE_MODE = mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
MSG_POSITION_TARGET_GLOBAL_INT = mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT
MSG_HOME_POSITION = mavlink.MAVLINK_MSG_ID_HOME_POSITION
# SET_POSITION_TARGET type_mask: use position only (ignore velocity, acceleration, yaw, yaw rate).
TYPE_MASK_POSITION = 0b0000_1101_1111_1000
ECHO_REPOLL_S = 0.02  # re-ask for the echo at most this often while it shows an old target
_RELATIVE_FRAMES = {3, 6}  # GLOBAL_RELATIVE_ALT(_INT)
_ABSOLUTE_FRAMES = {0, 5}  # GLOBAL(_INT): AMSL


class PymavlinkAutopilot:
    """One vehicle over a pymavlink link. Create it with companion.autopilot.connect()."""

    backend = "pymavlink"

    def __init__(
        self,
        link: MavlinkLink,
        flavour: Flavour,
        *,
        command_timeout: float = 1.0,
        command_retries: int = 3,
        confirm_timeout: float = 3.0,
    ):
        self.link = link
        self.flavour = flavour
        self.tracker = TelemetryTracker(flavour)
        self.commander = Commander(link, timeout=command_timeout, retries=command_retries)
        self.command_timeout = command_timeout
        self.command_retries = command_retries
        self.confirm_timeout = confirm_timeout
        self._echo_supported: bool | None = (
            None  # does the vehicle send POSITION_TARGET_GLOBAL_INT?
        )
        self._background: set[asyncio.Task] = set()
        # time.monotonic() at which the last goto's target was written to the link (the
        # companion's decision latency ends there, not at the vehicle's confirmation)
        self.goto_sent_at: float | None = None
        link.add_handler(self.tracker.apply)
        link.on_state = self._on_link_state

    # ------------------------------------------------------------------ opening

    @classmethod
    async def open(
        cls,
        url: str,
        flavour: Flavour,
        *,
        signing_key: bytes | str | None = None,
        accept_unsigned: bool = False,
        target_system: int | None = None,
        source_system: int | None = None,
        heartbeat_timeout: float = 3.0,
        connect_timeout: float = 10.0,
        command_timeout: float = 1.0,
        command_retries: int = 3,
        request_streams: bool = True,
        tlog: str | None = None,
    ) -> PymavlinkAutopilot:
        spec = parse(url)
        key = signing_mod.parse_key(signing_key) if signing_key is not None else None
        loop = asyncio.get_running_loop()
        try:
            conn = await loop.run_in_executor(None, open_mavfile, spec, source_system or 1, 191)
        except OSError as exc:
            raise NotConnected(f"cannot open {spec}: {exc}") from exc
        if key is not None:
            signing_mod.setup(conn, key, accept_unsigned=accept_unsigned)
        link = MavlinkLink(
            conn,
            target_system=target_system,
            source_system=source_system,
            heartbeat_timeout=heartbeat_timeout,
        )
        ap = cls(link, flavour, command_timeout=command_timeout, command_retries=command_retries)
        if tlog:
            try:
                link.start_tlog(tlog)
            except OSError as exc:
                await ap.close()
                raise ValueError(f"cannot write tlog {tlog}: {exc}") from None
        await link.start()
        try:
            await link.wait_vehicle(connect_timeout)
            if request_streams:
                await ap.request_streams()
        except BaseException:
            await ap.close()
            raise
        log.info(
            "connected",
            extra={
                "url": str(spec),
                "sysid": link.target_system,
                "flavour": flavour.name,
                "signed": key is not None,
            },
        )
        return ap

    async def request_streams(self) -> None:
        """Ask for STREAMS by SET_MESSAGE_INTERVAL; REQUEST_DATA_STREAM if that is refused."""
        fallback = False
        for msg_id, hz in STREAMS.items():
            try:
                await self.commander.long(
                    MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz, timeout=0.5, retries=1
                )
            except AutopilotError as exc:
                log.info(
                    "SET_MESSAGE_INTERVAL refused; using REQUEST_DATA_STREAM too",
                    extra={"msg_id": msg_id, "error": str(exc)},
                )
                if not self.link_ok:
                    return
                fallback = True
                if isinstance(exc, CommandTimeout) or getattr(exc, "result", None) == 3:
                    break  # unanswered or UNSUPPORTED: the command itself is not there
        if fallback:
            for stream, hz in DATA_STREAMS:
                self.link.send(
                    "request_data_stream",
                    self.link.target_system,
                    self.link.target_component,
                    stream,
                    hz,
                    1,
                )
        with contextlib.suppress(AutopilotError):
            await self.commander.long(
                MAV_CMD_REQUEST_MESSAGE, MSG_HOME_POSITION, timeout=0.5, retries=1
            )

    def _on_link_state(self, ok: bool) -> None:
        self.tracker.poke()  # re-evaluate wait_for() predicates that look at link_ok
        if ok:  # a rebooted vehicle forgets its stream rates: ask again
            task = asyncio.get_running_loop().create_task(self.request_streams())
            self._background.add(task)
            task.add_done_callback(self._background.discard)

    async def close(self) -> None:
        """Stop the heartbeat and the reader thread and close the link (idempotent)."""
        for task in list(self._background):
            task.cancel()
        await self.link.close()

    # ------------------------------------------------------------------- state

    @property
    def telemetry(self) -> Telemetry:
        """The latest snapshot (replaced, never mutated, on each update)."""
        return self.tracker.current

    @property
    def link_ok(self) -> bool:
        return self.link.link_ok

    @property
    def heartbeat_age(self) -> float:
        return self.link.heartbeat_age

    @property
    def sysid(self) -> int:
        return int(self.link.target_system or 0)

    @property
    def stats(self) -> LinkStats:
        return self.link.stats

    @property
    def status_texts(self) -> list[StatusText]:
        """The vehicle's recent STATUSTEXTs (oldest first; ``seq`` counts every one)."""
        return list(self.tracker.texts)

    def telemetry_updates(self) -> AsyncIterator[Telemetry]:
        """Async iterator over snapshots: the current one, then each newer one."""
        return self.tracker.updates()

    async def wait_for(self, predicate: Callable[[Telemetry], bool], timeout: float) -> Telemetry:
        """The first snapshot satisfying ``predicate`` (re-checked on every update and on
        link loss/recovery); TimeoutError after ``timeout`` seconds."""
        return await self.tracker.wait_for(predicate, timeout)

    async def wait_reached(
        self,
        lat: float,
        lon: float,
        alt_rel: float,
        *,
        radius_m: float = 1.0,
        timeout: float = 60.0,
    ) -> Telemetry:
        """Wait until within ``radius_m`` of the target (horizontally and vertically)."""
        return await self.tracker.wait_reached(
            lat, lon, alt_rel, radius_m=radius_m, timeout=timeout
        )

    # ---------------------------------------------------------------- commands

    async def command_long(
        self, command: int, *params: float, timeout: float | None = None, retries: int | None = None
    ) -> CommandResult:
        """Any COMMAND_LONG with ack/timeout/retry (see companion.autopilot.commands)."""
        return await self.commander.long(command, *params, timeout=timeout, retries=retries)

    async def arm(self) -> CommandResult:
        """Arm; returns once acknowledged and a heartbeat reports the vehicle armed."""
        res = await self.commander.long(MAV_CMD_COMPONENT_ARM_DISARM, 1)
        await self._confirm(lambda t: t.armed, "arm")
        return res

    async def disarm(self) -> CommandResult:
        res = await self.commander.long(MAV_CMD_COMPONENT_ARM_DISARM, 0)
        await self._confirm(lambda t: not t.armed, "disarm")
        return res

    async def set_mode(self, mode: str) -> CommandResult:
        """Switch flight mode (flavour's names, case-insensitive, e.g. GUIDED, LOITER, RTL);
        returns once acknowledged and a heartbeat reports the mode."""
        name = self.flavour.resolve(mode)
        p1, p2, p3 = self.flavour.set_mode_params(name)
        res = await self.commander.long(MAV_CMD_DO_SET_MODE, p1, p2, p3)
        await self._confirm(lambda t: t.mode == name, f"set_mode {name}")
        return res

    async def _confirm(self, predicate: Callable[[Telemetry], bool], what: str) -> None:
        try:
            await self.wait_for(predicate, self.confirm_timeout)
        except TimeoutError:
            self.link.check_usable()
            raise CommandTimeout(
                f"{what} (acknowledged, but the heartbeat does not show it)",
                1,
                self.confirm_timeout,
            ) from None

    async def takeoff(self, alt_rel: float) -> CommandResult:
        """NAV_TAKEOFF to ``alt_rel`` metres above home (ArduPilot: in GUIDED, armed)."""
        t = self.telemetry
        check_target(t.lat if t.has_position else 0.0, t.lon if t.has_position else 0.0, alt_rel)
        if self.flavour.takeoff_amsl:
            alt = self._home_amsl("takeoff") + alt_rel
            return await self.commander.long(
                MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt
            )
        return await self.commander.long(MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_rel)

    async def change_speed(self, speed_m_s: float, speed_type: int | None = None) -> CommandResult:
        """MAV_CMD_DO_CHANGE_SPEED: horizontal ground speed (default SPEED_TYPE_GROUNDSPEED), no
        throttle change (-1). ArduCopter obeys it in GUIDED and AUTO until the mode (or, in
        GUIDED, the kind of target) changes."""
        from companion.autopilot.connection import mavlink2

        m = mavlink2().mavlink
        if not (
            isinstance(speed_m_s, (int, float)) and math.isfinite(speed_m_s) and 0 < speed_m_s <= 50
        ):
            raise ValueError(f"speed must be in (0, 50] m/s, got {speed_m_s!r}")
        kind = m.SPEED_TYPE_GROUNDSPEED if speed_type is None else speed_type
        return await self.commander.long(m.MAV_CMD_DO_CHANGE_SPEED, kind, float(speed_m_s), -1)

    async def get_param(self, name: str, timeout: float | None = None) -> float:
        """Read one parameter (PARAM_REQUEST_READ -> PARAM_VALUE), with the link's retries;
        CommandTimeout when the vehicle does not answer (it may not have that parameter)."""
        return await self._param(name, None, timeout)

    async def set_param(self, name: str, value: float, timeout: float | None = None) -> float:
        """Set one parameter (PARAM_SET, confirmed by the PARAM_VALUE echo); the value now set."""
        return await self._param(name, float(value), timeout)

    async def _param(self, name: str, value: float | None, timeout: float | None) -> float:
        from companion.autopilot.connection import mavlink2

        m = mavlink2().mavlink
        link = self.link
        link.check_usable()
        timeout = self.command_timeout if timeout is None else timeout
        key = name.encode()[:16]

        def is_value(msg: Any) -> bool:
            pid = msg.param_id.encode() if isinstance(msg.param_id, str) else bytes(msg.param_id)
            return msg.get_type() == "PARAM_VALUE" and pid.rstrip(b"\x00") == key

        with link.subscribe(is_value) as inbox:
            for _ in range(1 + self.command_retries):
                if value is None:
                    link.send(
                        "param_request_read", link.target_system, link.target_component, key, -1
                    )
                else:
                    link.send(
                        "param_set",
                        link.target_system,
                        link.target_component,
                        key,
                        value,
                        m.MAV_PARAM_TYPE_REAL32,
                    )
                deadline = time.monotonic() + timeout
                while (left := deadline - time.monotonic()) > 0:
                    try:
                        msg = await link.next(inbox, left)
                    except TimeoutError:
                        break
                    if value is None or abs(float(msg.param_value) - value) <= 1e-3 * max(
                        1.0, abs(value)
                    ):
                        return float(msg.param_value)
        what = f"param {'read' if value is None else 'set'} {name}"
        raise CommandTimeout(what, 1 + self.command_retries, timeout)

    async def hold(self) -> CommandResult:
        """Stop and hold position (ArduPilot LOITER, PX4 Hold). ArduPilot needs
        set_mode("GUIDED") again before the next goto."""
        return await self.set_mode(self.flavour.hold_mode)

    async def rtl(self) -> CommandResult:
        """Return to launch (NAV_RETURN_TO_LAUNCH)."""
        return await self.commander.long(MAV_CMD_NAV_RETURN_TO_LAUNCH)

    async def land(self) -> CommandResult:
        """Land where the vehicle is (NAV_LAND at the current position)."""
        if self.flavour.name == "px4":
            return await self.commander.long(
                MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan
            )
        return await self.commander.long(MAV_CMD_NAV_LAND)

    async def goto(self, lat: float, lon: float, alt_rel: float) -> GotoResult:
        """Fly to (lat, lon) at ``alt_rel`` metres above home. See GotoResult for what the
        returned value establishes. ValueError for a bad target (nothing is sent),
        WrongMode outside the flavour's guided mode."""
        check_target(lat, lon, alt_rel)
        self.link.check_usable()
        if self.telemetry.mode != self.flavour.guided:
            raise WrongMode(
                f"goto needs {self.flavour.guided} mode; the vehicle is in {self.telemetry.mode}"
            )
        if self.flavour.goto_by_reposition:
            res = await self.commander.int_(
                MAV_CMD_DO_REPOSITION,
                MAV_FRAME_GLOBAL,
                -1.0,
                MAV_DO_REPOSITION_FLAGS_CHANGE_MODE,
                0.0,
                math.nan,
                round(lat * 1e7),
                round(lon * 1e7),
                self._home_amsl("goto") + alt_rel,
            )
            self.goto_sent_at = time.monotonic() - res.rtt_s  # the acknowledged (last) send
            return GotoResult(lat, lon, alt_rel, True, "command_ack", res.attempts, res.rtt_s)
        return await self._goto_position_target(lat, lon, alt_rel)

    async def _goto_position_target(self, lat: float, lon: float, alt_rel: float) -> GotoResult:
        link = self.link
        lat_i, lon_i = round(lat * 1e7), round(lon * 1e7)
        home = self.telemetry.home

        def matches(m: Any) -> bool:
            if abs(m.lat_int - lat_i) > 2 or abs(m.lon_int - lon_i) > 2:
                return False
            if m.coordinate_frame in _RELATIVE_FRAMES:
                return abs(m.alt - alt_rel) <= 0.5
            if m.coordinate_frame in _ABSOLUTE_FRAMES and home is not None:
                return abs(m.alt - (home[2] + alt_rel)) <= 0.5
            return True

        def request_echo() -> None:  # ask for POSITION_TARGET_GLOBAL_INT now (ack ignored)
            link.send(
                "command_long",
                link.target_system,
                link.target_component,
                MAV_CMD_REQUEST_MESSAGE,
                0,
                MSG_POSITION_TARGET_GLOBAL_INT,
                0,
                0,
                0,
                0,
                0,
                0,
            )

        attempts = 1 + self.command_retries if self._echo_supported is not False else 1
        with link.subscribe(lambda m: m.get_type() == "POSITION_TARGET_GLOBAL_INT") as inbox:
            for attempt in range(1, attempts + 1):
                sent = time.monotonic()
                link.send(
                    "set_position_target_global_int",
                    int(sent * 1000) & 0xFFFFFFFF,
                    link.target_system,
                    link.target_component,
                    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                    TYPE_MASK_POSITION,
                    lat_i,
                    lon_i,
                    float(alt_rel),
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                )
                self.goto_sent_at = time.monotonic()
                if self._echo_supported is False and not self.tracker.position_target_seen:
                    return GotoResult(lat, lon, alt_rel, False, "sent", 1, None)
                request_echo()
                asked, heard = sent, False
                deadline = sent + self.command_timeout
                while (left := deadline - time.monotonic()) > 0:
                    try:
                        echo = await link.next(inbox, min(left, ECHO_REPOLL_S))
                    except TimeoutError:
                        echo = None
                    if echo is not None:
                        heard = True
                        if matches(echo):
                            self._echo_supported = True
                            return GotoResult(
                                lat,
                                lon,
                                alt_rel,
                                True,
                                "position_target_echo",
                                attempt,
                                time.monotonic() - sent,
                            )
                    # An old target (the vehicle had not applied ours yet): ask again, paced.
                    if heard and time.monotonic() - asked >= ECHO_REPOLL_S:
                        request_echo()
                        asked = time.monotonic()
                if (
                    not heard
                    and self._echo_supported is None
                    and not self.tracker.position_target_seen
                ):
                    self._echo_supported = False
                    log.info("vehicle sends no POSITION_TARGET_GLOBAL_INT; gotos are unconfirmed")
                    return GotoResult(lat, lon, alt_rel, False, "sent", attempt, None)
        raise CommandTimeout(
            "goto (SET_POSITION_TARGET_GLOBAL_INT echo)", attempts, self.command_timeout
        )

    def _home_amsl(self, what: str) -> float:
        home = self.telemetry.home
        if home is None:
            raise AutopilotError(f"{what} needs the home position (AMSL), not received yet")
        return home[2]

    # ----------------------------------------------------------------- mission

    async def upload_mission(
        self, items: Iterable[MissionItem | tuple[float, float, float]]
    ) -> int:
        """Upload waypoints ((lat, lon, alt_rel) tuples or MissionItem); returns the count
        the vehicle accepted (including ArduPilot's home item at seq 0)."""
        checked = as_mission_items(items)
        planned = mission_proto.plan(checked, self.telemetry.home, self.flavour.mission_home_item)
        return await mission_proto.upload(self.link, planned, timeout=self.command_timeout)

    async def start_mission(self) -> CommandResult:
        """Fly the uploaded mission (switch to the flavour's AUTO mode)."""
        return await self.set_mode(self.flavour.auto_mode)

    def __repr__(self) -> str:
        return (
            f"PymavlinkAutopilot(sysid={self.sysid}, flavour={self.flavour.name}, "
            f"link_ok={self.link_ok}, mode={self.telemetry.mode})"
        )


__all__ = ["PymavlinkAutopilot", "command_name"]
