"""COMMAND_LONG / COMMAND_INT handling of a mock vehicle (a mixin of MockVehicle).

Every command is answered with COMMAND_ACK to its sender: ACCEPTED, FAILED / DENIED with
ArduCopter's reasons, or UNSUPPORTED for a command the mock does not know. COMMAND_LONG
locations are read as ArduPilot converts them to COMMAND_INT: latitude/longitude in
degrees in params 5/6 and param7 an altitude relative to home (DO_SET_HOME: AMSL).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_harness.autopilot import telemetry
from sitl_harness.autopilot.link import Peer
from sitl_harness.autopilot.modes import AUTO, GUIDED, LAND, RTL

M = mavlink
log = logging.getLogger("sitl_harness.autopilot")

FORCE_ARM = 2989.0  # COMPONENT_ARM_DISARM param2 that skips the arming checks (ArduPilot's value)
FORCE_DISARM = 21196.0  # ... and that disarms even in the air
MIN_REL_ALT_M = -10.0  # targets outside these are rejected as absurd
MAX_REL_ALT_M = 5000.0
MAX_RANGE_M = 100_000.0  # targets this far from home are rejected (the flat-earth frame is local)


@dataclass
class Cmd:
    """A COMMAND_LONG or COMMAND_INT, normalised (lat/lon in degrees, frame for z)."""

    command: int
    p1: float
    p2: float
    p3: float
    p4: float
    lat: float
    lon: float
    z: float
    frame: int
    peer: Peer  # who sent it (stream commands act on that peer's rates)

    @classmethod
    def from_msg(cls, msg: mavlink.MAVLink_message, peer: Peer) -> Cmd:
        if msg.get_type() == "COMMAND_INT":
            return cls(
                msg.command,
                msg.param1,
                msg.param2,
                msg.param3,
                msg.param4,
                msg.x * 1e-7,
                msg.y * 1e-7,
                msg.z,
                msg.frame,
                peer,
            )
        # COMMAND_LONG: params 5-7 are lat, lon (degrees) and an altitude relative to home
        return cls(
            msg.command,
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
            M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            peer,
        )


def finite(*xs: float) -> bool:
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in xs)


class CommandHandlers:
    """The command table of MockVehicle; the handlers use its state and actions."""

    def _command(self, msg: mavlink.MAVLink_message, peer: Peer) -> None:
        cmd = Cmd.from_msg(msg, peer)
        handler = self._COMMANDS.get(cmd.command)
        if handler is None:
            log.debug("unsupported command", extra={"sysid": self.sysid, "command": cmd.command})
            self.counters.unsupported_commands += 1
            self._ack(cmd.command, M.MAV_RESULT_UNSUPPORTED, msg, peer)
            return
        result, after = handler(self, cmd)
        self._ack(cmd.command, result, msg, peer)
        if after is not None:  # a message that follows the ACK (REQUEST_MESSAGE and friends)
            self._send(after, peer)

    def _cmd_arm(self, cmd: Cmd) -> tuple[int, None]:
        if cmd.p1 == 1.0:  # refusals are explained by arm() in "Arm: ..." STATUSTEXTs
            ok, _ = self.arm(force=cmd.p2 == FORCE_ARM)
            return (M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_FAILED), None
        if cmd.p1 == 0.0:
            ok = self.disarm_command(force=cmd.p2 == FORCE_DISARM)
            return (M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_FAILED), None
        self.counters.invalid_values += 1
        return M.MAV_RESULT_UNSUPPORTED, None  # as ArduPilot answers a param1 other than 0 or 1

    def _cmd_set_mode(self, cmd: Cmd) -> tuple[int, None]:
        if not finite(cmd.p1, cmd.p2):
            self.counters.invalid_values += 1
            return M.MAV_RESULT_DENIED, None
        return self.set_mode_result(int(cmd.p1), int(cmd.p2)), None

    def set_mode_result(self, base_mode: int, custom_mode: int) -> int:
        """DO_SET_MODE and SET_MODE as ArduPilot's _set_mode_common answers them."""
        if not base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_DENIED  # only custom modes are supported
        return M.MAV_RESULT_ACCEPTED if self.set_mode(custom_mode) else M.MAV_RESULT_FAILED

    def _cmd_takeoff(self, cmd: Cmd) -> tuple[int, None]:
        if cmd.frame not in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            return M.MAV_RESULT_DENIED, None  # ArduCopter takes a takeoff altitude above home only
        alt = cmd.z
        if not finite(alt) or not 0.0 < alt <= MAX_REL_ALT_M:
            self.counters.invalid_values += 1
            return M.MAV_RESULT_FAILED, None
        if self.mode != GUIDED or not self.armed or not self.landed:
            return M.MAV_RESULT_FAILED, None
        self.takeoff(alt)
        return M.MAV_RESULT_ACCEPTED, None

    def _cmd_rtl(self, cmd: Cmd) -> tuple[int, None]:
        return (M.MAV_RESULT_ACCEPTED if self.set_mode(RTL) else M.MAV_RESULT_FAILED), None

    def _cmd_land(self, cmd: Cmd) -> tuple[int, None]:
        return (M.MAV_RESULT_ACCEPTED if self.set_mode(LAND) else M.MAV_RESULT_FAILED), None

    def _cmd_reposition(self, cmd: Cmd) -> tuple[int, None]:
        """ArduCopter's order: mode rule (DENIED), location sanity (DENIED), GUIDED, target.
        param1 (ground speed) is ignored, as ArduCopter ignores it: use DO_CHANGE_SPEED."""
        change_mode = finite(cmd.p2) and int(cmd.p2) & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if self.mode != GUIDED and not change_mode:
            return M.MAV_RESULT_DENIED, None
        alt_frame, z = cmd.frame, cmd.z
        if not finite(z):  # NaN altitude: keep the current one
            alt_frame, z = M.MAV_FRAME_GLOBAL_RELATIVE_ALT, self.alt_rel()
        target = self.target_from_global(cmd.lat, cmd.lon, z, alt_frame)
        if target is None:
            self.counters.invalid_values += 1
            return M.MAV_RESULT_DENIED, None
        if self.mode != GUIDED and not self.set_mode(GUIDED):
            return M.MAV_RESULT_FAILED, None
        # accepted on the ground too, as ArduPilot does; it is flown once airborne (a takeoff replaces it)
        self.guided_position(target)
        return M.MAV_RESULT_ACCEPTED, None

    def _cmd_change_speed(self, cmd: Cmd) -> tuple[int, None]:
        result = self.change_speed(cmd.p1, cmd.p2)
        if result == M.MAV_RESULT_DENIED:
            self.counters.invalid_values += 1
        return result, None

    def _cmd_set_message_interval(self, cmd: Cmd) -> tuple[int, None]:
        if not finite(cmd.p1, cmd.p2):
            self.counters.invalid_values += 1
            return M.MAV_RESULT_DENIED, None
        msg_id, us = int(cmd.p1), cmd.p2
        if (
            msg_id not in telemetry.BUILDERS
        ):  # ArduPilot's words and result for a message it cannot stream
            self.text(M.MAV_SEVERITY_INFO, f"No ap_message for mavlink id ({msg_id})")
            return M.MAV_RESULT_DENIED, None
        if us < 0:
            cmd.peer.streams.set_interval(msg_id, None)
        elif us == 0:
            cmd.peer.streams.set_interval(
                msg_id, telemetry.DEFAULT_INTERVAL_S.get(msg_id, 1.0 / telemetry.DEFAULT_RATE_HZ)
            )
        else:
            cmd.peer.streams.set_interval(msg_id, us * 1e-6)
        return M.MAV_RESULT_ACCEPTED, None

    def _cmd_get_message_interval(self, cmd: Cmd) -> tuple[int, mavlink.MAVLink_message | None]:
        if not finite(cmd.p1) or int(cmd.p1) not in telemetry.BUILDERS:
            return M.MAV_RESULT_FAILED, None
        msg_id = int(cmd.p1)
        return M.MAV_RESULT_ACCEPTED, self.mav.message_interval_encode(
            msg_id, cmd.peer.streams.interval_us(msg_id)
        )

    def _cmd_request_message(self, cmd: Cmd) -> tuple[int, mavlink.MAVLink_message | None]:
        if not finite(cmd.p1) or int(cmd.p1) not in telemetry.BUILDERS:
            return M.MAV_RESULT_FAILED, None
        # None (no home yet, no target): ArduPilot accepts, and has nothing to send
        return M.MAV_RESULT_ACCEPTED, telemetry.BUILDERS[int(cmd.p1)](self)

    def _cmd_capabilities(self, cmd: Cmd) -> tuple[int, mavlink.MAVLink_message | None]:
        return M.MAV_RESULT_ACCEPTED, telemetry.autopilot_version(self)

    def _cmd_set_current(self, cmd: Cmd) -> tuple[int, None]:
        ok = finite(cmd.p1) and self.mission.set_current(int(cmd.p1))
        return (M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_FAILED), None

    def _cmd_mission_start(self, cmd: Cmd) -> tuple[int, None]:
        if not self.armed or not self.set_mode(AUTO):
            return M.MAV_RESULT_FAILED, None
        if finite(cmd.p1) and cmd.p1 >= 1:
            self.mission.set_current(int(cmd.p1))
        return M.MAV_RESULT_ACCEPTED, None

    def _cmd_set_home(self, cmd: Cmd) -> tuple[int, None]:
        """Home here (param1 = 1) or at lat/lon/AMSL alt, locked (arming then keeps it);
        HOME_POSITION follows the ACK, to every peer."""
        if cmd.p1 == 1.0:
            if self.gps_fix < M.GPS_FIX_TYPE_3D_FIX:
                return M.MAV_RESULT_FAILED, None  # no position to take
            self._set_home(*self.latlon(), self.alt_amsl(), lock=True)
        else:
            if not (
                finite(cmd.lat, cmd.lon, cmd.z)
                and -90 <= cmd.lat <= 90
                and -180 <= cmd.lon <= 180
                and abs(cmd.z) <= 20000
                and math.hypot(*self.frame.to_ne(cmd.lat, cmd.lon)) <= MAX_RANGE_M
            ):
                self.counters.invalid_values += 1
                return M.MAV_RESULT_FAILED, None
            self._set_home(cmd.lat, cmd.lon, cmd.z, lock=True)  # DO_SET_HOME's altitude is AMSL
        return M.MAV_RESULT_ACCEPTED, None

    _COMMANDS: dict[
        int, Callable[[CommandHandlers, Cmd], tuple[int, mavlink.MAVLink_message | None]]
    ] = {
        M.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm,
        M.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        M.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        M.MAV_CMD_NAV_RETURN_TO_LAUNCH: _cmd_rtl,
        M.MAV_CMD_NAV_LAND: _cmd_land,
        M.MAV_CMD_DO_REPOSITION: _cmd_reposition,
        M.MAV_CMD_DO_CHANGE_SPEED: _cmd_change_speed,
        M.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
        M.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
        M.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_capabilities,
        M.MAV_CMD_DO_SET_MISSION_CURRENT: _cmd_set_current,
        M.MAV_CMD_MISSION_START: _cmd_mission_start,
        M.MAV_CMD_DO_SET_HOME: _cmd_set_home,
    }
