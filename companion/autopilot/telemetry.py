"""Telemetry: turning the vehicle's messages into Telemetry snapshots, and asking for them.

TelemetryTracker.apply() folds one message into a new immutable snapshot (the previous
one is never mutated, so a consumer holding it sees a consistent state). Values that
fail basic sanity (non-finite, latitude beyond +-90...) are dropped and counted in
``rejected`` rather than stored.

STREAMS lists what the link asks for, and at what rate (SET_MESSAGE_INTERVAL, falling back
to REQUEST_DATA_STREAM on autopilots that refuse it).
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
from collections import deque
from collections.abc import AsyncIterator, Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.autopilot.base import StatusText, Telemetry, distance_m
from companion.autopilot.flavours import Flavour

MAV_MODE_FLAG_SAFETY_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
MAV_SYS_STATUS_PREARM_CHECK = mavlink.MAV_SYS_STATUS_PREARM_CHECK
REBOOT_BACKSTEP_MS = 1000  # time_boot_ms going back by more than this: the autopilot rebooted

# message id -> rate in Hz
STREAMS: dict[int, float] = {
    33: 10.0,  # GLOBAL_POSITION_INT
    30: 10.0,  # ATTITUDE
    1: 2.0,  # SYS_STATUS
    24: 2.0,  # GPS_RAW_INT
    147: 1.0,  # BATTERY_STATUS
    245: 1.0,  # EXTENDED_SYS_STATE
    87: 2.0,  # POSITION_TARGET_GLOBAL_INT (goto confirmation)
    242: 0.5,  # HOME_POSITION
    193: 1.0,  # EKF_STATUS_REPORT (ardupilotmega; PX4 refuses it, harmlessly)
}
# REQUEST_DATA_STREAM fallback: (MAV_DATA_STREAM, rate Hz)
DATA_STREAMS: tuple[tuple[int, int], ...] = (
    (2, 2),  # EXTENDED_STATUS: SYS_STATUS, GPS_RAW_INT, POSITION_TARGET_GLOBAL_INT
    (6, 10),  # POSITION: GLOBAL_POSITION_INT
    (10, 10),  # EXTRA1: ATTITUDE
    (12, 1),  # EXTRA3: BATTERY_STATUS, EXTENDED_SYS_STATE
)


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class Snapshots:
    """The latest Telemetry, replaced (never mutated) on each change, and ways to wait on it.

    ``poke()`` wakes waiters without a new snapshot (the link uses it when the link state
    changes, so ``wait_for(lambda t: not ap.link_ok, ...)`` is re-evaluated).
    """

    def __init__(self) -> None:
        self.current = Telemetry()
        self._changed = asyncio.Event()

    def publish(self, changes: dict[str, Any], stamp: float) -> None:
        """A new snapshot with ``changes`` applied, stamped ``stamp`` (time.monotonic())."""
        changes["stamp"] = stamp
        if "lat" in changes:
            changes["position_stamp"] = stamp
        self.current = dataclasses.replace(self.current, **changes)
        self.poke()

    def poke(self) -> None:
        self._changed.set()
        self._changed = asyncio.Event()

    async def updates(self) -> AsyncIterator[Telemetry]:
        """Yield the current snapshot, then each newer one (latest only: a slow consumer
        skips intermediate snapshots rather than queueing them)."""
        last = None
        while True:
            snap = self.current
            if snap is not last:
                last = snap
                yield snap
            await self._changed.wait()

    async def wait_for(self, predicate: Callable[[Telemetry], bool], timeout: float) -> Telemetry:
        """The first snapshot satisfying ``predicate`` (re-checked on every change or poke);
        TimeoutError after ``timeout`` seconds."""

        async def first() -> Telemetry:
            while not predicate(self.current):
                await self._changed.wait()
            return self.current

        return await asyncio.wait_for(first(), timeout)

    async def wait_reached(
        self,
        lat: float,
        lon: float,
        alt_rel: float,
        *,
        radius_m: float = 1.0,
        timeout: float = 60.0,
    ) -> Telemetry:
        """Wait until the vehicle is within ``radius_m`` of the target horizontally and
        vertically; TimeoutError after ``timeout`` seconds."""
        return await self.wait_for(
            lambda t: (
                t.has_position
                and distance_m(t.lat, t.lon, lat, lon) <= radius_m
                and abs(t.alt_rel - alt_rel) <= radius_m
            ),
            timeout,
        )


class TelemetryTracker(Snapshots):
    """Folds the vehicle's MAVLink messages into Telemetry snapshots."""

    def __init__(self, flavour: Flavour):
        super().__init__()
        self.flavour = flavour
        self.rejected = 0
        self.position_target: Any | None = None  # the last POSITION_TARGET_GLOBAL_INT
        self.position_target_seen = False
        self.texts: deque[StatusText] = deque(maxlen=100)  # the vehicle's recent STATUSTEXTs
        self._text_seq = 0

    def apply(self, msg: Any, stamp: float) -> None:
        """Fold one message of the vehicle into a new snapshot (link handler)."""
        if msg.get_type() == "STATUSTEXT":
            self._text_seq += 1
            text = (
                msg.text.decode(errors="replace") if isinstance(msg.text, bytes) else str(msg.text)
            )
            self.texts.append(
                StatusText(self._text_seq, stamp, int(msg.severity), text.rstrip("\x00").strip())
            )
            self.poke()
            return
        changes = self._changes(msg)
        if changes:
            self.publish(changes, stamp)

    def _changes(self, msg: Any) -> dict[str, Any] | None:
        mtype = msg.get_type()
        changes = self._fields(msg, mtype)
        boot = getattr(msg, "time_boot_ms", None)
        if (
            mtype in ("GLOBAL_POSITION_INT", "ATTITUDE", "SYSTEM_TIME")
            and isinstance(boot, int)
            and boot > 0
        ):
            changes = dict(changes or {}, time_boot_ms=boot)
            if boot < self.current.time_boot_ms - REBOOT_BACKSTEP_MS:
                changes["reboots"] = self.current.reboots + 1
        return changes

    def _fields(self, msg: Any, mtype: str) -> dict[str, Any] | None:
        if mtype == "EKF_STATUS_REPORT":
            return {"ekf_flags": int(msg.flags)}
        if mtype == "HEARTBEAT":
            return {
                "mode": self.flavour.mode_name(msg.custom_mode),
                "armed": bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED),
                "system_status": int(msg.system_status),
            }
        if mtype == "GLOBAL_POSITION_INT":
            lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
            if abs(lat) > 90 or abs(lon) > 180 or (msg.lat == 0 and msg.lon == 0):
                return self._reject()
            return {
                "lat": lat,
                "lon": lon,
                "alt_amsl": msg.alt * 1e-3,
                "alt_rel": msg.relative_alt * 1e-3,
                "vn": msg.vx * 0.01,
                "ve": msg.vy * 0.01,
                "vd": msg.vz * 0.01,
            }
        if mtype == "ATTITUDE":
            if not _finite(msg.roll, msg.pitch, msg.yaw):
                return self._reject()
            return {"roll": float(msg.roll), "pitch": float(msg.pitch), "yaw": float(msg.yaw)}
        if mtype == "SYS_STATUS":
            out: dict[str, Any] = {}
            if msg.onboard_control_sensors_present & MAV_SYS_STATUS_PREARM_CHECK:
                out["prearm_ok"] = bool(
                    msg.onboard_control_sensors_health & MAV_SYS_STATUS_PREARM_CHECK
                )
            if msg.voltage_battery not in (0, 0xFFFF):
                out["battery_v"] = msg.voltage_battery * 1e-3
            if 0 <= msg.battery_remaining <= 100:
                out["battery_pct"] = float(msg.battery_remaining)
            return out
        if mtype == "BATTERY_STATUS":
            out = {}
            cells = [v for v in msg.voltages if v != 0xFFFF]
            if cells:
                out["battery_v"] = sum(cells) * 1e-3
            if 0 <= msg.battery_remaining <= 100:
                out["battery_pct"] = float(msg.battery_remaining)
            return out
        if mtype == "GPS_RAW_INT":
            return {"gps_fix": int(msg.fix_type)}
        if mtype == "HOME_POSITION":
            lat, lon = msg.latitude * 1e-7, msg.longitude * 1e-7
            if abs(lat) > 90 or abs(lon) > 180:
                return self._reject()
            return {"home": (lat, lon, msg.altitude * 1e-3)}
        if mtype == "EXTENDED_SYS_STATE":
            return {"landed_state": int(msg.landed_state)}
        if mtype == "POSITION_TARGET_GLOBAL_INT":
            self.position_target = msg
            self.position_target_seen = True
            return None
        return None

    def _reject(self) -> None:
        self.rejected += 1
        return None
