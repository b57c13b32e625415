"""The Autopilot interface through MAVSDK (``mavsdk`` 4.x, the native in-process binding).

An independent MAVLink implementation behind the same interface, chosen with
``connect(..., backend="mavsdk")``. MAVSDK owns its own I/O threads; its callbacks are
handed to the event loop. What comes from where:

  position, attitude, velocity, battery, GPS, home   MAVSDK Telemetry subscriptions
  mode, armed, heartbeat age                         HEARTBEAT via MavlinkDirect, decoded
                                                     with the same flavour table as pymavlink
  arm, disarm, takeoff, rtl, land, goto              MAVSDK Action
  set_mode / hold, command_long                      COMMAND_LONG via MavlinkDirect
                                                     (MAVSDK has no generic set-mode)
  upload_mission                                     MAVSDK MissionRaw

Limits, stated: MAVSDK 4's C API has no MAVLink 2 signing, so signing_key is refused
here (ValueError); hostile-input counters are MAVSDK's business and not exposed
(``stats`` is empty); goto's GotoResult.how is "mavsdk_action" and ``confirmed`` means
MAVSDK's Action reported success.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from collections.abc import AsyncIterator, Callable, Iterable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.autopilot import mission as mission_proto
from companion.autopilot.base import (
    AutopilotError,
    CommandRejected,
    CommandResult,
    CommandTimeout,
    GotoResult,
    LinkLost,
    LinkStats,
    MissionItem,
    MissionUploadError,
    NotConnected,
    Telemetry,
    WrongMode,
    as_mission_items,
    check_target,
)
from companion.autopilot.commands import command_name, result_name
from companion.autopilot.connection import parse
from companion.autopilot.flavours import Flavour
from companion.autopilot.telemetry import Snapshots

log = logging.getLogger("companion.autopilot.mavsdk")

MAV_CMD_DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
MAV_MODE_FLAG_SAFETY_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
_LOG_LEVELS = (logging.DEBUG, logging.INFO, logging.WARNING, logging.ERROR)
_logs_routed = False


def route_mavsdk_logs() -> None:
    """Send MAVSDK's own log lines to the ``mavsdk`` logger instead of stdout (once)."""
    global _logs_routed
    if _logs_routed:
        return
    from mavsdk import log_subscribe

    mlog = logging.getLogger("mavsdk")

    def forward(level: Any, message: str, file: str | None, line: int) -> bool:
        mlog.log(_LOG_LEVELS[min(int(level), 3)], message, extra={"src": f"{file}:{line}"})
        return True

    log_subscribe(forward)
    _logs_routed = True


