"""Telemetry messages of a mock vehicle and the streams that send them.

Nothing but HEARTBEAT (1 Hz) is sent until asked for, as ArduPilot does with its SRx_
rates at zero: SET_MESSAGE_INTERVAL sets one message's rate, REQUEST_DATA_STREAM a
legacy group (ArduCopter's grouping), REQUEST_MESSAGE sends one message once.
Rates are in simulated time (like SITL with a speedup). A builder returns None when
ArduPilot has nothing to send (HOME_POSITION before home is set, POSITION_TARGET_GLOBAL_INT
without a navigation target): the stream skips that turn, REQUEST_MESSAGE is still ACCEPTED.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink

if TYPE_CHECKING:
    from sitl_harness.autopilot.vehicle import MockVehicle

M = mavlink
Builder = Callable[["MockVehicle"], "mavlink.MAVLink_message | None"]

FLIGHT_SW_VERSION = (4 << 24) | (7 << 16) | (0 << 8) | M.FIRMWARE_VERSION_TYPE_OFFICIAL  # "4.7.0"
CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
)
SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
)
UINT16_MAX = 65535
CELLS = 3
# POSITION_TARGET_GLOBAL_INT as ArduCopter sends it (GCS_MAVLINK_Copter::send_position_target_global_int):
# only the position is valid; its upper 4 bits are set too, 0xFDF8 in all
TARGET_TYPE_MASK = (
    M.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | M.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | M.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | M.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | M.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    | 0xF000
)
# EKF_STATUS_REPORT flags of a converged EKF3 with GPS (831), and without a horizontal position
EKF_GOOD = (
    M.EKF_ATTITUDE
    | M.EKF_VELOCITY_HORIZ
    | M.EKF_VELOCITY_VERT
    | M.EKF_POS_HORIZ_REL
    | M.EKF_POS_HORIZ_ABS
    | M.EKF_POS_VERT_ABS
    | M.EKF_PRED_POS_HORIZ_REL
    | M.EKF_PRED_POS_HORIZ_ABS
)
EKF_NO_GPS = M.EKF_ATTITUDE | M.EKF_VELOCITY_VERT | M.EKF_POS_VERT_ABS | M.EKF_CONST_POS_MODE


def _e7(deg: float) -> int:
    return int(round(deg * 1e7))


def heartbeat(v: MockVehicle) -> mavlink.MAVLink_message:
    return v.mav.heartbeat_encode(
        M.MAV_TYPE_QUADROTOR,
        M.MAV_AUTOPILOT_ARDUPILOTMEGA,
        v.base_mode(),
        v.mode,
        v.system_status(),
        3,
    )


def sys_status(v: MockVehicle) -> mavlink.MAVLink_message:
    """Sensors present, enabled and healthy; MAV_SYS_STATUS_PREARM_CHECK healthy when armable."""
    present = SENSORS | M.MAV_SYS_STATUS_PREARM_CHECK
    health = present & ~(0 if v.gps_fix >= 3 else M.MAV_SYS_STATUS_SENSOR_GPS)
    if v.battery_low:
        health &= ~M.MAV_SYS_STATUS_SENSOR_BATTERY
    if not v.armable():
        health &= ~M.MAV_SYS_STATUS_PREARM_CHECK
    b = v.battery
    return v.mav.sys_status_encode(
        present,
        present,
        health,
        150,
        int(b.voltage * 1000),
        int(b.current * 100),
        int(round(b.remaining * 100)),
        0,
        0,
        0,
        0,
        0,
        0,
    )


def system_time(v: MockVehicle) -> mavlink.MAVLink_message:
    return v.mav.system_time_encode(int(time.time() * 1e6), v.time_boot_ms())


def global_position_int(v: MockVehicle) -> mavlink.MAVLink_message:
    lat, lon = v.latlon()
    p = v.pm
    hdg = int(round(math.degrees(p.yaw) * 100)) % 36000
    return v.mav.global_position_int_encode(
        v.time_boot_ms(),
        _e7(lat),
        _e7(lon),
        int(round(v.alt_amsl() * 1000)),
        int(round(v.alt_rel() * 1000)),
        int(round(p.vn * 100)),
        int(round(p.ve * 100)),
        int(round(p.vd * 100)),
        hdg,
    )


def local_position_ned(v: MockVehicle) -> mavlink.MAVLink_message:
    p = v.pm
    return v.mav.local_position_ned_encode(v.time_boot_ms(), p.n, p.e, p.d, p.vn, p.ve, p.vd)


def gps_raw_int(v: MockVehicle) -> mavlink.MAVLink_message:
    lat, lon = v.latlon()
    p = v.pm
    fix = v.gps_fix
    cog = int(round(math.degrees(math.atan2(p.ve, p.vn)) * 100)) % 36000
    return v.mav.gps_raw_int_encode(
        v.time_boot_ms() * 1000,
        fix,
        _e7(lat) if fix else 0,
        _e7(lon) if fix else 0,
        int(round(v.alt_amsl() * 1000)) if fix else 0,
        70 if fix else UINT16_MAX,
        120 if fix else UINT16_MAX,
        int(round(math.hypot(p.vn, p.ve) * 100)),
        cog,
        12 if fix else 0,
    )


def attitude(v: MockVehicle) -> mavlink.MAVLink_message:
    p = v.pm
    return v.mav.attitude_encode(v.time_boot_ms(), p.roll, p.pitch, p.yaw, 0.0, 0.0, p.yaw_rate)


def vfr_hud(v: MockVehicle) -> mavlink.MAVLink_message:
    p = v.pm
    gs = math.hypot(p.vn, p.ve)
    hdg = int(round(math.degrees(p.yaw))) % 360
    throttle = 0 if not v.armed else (15 if v.landed else 50)
    return v.mav.vfr_hud_encode(gs, gs, hdg, throttle, v.alt_amsl(), -p.vd)


def mission_current(v: MockVehicle) -> mavlink.MAVLink_message:
    return v.mission.mission_current()


def position_target_global_int(v: MockVehicle) -> mavlink.MAVLink_message | None:
    """The navigation target, as ArduCopter: frame MAV_FRAME_GLOBAL (AMSL altitude), type_mask
    0xFDF8; nothing while the mode has none (see MockVehicle.wp_target)."""
    tgt = v.wp_target()
    if tgt is None:
        return None
    lat, lon = v.frame.to_latlon(tgt[0], tgt[1])
    return v.mav.position_target_global_int_encode(
        v.time_boot_ms(),
        M.MAV_FRAME_GLOBAL,
        TARGET_TYPE_MASK,
        _e7(lat),
        _e7(lon),
        v.frame.alt0 - tgt[2],
        0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
    )


def battery_status(v: MockVehicle) -> mavlink.MAVLink_message:
    b = v.battery
    cell = int(b.voltage * 1000 / CELLS)
    voltages = [cell] * CELLS + [UINT16_MAX] * (10 - CELLS)
    return v.mav.battery_status_encode(
        0,
        M.MAV_BATTERY_FUNCTION_ALL,
        M.MAV_BATTERY_TYPE_LIPO,
        32767,
        voltages,
        int(b.current * 100),
        int(b.consumed_mah),
        int(b.consumed_mah * b.nominal_v * 3.6 / 100),
        int(round(b.remaining * 100)),
        0,
        M.MAV_BATTERY_CHARGE_STATE_LOW if v.battery_low else M.MAV_BATTERY_CHARGE_STATE_OK,
    )


def home_position(v: MockVehicle) -> mavlink.MAVLink_message | None:
    if not v.home_set:
        return None  # ArduPilot has no home to send yet
    lat, lon, alt = v.home
    hn, he = v.home_ne()
    return v.mav.home_position_encode(
        _e7(lat),
        _e7(lon),
        int(round(alt * 1000)),
        hn,
        he,
        0.0,
        [1.0, 0.0, 0.0, 0.0],
        0.0,
        0.0,
        0.0,
        int(time.time() * 1e6),
    )


def extended_sys_state(v: MockVehicle) -> mavlink.MAVLink_message:
    return v.mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, v.landed_state())


def ekf_status_report(v: MockVehicle) -> mavlink.MAVLink_message:
    """EKF_STATUS_REPORT (ardupilotmega, id 193): the horizontal position flags only once the
    estimate has converged and GPS is there; EKF_CONST_POS_MODE before."""
    if v.position_ok():
        flags, var = EKF_GOOD, 0.02
    elif v.ekf_converged():
        flags, var = EKF_NO_GPS, 1.0  # GPS lost: attitude and height only
    else:
        flags, var = M.EKF_CONST_POS_MODE, 1.0
    return v.mav.ekf_status_report_encode(flags, var, var, 0.02, 0.02, 0.0, 0.0)


def autopilot_version(v: MockVehicle) -> mavlink.MAVLink_message:
    return v.mav.autopilot_version_encode(
        CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5740, v.sysid
    )


BUILDERS: dict[int, Builder] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: heartbeat,
    M.MAVLINK_MSG_ID_SYS_STATUS: sys_status,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: system_time,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: gps_raw_int,
    M.MAVLINK_MSG_ID_ATTITUDE: attitude,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: local_position_ned,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: global_position_int,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: mission_current,
    M.MAVLINK_MSG_ID_VFR_HUD: vfr_hud,
    M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: position_target_global_int,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: battery_status,
    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: autopilot_version,
    M.MAVLINK_MSG_ID_HOME_POSITION: home_position,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: extended_sys_state,
    M.MAVLINK_MSG_ID_EKF_STATUS_REPORT: ekf_status_report,
}

# REQUEST_DATA_STREAM groups, as ArduCopter assigns its messages to them.
STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    M.MAV_DATA_STREAM_RAW_SENSORS: (),
    M.MAV_DATA_STREAM_EXTENDED_STATUS: (
        M.MAVLINK_MSG_ID_SYS_STATUS,
        M.MAVLINK_MSG_ID_MISSION_CURRENT,
        M.MAVLINK_MSG_ID_GPS_RAW_INT,
        M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT,
    ),
    M.MAV_DATA_STREAM_RC_CHANNELS: (),
    M.MAV_DATA_STREAM_RAW_CONTROLLER: (),
    M.MAV_DATA_STREAM_POSITION: (
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    ),
    M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE,),
    M.MAV_DATA_STREAM_EXTRA2: (M.MAVLINK_MSG_ID_VFR_HUD,),
    M.MAV_DATA_STREAM_EXTRA3: (
        M.MAVLINK_MSG_ID_SYSTEM_TIME,
        M.MAVLINK_MSG_ID_BATTERY_STATUS,
        M.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
    ),
}  # EXTENDED_SYS_STATE and HOME_POSITION are in no group: SET_MESSAGE_INTERVAL / REQUEST_MESSAGE only
STREAM_GROUPS[M.MAV_DATA_STREAM_ALL] = tuple(m for g in STREAM_GROUPS.values() for m in g)
DEFAULT_INTERVAL_S = {M.MAVLINK_MSG_ID_HEARTBEAT: 1.0}
DEFAULT_RATE_HZ = 4.0  # what "interval 0 = default rate" means for other messages
MAX_RATE_HZ = 400.0


class Streams:
    """Per-vehicle message intervals (simulated seconds) and their schedule."""

    def __init__(self) -> None:
        self.intervals: dict[int, float] = dict(DEFAULT_INTERVAL_S)
        self._due: dict[int, float] = {}

    def set_interval(self, msg_id: int, interval_s: float | None) -> None:
        """`interval_s` None or <= 0 stops the stream."""
        if interval_s is None or interval_s <= 0:
            self.intervals.pop(msg_id, None)
            self._due.pop(msg_id, None)
        else:
            self.intervals[msg_id] = max(interval_s, 1.0 / MAX_RATE_HZ)

    def interval_us(self, msg_id: int) -> int:
        """MESSAGE_INTERVAL encoding: -1 when not streamed."""
        s = self.intervals.get(msg_id)
        return -1 if s is None else int(round(s * 1e6))

    def due(self, now: float) -> list[int]:
        """Message ids to send now (at most once each per call)."""
        out = []
        for msg_id, interval in self.intervals.items():
            t = self._due.get(msg_id)
            if t is None or now >= t:
                out.append(msg_id)
                nxt = (t if t is not None else now) + interval
                self._due[msg_id] = nxt if nxt > now else now + interval
        return out