class MavsdkAutopilot:
    """One vehicle through MAVSDK. Create it with companion.autopilot.connect(backend="mavsdk")."""

    backend = "mavsdk"

    def __init__(
        self,
        mavsdk: Any,
        system: Any,
        flavour: Flavour,
        *,
        heartbeat_timeout: float,
        confirm_timeout: float = 3.0,
    ):
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        self._mavsdk = mavsdk
        self._system = system
        self.flavour = flavour
        self.heartbeat_timeout = heartbeat_timeout
        self.confirm_timeout = confirm_timeout
        self.action = ActionAsync(system)
        self.telemetry_plugin = TelemetryAsync(system)
        self.mission_raw = MissionRawAsync(system)
        self.direct = MavlinkDirectAsync(system)
        self.stats = LinkStats()
        self._sysid = 0
        self.snapshots = Snapshots()
        self._was_ok = False
        self._last_heartbeat = 0.0
        self._heard = asyncio.Event()
        self._closed = False
        self._tasks: list[asyncio.Task] = []

    @classmethod
    async def open(
        cls,
        url: str,
        flavour: Flavour,
        *,
        signing_key: bytes | str | None = None,
        target_system: int | None = None,
        heartbeat_timeout: float = 3.0,
        connect_timeout: float = 10.0,
        tlog: str | None = None,
    ) -> MavsdkAutopilot:
        if tlog:
            raise ValueError("the mavsdk backend cannot record a tlog; use backend='pymavlink'")
        if signing_key is not None:
            raise ValueError(
                "the mavsdk backend cannot sign MAVLink 2 (MAVSDK 4 has no signing API); "
                "use backend='pymavlink'"
            )
        spec = parse(url)
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        route_mavsdk_logs()
        mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        ap = None
        try:
            try:
                await mavsdk.add_any_connection(spec.mavsdk_url)
            except Exception as exc:  # MavsdkConnectionError
                raise NotConnected(f"cannot open {spec.mavsdk_url}: {exc}") from exc
            system = await cls._find_system(mavsdk, target_system, connect_timeout)
            ap = cls(mavsdk, system, flavour, heartbeat_timeout=heartbeat_timeout)
            await ap._start()
            try:
                await asyncio.wait_for(ap._heard.wait(), connect_timeout)
            except TimeoutError:
                raise NotConnected(
                    f"no heartbeat from the vehicle within {connect_timeout:g} s"
                ) from None
        except BaseException:  # close what exists: the plugins before the Mavsdk instance
            with contextlib.suppress(Exception):
                if ap is not None:
                    await ap.close()
                else:
                    mavsdk.destroy()
            raise
        log.info(
            "connected", extra={"url": spec.mavsdk_url, "sysid": ap.sysid, "backend": "mavsdk"}
        )
        return ap

    @staticmethod
    async def _find_system(mavsdk: Any, target_system: int | None, timeout: float) -> Any:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            system = await mavsdk.first_autopilot(timeout_s=max(0.0, min(left, 1.0)))
            if system is not None:
                if target_system is None:
                    return system
                for s in await mavsdk.get_systems():
                    if await s.get_system_id() == target_system:
                        return s
            if time.monotonic() >= deadline:
                raise NotConnected(f"MAVSDK found no autopilot within {timeout:g} s")
            await asyncio.sleep(0.1)

    async def _start(self) -> None:
        self._sysid = await self._system.get_system_id()
        tp = self.telemetry_plugin
        streams: list[tuple[Callable[[], AsyncIterator[Any]], Callable[[Any], dict[str, Any]]]] = [
            (
                tp.subscribe_position,
                lambda p: {
                    "lat": p.latitude_deg,
                    "lon": p.longitude_deg,
                    "alt_amsl": p.absolute_altitude_m,
                    "alt_rel": p.relative_altitude_m,
                },
            ),
            (
                tp.subscribe_attitude_euler,
                lambda a: {
                    "roll": math.radians(a.roll_deg),
                    "pitch": math.radians(a.pitch_deg),
                    "yaw": math.radians((a.yaw_deg + 180.0) % 360.0 - 180.0),
                },
            ),
            (
                tp.subscribe_velocity_ned,
                lambda v: {"vn": v.north_m_s, "ve": v.east_m_s, "vd": v.down_m_s},
            ),
            (
                tp.subscribe_battery,
                lambda b: {"battery_v": b.voltage_v, "battery_pct": b.remaining_percent},
            ),
            (tp.subscribe_gps_info, lambda g: {"gps_fix": int(g.fix_type)}),
            (
                tp.subscribe_home,
                lambda h: {"home": (h.latitude_deg, h.longitude_deg, h.absolute_altitude_m)},
            ),
        ]
        self._tasks = [asyncio.create_task(self._follow(sub, conv)) for sub, conv in streams]
        self._tasks.append(
            asyncio.create_task(
                self._follow(lambda: self.direct.subscribe_message("HEARTBEAT"), self._heartbeat)
            )
        )
        self._tasks.append(asyncio.create_task(self._watch_link()))
        # Autopilots stream only what is asked for (ArduPilot); MAVSDK asks on set_rate_*.
        for set_rate, hz in (
            (tp.set_rate_position, 10.0),
            (tp.set_rate_attitude_euler, 10.0),
            (tp.set_rate_velocity_ned, 10.0),
            (tp.set_rate_battery, 1.0),
            (tp.set_rate_gps_info, 2.0),
            (tp.set_rate_home, 0.5),
        ):
            try:
                await set_rate(hz)
            except Exception as exc:  # noqa: BLE001 - a refused rate is not fatal
                log.info(
                    "MAVSDK set_rate refused", extra={"call": set_rate.__name__, "error": str(exc)}
                )

    async def _follow(
        self,
        subscribe: Callable[[], AsyncIterator[Any]],
        convert: Callable[[Any], dict[str, Any] | None],
    ) -> None:
        async for item in subscribe():
            try:
                changes = convert(item)
            except Exception:  # noqa: BLE001 - a malformed update must not kill the stream
                self.stats.parse_errors += 1
                continue
            if changes:
                self._update(changes)

    def _heartbeat(self, msg: Any) -> dict[str, Any] | None:
        if msg.system_id != self._sysid or msg.component_id != 1:
            self.stats.foreign += 1
            return None
        fields = json.loads(msg.fields_json)
        self.stats.received += 1
        self._last_heartbeat = time.monotonic()
        self._heard.set()
        return {
            "mode": self.flavour.mode_name(int(fields["custom_mode"])),
            "armed": bool(int(fields["base_mode"]) & MAV_MODE_FLAG_SAFETY_ARMED),
            "system_status": int(fields["system_status"]),
        }

    def _update(self, changes: dict[str, Any]) -> None:
        for key in (
            "lat",
            "lon",
            "alt_rel",
            "alt_amsl",
            "roll",
            "pitch",
            "yaw",
            "vn",
            "ve",
            "vd",
            "battery_v",
            "battery_pct",
        ):
            if key in changes and not math.isfinite(changes[key]):
                changes.pop(key)  # MAVSDK reports NaN for "unknown"
        if "home" in changes and not all(math.isfinite(v) for v in changes["home"]):
            changes.pop("home")
        if changes:
            self.snapshots.publish(changes, time.monotonic())

    async def _watch_link(self) -> None:
        """Wake wait_for() when link_ok flips (no message arrives when the link is lost)."""
        while True:
            await asyncio.sleep(0.1)
            ok = self.link_ok
            if ok != self._was_ok:
                self._was_ok = ok
                if not ok:
                    self.stats.link_losses += 1
                log.log(
                    logging.INFO if ok else logging.WARNING,
                    "link recovered" if ok else "link lost",
                    extra={"sysid": self._sysid},
                )
                self.snapshots.poke()

    async def close(self) -> None:
        """Stop the subscriptions and destroy the MAVSDK instance (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        # Plugins go first, here on the loop thread: left to the garbage collector, a
        # plugin's __del__ can run on an executor thread at the same moment as the
        # Mavsdk destroy below, which aborts the native core.
        for plugin in (self.action, self.telemetry_plugin, self.mission_raw, self.direct):
            with contextlib.suppress(Exception):
                plugin.destroy()
        self._mavsdk.destroy()

    # ------------------------------------------------------------------- state

    @property
    def telemetry(self) -> Telemetry:
        return self.snapshots.current

    @property
    def heartbeat_age(self) -> float:
        return time.monotonic() - self._last_heartbeat if self._last_heartbeat else float("inf")

    @property
    def link_ok(self) -> bool:
        return not self._closed and self.heartbeat_age <= self.heartbeat_timeout

    @property
    def sysid(self) -> int:
        return self._sysid

    def telemetry_updates(self) -> AsyncIterator[Telemetry]:
        """The current snapshot, then each newer one (latest only)."""
        return self.snapshots.updates()

    async def wait_for(self, predicate: Callable[[Telemetry], bool], timeout: float) -> Telemetry:
        return await self.snapshots.wait_for(predicate, timeout)

    async def wait_reached(
        self,
        lat: float,
        lon: float,
        alt_rel: float,
        *,
        radius_m: float = 1.0,
        timeout: float = 60.0,
    ) -> Telemetry:
        return await self.snapshots.wait_reached(
            lat, lon, alt_rel, radius_m=radius_m, timeout=timeout
        )

    def _check(self) -> None:
        if self._closed:
            raise NotConnected("link closed")
        if not self.link_ok:
            raise LinkLost(f"no heartbeat from system {self._sysid} for {self.heartbeat_age:.1f} s")

    # ---------------------------------------------------------------- commands

    async def _action(self, what: str, command: int, call: Callable[[], Any]) -> CommandResult:
        from mavsdk.plugins.action import ActionError, ActionResult

        self._check()
        sent = time.monotonic()
        try:
            await call()
        except ActionError as exc:
            res = exc.result
            if res == ActionResult.TIMEOUT:
                raise CommandTimeout(what, 1, 0.0) from exc
            if res in (ActionResult.NO_SYSTEM, ActionResult.CONNECTION_ERROR):
                raise LinkLost(f"{what}: {res.name}") from exc
            raise CommandRejected(what, int(res), f"ACTION_{res.name}") from exc
        return CommandResult(
            command, command_name(command), 0, "MAV_RESULT_ACCEPTED", 1, time.monotonic() - sent
        )

    async def _confirm(self, predicate: Callable[[Telemetry], bool], what: str) -> None:
        try:
            await self.wait_for(predicate, self.confirm_timeout)
        except TimeoutError:
            self._check()
            raise CommandTimeout(
                f"{what} (acknowledged, but the heartbeat does not show it)",
                1,
                self.confirm_timeout,
            ) from None

    async def arm(self) -> CommandResult:
        res = await self._action("arm", 400, self.action.arm)
        await self._confirm(lambda t: t.armed, "arm")
        return res

    async def disarm(self) -> CommandResult:
        res = await self._action("disarm", 400, self.action.disarm)
        await self._confirm(lambda t: not t.armed, "disarm")
        return res

    async def command_long(self, command: int, *params: float) -> CommandResult:
        """Any COMMAND_LONG through MavlinkDirect.send_command (MAVSDK retransmits it and
        waits for the final COMMAND_ACK, IN_PROGRESS included)."""
        from mavsdk.plugins.mavlink_direct import MavlinkDirectError, MavlinkMessage

        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError("COMMAND_LONG takes at most 7 params")
        self._check()
        fields = {
            "target_system": self._sysid,
            "target_component": 1,
            "command": int(command),
            "confirmation": 0,
            **{f"param{i + 1}": v for i, v in enumerate(p)},
        }
        what = command_name(command)
        sent = time.monotonic()
        try:
            ack = await self.direct.send_command(
                MavlinkMessage("COMMAND_LONG", 0, 0, self._sysid, 1, json.dumps(fields))
            )
        except MavlinkDirectError as exc:
            raise CommandTimeout(what, 1, 0.0) from exc
        result = int(json.loads(ack.fields_json).get("result", -1))
        if result != 0:
            raise CommandRejected(what, result, result_name(result))
        return CommandResult(int(command), what, 0, result_name(0), 1, time.monotonic() - sent)

    async def set_mode(self, mode: str) -> CommandResult:
        """DO_SET_MODE (MAVSDK has no generic set-mode), then the heartbeat must show it."""
        name = self.flavour.resolve(mode)
        res = await self.command_long(MAV_CMD_DO_SET_MODE, *self.flavour.set_mode_params(name))
        await self._confirm(lambda t: t.mode == name, f"set_mode {name}")
        return res

    async def takeoff(self, alt_rel: float) -> CommandResult:
        check_target(0.0, 0.0, alt_rel)
        self._check()
        with contextlib.suppress(Exception):
            await self.action.set_takeoff_altitude(float(alt_rel))
        return await self._action("takeoff", 22, self.action.takeoff)

    async def hold(self) -> CommandResult:
        return await self.set_mode(self.flavour.hold_mode)

    async def rtl(self) -> CommandResult:
        return await self._action("rtl", 20, self.action.return_to_launch)

    async def land(self) -> CommandResult:
        return await self._action("land", 21, self.action.land)

    async def goto(self, lat: float, lon: float, alt_rel: float) -> GotoResult:
        """Action.goto_location at home AMSL + ``alt_rel``; confirmed = MAVSDK reported success."""
        check_target(lat, lon, alt_rel)
        self._check()
        if self.telemetry.mode != self.flavour.guided:
            raise WrongMode(
                f"goto needs {self.flavour.guided} mode; the vehicle is in {self.telemetry.mode}"
            )
        home = self.telemetry.home
        if home is None:
            raise AutopilotError("goto needs the home position (AMSL), not received yet")
        res = await self._action(
            "goto",
            192,
            lambda: self.action.goto_location(
                float(lat), float(lon), home[2] + float(alt_rel), math.nan
            ),
        )
        return GotoResult(lat, lon, alt_rel, True, "mavsdk_action", 1, res.rtt_s)

    async def upload_mission(
        self, items: Iterable[MissionItem | tuple[float, float, float]]
    ) -> int:
        from mavsdk.plugins.mission_raw import MissionItem as RawItem
        from mavsdk.plugins.mission_raw import MissionRawError

        planned = mission_proto.plan(
            as_mission_items(items), self.telemetry.home, self.flavour.mission_home_item
        )
        self._check()
        raw = [
            RawItem(
                seq,
                it.frame,
                it.command,
                1 if seq == 0 else 0,
                int(it.autocontinue),
                *map(float, it.params),
                round(it.lat * 1e7),
                round(it.lon * 1e7),
                float(it.alt_rel),
                0,
            )
            for seq, it in enumerate(planned)
        ]
        try:
            await self.mission_raw.upload_mission(raw)
        except MissionRawError as exc:
            raise MissionUploadError(int(exc.result), f"MISSION_RAW_{exc.result.name}") from exc
        return len(raw)

    async def start_mission(self) -> CommandResult:
        return await self.set_mode(self.flavour.auto_mode)

    def __repr__(self) -> str:
        return f"MavsdkAutopilot(sysid={self.sysid}, flavour={self.flavour.name}, link_ok={self.link_ok})"
