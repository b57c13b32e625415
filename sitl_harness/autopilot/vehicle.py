"""One ArduCopter-like mock vehicle: modes, commands, failsafes and flight logic.

What it does follows ArduCopter's behaviour (4.7, read from its source where the issue
asks for it): boots disarmed in STABILIZE, ready at once or after a warm-up (Warmup:
GPS fix, home, position estimate); arming runs the pre-arm checks in ArduPilot's order
and words ("Arm: ..." on a refused arm command, "PreArm: ..." every 30 s while they
fail) and resets home to where it arms; NAV_TAKEOFF needs GUIDED and armed; position
targets are obeyed in GUIDED only; RTL climbs to RTL_ALT, returns, lands and disarms;
AUTO flies the uploaded mission; a low battery takes BATT_FS_LOW_ACT; losing GPS while
flying in a position mode lands (EKF failsafe); the GCS failsafe watches SYSID_MYGCS's
heartbeats. Every mode change sends a HEARTBEAT at once. Every COMMAND_LONG /
COMMAND_INT gets a COMMAND_ACK (UNSUPPORTED for unknown ones). The vehicle can be
rebooted (faults.reboot). All times are simulated seconds.
"""

from __future__ import annotations

import logging
import math
import random
import threading
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_harness.autopilot import telemetry
from sitl_harness.autopilot.battery import Battery
from sitl_harness.autopilot.commands import (
    MAX_RANGE_M,
    MAX_REL_ALT_M,
    MIN_REL_ALT_M,
    CommandHandlers,
    finite,
)
from sitl_harness.autopilot.faults import Faults
from sitl_harness.autopilot.kinematics import GRAVITY, Limits, LocalFrame, PointMass
from sitl_harness.autopilot.link import Counters, Link, Peer
from sitl_harness.autopilot.mission import GLOBAL_FRAMES, MissionItem, MissionProtocol
from sitl_harness.autopilot.modes import (
    ARMABLE_MODES,
    AUTO,
    BRAKE,
    FLOWN_MODES,
    GUIDED,
    GUIDED_FLAG_MODES,
    LAND,
    MODE_NAMES,
    POSITION_MODES,
    RTL,
    STABILIZE,
)
from sitl_harness.autopilot.params import Params
from sitl_harness.autopilot.warmup import Warmup

M = mavlink
log = logging.getLogger("sitl_harness.autopilot")

EKF_FAILSAFE_S = 1.0  # GPS lost this long while flying in a position mode -> LAND
GUIDED_VELOCITY_TIMEOUT_S = 3.0
LAND_SLOW_BELOW_M = 10.0
SUBSTEP_S = 0.05
REACHED_ALT_M = 0.1
PREARM_DISPLAY_S = (
    30.0  # ArduPilot's PREARM_DISPLAY_PERIOD: failing pre-arm checks are shown this often
)
PREARM_REPORT_SOON_S = 4.0  # ... and at most this long after they start failing


@dataclass(frozen=True)
class VehicleState:
    """A snapshot of the simulated truth (not what MAVLink reports through faults)."""

    sysid: int
    lat: float
    lon: float
    alt_rel: float
    alt_amsl: float
    vn: float
    ve: float
    vd: float
    roll: float
    pitch: float
    yaw: float
    mode: str
    armed: bool
    landed: bool
    battery_pct: float
    battery_v: float
    gps_fix: int
    mission_current: int
    sim_time: float  # simulated seconds since the swarm started
    home_set: bool = True
    armable: bool = (
        True  # every pre-arm check passes (SYS_STATUS MAV_SYS_STATUS_PREARM_CHECK healthy)
    )
    rebooting: bool = False  # powered off by faults.reboot, silent
    boots: int = 1  # how often the autopilot has booted (1 + reboots)
    time_boot_s: float = 0.0  # simulated seconds since the last boot (time_boot_ms / 1000)


class MockVehicle(CommandHandlers):
    """A simulated ArduCopter with its own system id and MAVLink endpoint."""

    def __init__(
        self,
        sysid: int,
        home: tuple[float, float, float],
        clock: Callable[[], float],
        lock: threading.RLock,
        host: str = "127.0.0.1",
        udp_port: int = 0,
        tcp_port: int = 0,
        signing_key: bytes | None = None,
        params: dict[str, float] | None = None,
        seed: int = 0,
        gps_lock_s: float = 0.0,
        warmup: Warmup | bool | None = None,
    ) -> None:
        lat, lon, alt = home
        if not (finite(lat, lon, alt) and -90 <= lat <= 90 and -180 <= lon <= 180):
            raise ValueError(f"bad home position {home!r}")
        self.sysid = sysid
        self.home: tuple[float, float, float] = (float(lat), float(lon), float(alt))
        self.frame = LocalFrame(*self.home)  # the ground is flat at the first home's altitude
        self._clock = clock
        self._lock = lock
        self.now = clock()
        self.warmup = Warmup.of(warmup, gps_lock_s)
        self.params = Params({"SYSID_THISMAV": sysid, **(params or {})})
        self.counters = Counters()
        self.faults = Faults(clock, lock, self)
        self.link = Link(
            sysid,
            self.faults,
            self.counters,
            host,
            udp_port,
            tcp_port,
            signing_key,
            random.Random(seed * 1000 + sysid),
        )
        self.mav = self.link.mav
        self.mission = MissionProtocol(
            sysid, self._send, lambda: self.home, self.counters, self._mission_changed
        )
        self.battery = Battery(capacity_mah=self.params["BATT_CAPACITY"])
        self.pm = PointMass()
        self.boots = 0
        self.powered = True  # False while faults.reboot has it off
        self._boot()

    def _boot(self) -> None:
        """Start the autopilot: disarmed on the ground in STABILIZE, home unset until the
        warm-up sets it, every failsafe and override cleared (ArduPilot keeps only its
        parameters and the stored mission)."""
        self.boots += 1
        self.powered = True
        self.boot = self.now
        self.home_set = False
        self.home_locked = False  # DO_SET_HOME locks home: arming then keeps it
        self.armed = False
        self.landed = True
        self.mode = STABILIZE
        self._hold: tuple[float, float, float] = (self.pm.n, self.pm.e, self.pm.d)
        self._guided_target: tuple[float, float, float] | None = None
        self._guided_vel: tuple[float, float, float] | None = None
        self._guided_vel_until = 0.0
        self._takeoff_alt: float | None = None
        self._rtl_stage: str | None = None
        self._rtl_alt = 0.0
        self._rtl_loiter_until = 0.0
        self._land_ne: tuple[float, float] = (0.0, 0.0)
        self._auto_gen = -1  # mission.generation of the item being flown
        self._auto_done = False
        self._auto_reached = False
        self._auto_hold_until = math.inf
        self._speed_xy: float | None = None  # DO_CHANGE_SPEED overrides, m/s
        self._speed_up: float | None = None
        self._speed_down: float | None = None
        self._landed_since = self.now
        self._low_volt_since: float | None = None
        self._batt_fs_taken = False
        self._gps_lost_since: float | None = None
        self._ekf_failsafe = False
        self._gcs_seen: float | None = (
            None  # last HEARTBEAT from SYSID_MYGCS (None: none since boot)
        )
        self._gcs_failsafe = False
        self._announce: set[int] = set()  # messages to send to every peer at the next flush
        self._prearm_next = self.now  # the pre-arm checks run at 1 Hz ...
        self._prearm_shown = self.now  # ... and are shown every PREARM_DISPLAY_S from boot
        self._prearm_passed = False
        self._prearm_soon = False
        self._warmup_update()

    # ------------------------------------------------------------------ derived state
    @property
    def udp_port(self) -> int:
        return self.link.udp_port

    @property
    def tcp_port(self) -> int:
        return self.link.tcp_port

    @property
    def mode_name(self) -> str:
        return MODE_NAMES.get(self.mode, str(self.mode))

    @property
    def gps_fix(self) -> int:
        if self.since_boot() < self.warmup.fix_s or self.faults.gps_lost(self.now):
            return M.GPS_FIX_TYPE_NO_FIX
        return M.GPS_FIX_TYPE_3D_FIX

    def since_boot(self) -> float:
        return self.now - self.boot

    def ekf_converged(self) -> bool:
        """The EKF has its origin (home) and its warm-up is over."""
        return self.home_set and self.since_boot() >= self.warmup.ready_s

    def position_ok(self) -> bool:
        """ArduCopter's position_ok(): a horizontal position estimate to navigate with."""
        return self.ekf_converged() and self.gps_fix >= M.GPS_FIX_TYPE_3D_FIX

    def prearm_failures(self, force: bool = False) -> list[str]:
        """The failing pre-arm checks, in ArduCopter's order and words (without the
        "PreArm: " / "Arm: " prefix). `force` (ArduPilot's arming magic) leaves only the
        mandatory ones: home and, in a mode that needs it, the position estimate."""
        needs_position = self.mode in POSITION_MODES  # ArduCopter's Mode::requires_GPS()
        fails = []
        if not force and self._gcs_failsafe:
            fails.append("GCS failsafe on")
        if not force and self.since_boot() < self.warmup.gyros_s:
            fails.append("Gyros inconsistent")
        if not force and needs_position and self.gps_fix < M.GPS_FIX_TYPE_3D_FIX:
            fails.append("GPS 1: Bad fix")  # the GPS checks stop at their first failure
        elif not self.home_set:
            fails.append("AHRS: waiting for home")
        elif needs_position and not self.position_ok():
            fails.append("Need Position Estimate")
        if not force and self.battery_low:
            fails.append("Battery 1 low voltage failsafe")
        return fails

    def armable(self) -> bool:
        """The pre-arm checks pass (they are not run, and count as passed, while armed)."""
        return self.armed or not self.prearm_failures()

    @property
    def battery_low(self) -> bool:
        return self.battery.voltage < self.params["BATT_LOW_VOLT"] or self._batt_fs_taken

    def time_boot_ms(self) -> int:
        return int(self.since_boot() * 1000) & 0xFFFFFFFF

    def latlon(self) -> tuple[float, float]:
        return self.frame.to_latlon(self.pm.n, self.pm.e)

    def alt_amsl(self) -> float:
        return self.frame.alt0 - self.pm.d

    def alt_rel(self) -> float:
        return self.alt_amsl() - self.home[2]

    def home_ne(self) -> tuple[float, float]:
        return self.frame.to_ne(self.home[0], self.home[1])

    def _d_of(self, alt_rel: float) -> float:
        """NED down coordinate of an altitude relative to home."""
        return self.frame.alt0 - (self.home[2] + alt_rel)

    def base_mode(self) -> int:
        bm = (
            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | M.MAV_MODE_FLAG_STABILIZE_ENABLED
            | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        )
        if self.mode in GUIDED_FLAG_MODES:
            bm |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            bm |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return bm

    def system_status(self) -> int:
        """As ArduCopter: STANDBY on the ground, ACTIVE in the air, CRITICAL in a failsafe."""
        if self._batt_fs_taken or self._ekf_failsafe or self._gcs_failsafe:
            return M.MAV_STATE_CRITICAL
        return M.MAV_STATE_STANDBY if self.landed else M.MAV_STATE_ACTIVE

    def landed_state(self) -> int:
        if self.landed:
            return M.MAV_LANDED_STATE_ON_GROUND
        if self._takeoff_alt is not None:
            return M.MAV_LANDED_STATE_TAKEOFF
        if self._descending_to_land():
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    def wp_target(self) -> tuple[float, float, float] | None:
        """The navigation target (NED) as ArduCopter's Mode::get_wp() reports it: GUIDED
        with a position target, an AUTO waypoint, RTL before its final descent; None in
        every other case (takeoff, velocity control, LAND, LOITER, hold...)."""
        if self.mode == GUIDED:
            return self._guided_target
        item = (
            self._auto_item()
            if self.mode == AUTO and self._auto_gen == self.mission.generation
            else None
        )
        if self.mode == RTL or (
            item is not None and item.command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH
        ):
            return self._rtl_goal(0.0) if self._rtl_stage in ("climb", "return", "loiter") else None
        if item is not None and item.command == M.MAV_CMD_NAV_WAYPOINT:
            return self._hold
        return None

    def state(self) -> VehicleState:
        """Snapshot of the simulated truth (thread-safe)."""
        with self._lock:
            lat, lon = self.latlon()
            p = self.pm
            return VehicleState(
                self.sysid,
                lat,
                lon,
                self.alt_rel(),
                self.alt_amsl(),
                p.vn,
                p.ve,
                p.vd,
                p.roll,
                p.pitch,
                p.yaw,
                self.mode_name,
                self.armed,
                self.landed,
                self.battery.remaining * 100.0,
                self.battery.voltage,
                self.gps_fix,
                self.mission.current,
                self.now,
                self.home_set,
                self.armable(),
                not self.powered,
                self.boots,
                self.since_boot(),
            )

    # ------------------------------------------------------------------ output
    def _send(self, msg: mavlink.MAVLink_message, to: Peer | None = None) -> None:
        self.link.send(msg, self.now, to)

    def text(self, severity: int, text: str) -> None:
        """STATUSTEXT to every peer (and the log)."""
        log.info("statustext", extra={"sysid": self.sysid, "text": text})
        self._send(self.mav.statustext_encode(severity, text.encode()[:50]))

    def _ack(self, cmd: int, result: int, msg: mavlink.MAVLink_message, peer: Peer) -> None:
        if result in (M.MAV_RESULT_DENIED, M.MAV_RESULT_FAILED):
            self.counters.denied_commands += 1
        self._send(
            self.mav.command_ack_encode(
                cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            ),
            peer,
        )

    # ------------------------------------------------------------------ input
    def process_input(self) -> None:
        """Handle every received message whose injected latency has elapsed."""
        if not self.powered:
            return
        for msg, peer in self.link.received(self.now):
            try:
                self.handle(msg, peer)
            except Exception:  # a message that trips a bug must not stop the swarm
                self.counters.bad_other += 1
                log.exception(
                    "message handler failed", extra={"sysid": self.sysid, "type": msg.get_type()}
                )
        self._flush_announcements()

    def announce(self, msg_id: int) -> None:
        """Send message `msg_id` to every peer soon (after the replies being sent now), as
        ArduPilot's gcs().send_message(MSG_...) queues it for every channel."""
        self._announce.add(msg_id)

    def _flush_announcements(self) -> None:
        while self._announce:
            msg = telemetry.BUILDERS[self._announce.pop()](self)
            if msg is not None:
                self._send(msg)

    def handle(self, msg: mavlink.MAVLink_message, peer: Peer) -> None:
        """Dispatch one valid, addressed-or-broadcast MAVLink message."""
        c = self.counters
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == M.MAV_COMP_ID_AUTOPILOT1:
            c.spoofed_source += 1
            return
        if msg.get_srcSystem() == self.params["SYSID_MYGCS"] and msg.get_type() == "HEARTBEAT":
            self._gcs_seen = self.now  # ArduPilot's GCS failsafe counts its GCS's heartbeats only
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts not in (0, self.sysid) or tc not in (0, M.MAV_COMP_ID_AUTOPILOT1):
            c.wrong_target += 1
            return
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            c.commands += 1
            self._command(msg, peer)
        elif kind == "SET_POSITION_TARGET_GLOBAL_INT":
            self._set_position_target(msg)
        elif kind == "SET_MODE":
            # acknowledged with the message id in the command field, as ArduPilot does
            self._ack(
                M.MAVLINK_MSG_ID_SET_MODE,
                self.set_mode_result(msg.base_mode, msg.custom_mode),
                msg,
                peer,
            )
        elif kind == "REQUEST_DATA_STREAM":
            self._request_data_stream(msg, peer)
        elif kind.startswith("PARAM_"):
            self._param(msg, peer)
        elif kind.startswith("MISSION_"):
            self.mission.handle(msg, peer)
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:
                self._send(self.mav.timesync_encode(int(self.since_boot() * 1e9), msg.ts1), peer)

    def _request_data_stream(self, msg: mavlink.MAVLink_message, peer: Peer) -> None:
        group = telemetry.STREAM_GROUPS.get(msg.req_stream_id)
        if group is None:
            self.counters.invalid_values += 1
            return
        rate = msg.req_message_rate if msg.start_stop else 0
        for msg_id in group:
            peer.streams.set_interval(msg_id, 1.0 / rate if rate > 0 else None)

    def _param(self, msg: mavlink.MAVLink_message, peer: Peer) -> None:
        kind = msg.get_type()
        p = self.params
        if kind == "PARAM_REQUEST_LIST":
            for name in p.names():
                self._send(self._param_value(name), peer)
        elif kind == "PARAM_REQUEST_READ":
            names = p.names()
            name = (
                msg.param_id
                if msg.param_index < 0
                else (names[msg.param_index] if msg.param_index < len(names) else None)
            )
            if name in names:
                self._send(self._param_value(name), peer)
            else:
                self.counters.invalid_values += 1
        elif kind == "PARAM_SET":
            if self.set_param(msg.param_id, msg.param_value):
                self._send(self._param_value(msg.param_id))  # ArduPilot announces changes to all
            else:
                self.counters.invalid_values += 1

    def _param_value(self, name: str) -> mavlink.MAVLink_message:
        p = self.params
        return self.mav.param_value_encode(
            name.encode(), p[name], p.type_of(name), len(p), p.index(name)
        )

    def set_param(self, name: str, value: float) -> bool:
        """Set a parameter and apply it; False for unknown names or bad values."""
        if not self.params.set(name, value):
            return False
        if name == "BATT_CAPACITY":
            self.battery.capacity_mah = self.params[name]
        return True

    # ------------------------------------------------------------------ actions
    def arm(self, force: bool = False) -> tuple[bool, str]:
        """Arm as ArduCopter's AP_Arming::arm: the pre-arm checks (only the mandatory ones
        when forced), then the mode rule; every failure is a CRITICAL "Arm: ..." STATUSTEXT.
        Home is reset to here unless DO_SET_HOME locked it. (ok, the failures joined by "; ")."""
        if self.armed:
            return True, ""
        fails = self.prearm_failures(force)
        if not fails and self.mode not in ARMABLE_MODES:
            fails = [f"{self.mode_name} mode not armable"]
        if fails:
            for reason in fails:
                self.text(M.MAV_SEVERITY_CRITICAL, f"Arm: {reason}")
            return False, "; ".join(fails)
        self.text(M.MAV_SEVERITY_INFO, "Arming motors")
        self.armed = True
        self._landed_since = self.now
        self._hold = (self.pm.n, self.pm.e, self.pm.d)
        if self.home_set and not self.home_locked:
            self._set_home(*self.latlon(), self.alt_amsl())
        log.info("armed", extra={"sysid": self.sysid, "mode": self.mode_name})
        return True, ""

    def disarm(self, why: str) -> None:
        if not self.armed:
            return
        self.armed = False
        self._takeoff_alt = None
        log.info("disarmed", extra={"sysid": self.sysid, "why": why})
        self.text(M.MAV_SEVERITY_INFO, "Disarming motors")

    def disarm_command(self, force: bool = False) -> bool:
        """A disarm from a ground station: refused in the air unless `force` (then it falls)."""
        if self.armed and not self.landed and not force:
            return False  # ArduCopter's disarm check: not in the air
        self.disarm("GCS")
        return True

    def set_mode(self, mode: int) -> bool:
        """Change flight mode as ArduCopter's Copter::set_mode; False when refused. Disarmed,
        the position and home requirements are not checked (arming checks them)."""
        if mode not in FLOWN_MODES:
            return False
        if mode == self.mode:
            return True  # no change, no heartbeat
        name = MODE_NAMES[mode]
        if self.armed and mode in POSITION_MODES and not self.position_ok():
            self.text(M.MAV_SEVERITY_WARNING, f"Mode change to {name} failed: requires position")
            return False
        if self.armed and mode == RTL and not self.home_set:
            return False
        if mode == AUTO:
            if self.mission.count <= 1:
                return False
            if self.armed and self.landed and not self._mission_starts_with_takeoff():
                self.text(M.MAV_SEVERITY_CRITICAL, "Auto: Missing Takeoff Cmd")
                return False
        self._enter_mode(mode)
        return True

    def _enter_mode(self, mode: int) -> None:
        """Switch to `mode` (no checks) and tell every peer at once with a HEARTBEAT."""
        self.mode = mode
        self.announce(M.MAVLINK_MSG_ID_HEARTBEAT)
        self._hold = (self.pm.n, self.pm.e, self.pm.d)
        self._guided_target = self._guided_vel = None
        self._reset_speeds()  # a new mode starts at WPNAV_* speeds
        if not self.landed:
            self._takeoff_alt = None
        self._rtl_stage = None
        if mode == RTL:
            self._start_rtl()
        elif mode == LAND:
            self._land_ne = (self.pm.n, self.pm.e)
        elif mode == AUTO:
            self._auto_gen = -1
        log.info("mode", extra={"sysid": self.sysid, "mode": self.mode_name})

    def _set_home(self, lat: float, lon: float, alt_amsl: float, lock: bool = False) -> None:
        """Set home (and announce HOME_POSITION to every peer); `lock` as DO_SET_HOME does."""
        self.home = (lat, lon, alt_amsl)
        self.home_set = True
        self.home_locked = self.home_locked or lock
        self.announce(M.MAVLINK_MSG_ID_HOME_POSITION)

    def takeoff(self, alt_rel: float) -> None:
        self.landed = False
        self._takeoff_alt = alt_rel
        self._hold = (self.pm.n, self.pm.e, self._d_of(alt_rel))
        self._guided_target = self._guided_vel = None

    def guided_position(self, target: tuple[float, float, float]) -> None:
        """Fly to a GUIDED position target (SET_POSITION_TARGET, DO_REPOSITION). Entering
        position control from another sub-mode (takeoff, velocity, none) starts again at
        the WPNAV_* speeds, as ArduCopter's ModeGuided::pos_control_start does: a
        DO_CHANGE_SPEED sent before the first target is forgotten."""
        if self._guided_target is None:
            self._reset_speeds()
        self._guided_target, self._guided_vel, self._takeoff_alt = target, None, None

    def guided_velocity(self, velocity: tuple[float, float, float]) -> None:
        """Fly a GUIDED velocity for GUIDED_VELOCITY_TIMEOUT_S (same speed rule as above)."""
        if self._guided_vel is None:
            self._reset_speeds()
        self._guided_vel, self._guided_target, self._takeoff_alt = velocity, None, None
        self._guided_vel_until = self.now + GUIDED_VELOCITY_TIMEOUT_S

    def _reset_speeds(self) -> None:
        self._speed_xy = self._speed_up = self._speed_down = None

    def change_speed(self, kind: float, speed: float) -> int:
        """DO_CHANGE_SPEED as ArduCopter 4.7 (command or mission item): a speed that is not
        > 0: DENIED; type 0/1 ground (airspeed taken as ground speed), 2 climb, 3 descent;
        type 4 DENIED, others FAILED; FAILED outside GUIDED and AUTO. The speed holds until
        the mode (or, in GUIDED, the kind of target) changes; it may exceed WPNAV_SPEED."""
        if not finite(kind, speed) or speed <= 0:
            return M.MAV_RESULT_DENIED
        kind = int(kind)
        if kind == M.SPEED_TYPE_ENUM_END:
            return M.MAV_RESULT_DENIED
        if kind not in (
            M.SPEED_TYPE_AIRSPEED,
            M.SPEED_TYPE_GROUNDSPEED,
            M.SPEED_TYPE_CLIMB_SPEED,
            M.SPEED_TYPE_DESCENT_SPEED,
        ) or self.mode not in (GUIDED, AUTO):
            return M.MAV_RESULT_FAILED
        if kind == M.SPEED_TYPE_CLIMB_SPEED:
            self._speed_up = speed
        elif kind == M.SPEED_TYPE_DESCENT_SPEED:
            self._speed_down = speed
        else:
            self._speed_xy = speed
        return M.MAV_RESULT_ACCEPTED

    def _start_rtl(self) -> None:
        self._rtl_stage = "climb"
        self._rtl_alt = max(self.params["RTL_ALT"] / 100.0, self.alt_rel())
        self._hold = (self.pm.n, self.pm.e, self._d_of(self._rtl_alt))

    def _mission_starts_with_takeoff(self) -> bool:
        for item in self.mission.items[1:]:
            if item.command == M.MAV_CMD_NAV_TAKEOFF:
                return True
            if item.command in (
                M.MAV_CMD_NAV_WAYPOINT,
                M.MAV_CMD_NAV_LAND,
                M.MAV_CMD_NAV_LOITER_TIME,
                M.MAV_CMD_NAV_LOITER_UNLIM,
                M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
            ):
                return False
        return False

    def _mission_changed(self) -> None:
        self._auto_gen = -1

    def target_from_global(
        self, lat: float, lon: float, alt: float, frame: int
    ) -> tuple[float, float, float] | None:
        """A global target -> local NED, or None if it is out of range or in an unknown frame."""
        if not finite(lat, lon, alt) or not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            return None
        if frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT):
            alt_rel = alt - self.home[2]
        elif frame in GLOBAL_FRAMES:  # relative, and terrain frames over flat terrain
            alt_rel = alt
        else:
            return None
        if not MIN_REL_ALT_M <= alt_rel <= MAX_REL_ALT_M:
            return None
        n, e = self.frame.to_ne(lat, lon)
        if math.hypot(n, e) > MAX_RANGE_M:
            return None
        return n, e, min(0.0, self._d_of(alt_rel))

    def _set_position_target(self, msg: mavlink.MAVLink_message) -> None:
        mask = msg.type_mask
        use_pos = not mask & M.POSITION_TARGET_TYPEMASK_X_IGNORE
        use_vel = not mask & M.POSITION_TARGET_TYPEMASK_VX_IGNORE
        if use_pos:
            target = self.target_from_global(
                msg.lat_int * 1e-7, msg.lon_int * 1e-7, msg.alt, msg.coordinate_frame
            )
            if target is None:
                self.counters.invalid_values += 1
                return
        elif use_vel:
            if not finite(msg.vx, msg.vy, msg.vz) or math.hypot(msg.vx, msg.vy, msg.vz) > 50.0:
                self.counters.invalid_values += 1
                return
        else:
            self.counters.invalid_values += 1  # acceleration-only targets are not simulated
            return
        if self.mode != GUIDED or not self.armed or self.landed:
            self.counters.ignored_setpoints += 1
            return
        if use_pos:
            self.guided_position(target)
        else:
            self.guided_velocity((msg.vx, msg.vy, msg.vz))

    # ------------------------------------------------------------------ simulation
    def step(self, now: float) -> None:
        """Advance the vehicle to simulated time `now`, then send what is due."""
        dt = now - self.now
        self.now = now
        if self.faults.state.reboot_pending:
            self.faults.state.reboot_pending = False
            self._power_off()
        if self.faults.silent(now) or dt <= 0:
            self.link.poll(now)
            return
        if not self.powered:  # the reboot is over: a fresh autopilot
            self.link.reboot()
            self.mission.reboot()
            self._boot()
            log.info("rebooted", extra={"sysid": self.sysid, "boots": self.boots})
        self.process_input()
        self._warmup_update()
        self._failsafes(dt)
        n = max(1, math.ceil(dt / SUBSTEP_S))
        for _ in range(n):
            self._fly(dt / n)
        self.battery.drain(dt, self.armed, not self.landed, math.hypot(self.pm.vn, self.pm.ve))
        self._auto_disarm()
        self._prearm_report()
        self.mission.poll()
        self._flush_announcements()
        due: dict[int, list[Peer]] = {}
        for peer in list(self.link.peers.values()):  # each peer has its own rates
            for msg_id in peer.streams.due(now):
                due.setdefault(msg_id, []).append(peer)
        for msg_id, peers in due.items():  # each message built and packed once
            msg = telemetry.BUILDERS[msg_id](self)
            if msg is not None:  # nothing to send this time (no home, no target)
                self.link.send(msg, now, peers)
        self.link.poll(now)

    def _power_off(self) -> None:
        """faults.reboot: the autopilot stops. Flying, it would fall: it is put on the
        ground where it is, motors off (the mock does not simulate the crash)."""
        log.info(
            "rebooting", extra={"sysid": self.sysid, "armed": self.armed, "landed": self.landed}
        )
        self.powered = False
        self.armed = False
        self.landed = True
        p = self.pm
        p.d = 0.0
        p.vn = p.ve = p.vd = p.roll = p.pitch = p.yaw_rate = 0.0

    def _warmup_update(self) -> None:
        """Home is set once the warm-up has come that far and there is a fix (ArduPilot
        sets it from the EKF origin at the first good position)."""
        if (
            not self.home_set
            and self.since_boot() >= self.warmup.home_s
            and self.gps_fix >= M.GPS_FIX_TYPE_3D_FIX
        ):
            self._set_home(*self.latlon(), self.alt_amsl())

    def _prearm_report(self) -> None:
        """ArduPilot's AP_Arming::update (1 Hz, disarmed): the failing pre-arm checks as
        "PreArm: ..." every PREARM_DISPLAY_S, and within PREARM_REPORT_SOON_S of the checks
        going from passing to failing."""
        if self.now < self._prearm_next:
            return
        self._prearm_next = self.now + 1.0
        if self.armed:
            self._prearm_passed = True  # not run while armed: count as passed
            return
        since_shown = self.now - self._prearm_shown
        show = since_shown > PREARM_DISPLAY_S or (
            self._prearm_soon and since_shown > PREARM_REPORT_SOON_S
        )
        fails = self.prearm_failures()
        if show:
            self._prearm_soon = False
            self._prearm_shown = self.now
            for reason in fails:
                self.text(M.MAV_SEVERITY_CRITICAL, f"PreArm: {reason}")
        if fails and self._prearm_passed:
            self._prearm_soon = True
        self._prearm_passed = not fails

    def _limits(self) -> Limits:
        p = self.params
        down = self._speed_down or p["WPNAV_SPEED_DN"] / 100.0
        if self._descending_to_land() and self.alt_rel() < LAND_SLOW_BELOW_M:
            down = p["LAND_SPEED"] / 100.0
        return Limits(
            speed_xy=self._speed_xy or p["WPNAV_SPEED"] / 100.0,
            speed_up=self._speed_up or p["WPNAV_SPEED_UP"] / 100.0,
            speed_down=down,
            accel_xy=p["WPNAV_ACCEL"] / 100.0,
            accel_z=p["PILOT_ACCEL_Z"] / 100.0,
        )

    def _descending_to_land(self) -> bool:
        return (
            self.mode == LAND
            or self._rtl_stage == "land"
            or (
                self.mode == AUTO
                and self._auto_item() is not None
                and self._auto_item().command == M.MAV_CMD_NAV_LAND
                and self._auto_reached
            )
        )

    def _goal(self) -> tuple[tuple[float, float, float] | None, tuple[float, float, float] | None]:
        """(position target, velocity target) for the current mode and stage."""
        ground = 0.0  # flat ground at d = 0
        if self.mode == GUIDED:
            if self._guided_vel is not None and self.now < self._guided_vel_until:
                return None, self._guided_vel
            if self._guided_vel is not None:  # velocity timed out: stop where we are
                self._guided_vel = None
                self._hold = (self.pm.n, self.pm.e, self.pm.d)
            return (self._guided_target or self._hold), None
        if self._rtl_stage is not None:
            return self._rtl_goal(ground), None
        if self.mode == LAND:
            return (*self._land_ne, ground), None
        if self.mode == AUTO:
            return self._auto_goal(ground), None
        return self._hold, None

    def _rtl_goal(self, ground: float) -> tuple[float, float, float]:
        hn, he = self.home_ne()
        d_rtl = self._d_of(self._rtl_alt)
        if self._rtl_stage == "climb":
            return self._hold[0], self._hold[1], d_rtl
        if self._rtl_stage in ("return", "loiter"):
            return hn, he, d_rtl
        return hn, he, ground

    def _advance_rtl(self) -> None:
        p = self.pm
        if self._rtl_stage == "climb" and abs(p.d - self._d_of(self._rtl_alt)) < 0.5:
            self._rtl_stage = "return"
        elif self._rtl_stage == "return":
            hn, he = self.home_ne()
            if p.distance_xy(hn, he) < 1.0 and math.hypot(p.vn, p.ve) < 0.5:
                self._rtl_stage = "loiter"  # RTL_LOIT_TIME above home, then the final descent
                self._rtl_loiter_until = self.now + self.params["RTL_LOIT_TIME"] / 1000.0
        elif self._rtl_stage == "loiter" and self.now >= self._rtl_loiter_until:
            self._rtl_stage = "land"

    def _auto_item(self) -> MissionItem | None:
        if self._auto_done and self._auto_gen == self.mission.generation:
            return None  # mission complete
        seq = self.mission.current
        return self.mission.items[seq] if 0 < seq < len(self.mission.items) else None

    def _item_target(self, item: MissionItem) -> tuple[float, float, float]:
        if item.x == 0 and item.y == 0:  # ArduPilot: 0,0 means "here"
            lat, lon = self.latlon()
        else:
            lat, lon = item.lat, item.lon
        alt = item.z
        if item.frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT):
            alt -= self.home[2]
        if item.command in (M.MAV_CMD_NAV_LAND,):
            alt = self.alt_rel()
        n, e = self.frame.to_ne(lat, lon)
        return n, e, min(0.0, self._d_of(alt))

    def _auto_goal(self, ground: float) -> tuple[float, float, float]:
        if self.mission.current == 0 and self.mission.count > 1:
            self.mission.set_current(1)
        for _ in range(len(self.mission.items) + 1):  # skip the non-NAV commands
            item = self._auto_item()
            if item is None:
                return self._hold  # mission complete: hold where we are
            if self._auto_gen != self.mission.generation:
                self._start_auto_item(item)
            if item.command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                return self._rtl_goal(ground)
            if item.command == M.MAV_CMD_NAV_LAND and self._auto_reached:
                return self._hold[0], self._hold[1], ground
            if item.command in (
                M.MAV_CMD_NAV_TAKEOFF,
                M.MAV_CMD_NAV_WAYPOINT,
                M.MAV_CMD_NAV_LAND,
                M.MAV_CMD_NAV_LOITER_TIME,
                M.MAV_CMD_NAV_LOITER_UNLIM,
            ):
                return self._hold
            if item.command == M.MAV_CMD_DO_CHANGE_SPEED:
                self.change_speed(item.param1, item.param2)
            self._next_item()
        return self._hold

    def _start_auto_item(self, item: MissionItem) -> None:
        self._auto_gen = self.mission.generation
        self._auto_done = False
        self._auto_reached = False
        self._auto_hold_until = math.inf
        self._rtl_stage = None
        if item.command == M.MAV_CMD_NAV_TAKEOFF:
            alt = item.z - (
                self.home[2] if item.frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT) else 0.0
            )
            alt = max(alt, self.alt_rel(), 1.0)
            if self.landed and self.armed:
                self.takeoff(alt)
            else:
                self._hold = (self.pm.n, self.pm.e, self._d_of(alt))
        elif item.command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._start_rtl()
        elif item.command in (
            M.MAV_CMD_NAV_WAYPOINT,
            M.MAV_CMD_NAV_LAND,
            M.MAV_CMD_NAV_LOITER_TIME,
            M.MAV_CMD_NAV_LOITER_UNLIM,
        ):
            self._hold = self._item_target(item)

    def _next_item(self) -> None:
        nxt = self.mission.current + 1
        if nxt < self.mission.count:
            self.mission.set_current(nxt)
        else:  # mission complete: stay on the last item, holding position
            self._auto_done = True
            self._hold = (self.pm.n, self.pm.e, self.pm.d)

    def _advance_auto(self) -> None:
        item = self._auto_item()
        if item is None:
            return
        p = self.pm
        if item.command == M.MAV_CMD_NAV_TAKEOFF:
            if self._takeoff_alt is None and abs(p.d - self._hold[2]) < 0.5:
                self._reached(item)
                self._next_item()
        elif item.command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._advance_rtl()
        elif item.command == M.MAV_CMD_NAV_LAND:
            if not self._auto_reached and p.distance_xy(self._hold[0], self._hold[1]) < 1.0:
                self._auto_reached = True
        elif item.command in (
            M.MAV_CMD_NAV_WAYPOINT,
            M.MAV_CMD_NAV_LOITER_TIME,
            M.MAV_CMD_NAV_LOITER_UNLIM,
        ):
            radius = max(self.params["WPNAV_RADIUS"] / 100.0, 0.5)
            if not self._auto_reached:
                h = self._hold
                if math.dist((p.n, p.e, p.d), h) < radius:
                    self._reached(item)
                    hold_s = item.param1 if math.isfinite(item.param1) and item.param1 > 0 else 0.0
                    self._auto_hold_until = (
                        math.inf
                        if item.command == M.MAV_CMD_NAV_LOITER_UNLIM
                        else self.now + hold_s
                    )
            if self._auto_reached and self.now >= self._auto_hold_until:
                self._next_item()

    def _reached(self, item: MissionItem) -> None:
        self._auto_reached = True
        self._send(self.mav.mission_item_reached_encode(item.seq))

    def _fly(self, dt: float) -> None:
        lim = self._limits()
        p = self.pm
        if not self.armed:
            if not self.landed:  # motors off in the air: it falls
                p.step(dt, Limits(0.0, 0.0, 60.0, 0.0, GRAVITY), velocity=(0.0, 0.0, 60.0))
                if p.d >= 0.0:
                    self._touchdown()
            return
        if self.landed and self._takeoff_alt is None:
            if self.mode == AUTO:
                self._auto_goal(0.0)  # an AUTO mission starting with a takeoff lifts off here
            if self.landed:
                p.step(dt, lim, on_ground=True)
                return
        target, velocity = self._goal()
        p.step(dt, lim, target=target, velocity=velocity)
        if self._takeoff_alt is not None and p.d <= self._d_of(self._takeoff_alt) + REACHED_ALT_M:
            self._takeoff_alt = None
        if self._rtl_stage is not None and self.mode != AUTO:
            self._advance_rtl()
        if self.mode == AUTO:
            self._advance_auto()
        if self._takeoff_alt is None and p.d >= -0.02 and p.vd >= -0.01 and not self.landed:
            self._touchdown()

    def _touchdown(self) -> None:
        self.landed = True
        self._landed_since = self.now
        self.pm.d = 0.0
        self.pm.vn = self.pm.ve = self.pm.vd = 0.0
        self.pm.roll = self.pm.pitch = 0.0
        if self.armed and self._descending_to_land():
            self.disarm("landed")
            if self.mode == AUTO:
                self._next_item()

    def _auto_disarm(self) -> None:
        delay = self.params["DISARM_DELAY"]
        if not self.armed or not self.landed or self._takeoff_alt is not None:
            self._landed_since = self.now
        elif delay > 0 and self.now - self._landed_since >= delay:
            self.disarm("auto-disarm")

    def _failsafes(self, dt: float) -> None:
        # GPS / EKF
        if self.faults.gps_lost(self.now):
            if self._gps_lost_since is None:
                self._gps_lost_since = self.now
                self.text(M.MAV_SEVERITY_CRITICAL, "GPS 1: lost fix")
            if (
                self.armed
                and not self.landed
                and self.mode in POSITION_MODES
                and self.now - self._gps_lost_since >= EKF_FAILSAFE_S
            ):
                self.text(M.MAV_SEVERITY_CRITICAL, "EKF Failsafe: changed to LAND Mode")
                self._ekf_failsafe = True
                self._enter_mode(LAND)  # LAND needs no position
        elif self._gps_lost_since is not None:
            self._gps_lost_since = None
            self._ekf_failsafe = False
            self.text(M.MAV_SEVERITY_INFO, "GPS 1: fix regained")
        self._gcs_check()
        # battery
        if self.faults.state.battery_failsafe:
            self.faults.state.battery_failsafe = False
            self.battery.consumed_mah = max(
                self.battery.consumed_mah, 0.9 * self.battery.capacity_mah
            )
            self._battery_failsafe()
            return
        if self._batt_fs_taken:
            return
        if self.battery.voltage < self.params["BATT_LOW_VOLT"]:
            if self._low_volt_since is None:
                self._low_volt_since = self.now
            if self.now - self._low_volt_since >= self.params["BATT_LOW_TIMER"]:
                self._battery_failsafe()
        else:
            self._low_volt_since = None

    def _gcs_check(self) -> None:
        """ArduCopter's GCS failsafe (Copter::failsafe_gcs_check / failsafe_gcs_on_event):
        with FS_GCS_ENABLE set and a HEARTBEAT from SYSID_MYGCS seen since boot,
        FS_GCS_TIMEOUT without one triggers it, armed or not (disarmed it is only
        announced, and blocks arming: "GCS failsafe on"); landed and armed it disarms;
        flying it takes FS_GCS_ENABLE's action. A heartbeat clears it (the mode stays)."""
        action = int(self.params["FS_GCS_ENABLE"])
        if action == 0 or self._gcs_seen is None:
            return
        lost = self.now - self._gcs_seen > self.params["FS_GCS_TIMEOUT"]
        if lost == self._gcs_failsafe:
            return
        self._gcs_failsafe = lost
        if not lost:
            self.text(M.MAV_SEVERITY_WARNING, "GCS Failsafe Cleared")
        elif not self.armed:
            self.text(M.MAV_SEVERITY_WARNING, "GCS Failsafe")
        elif self.landed:
            self.text(M.MAV_SEVERITY_WARNING, "GCS Failsafe - Disarming")
            self.disarm("GCS failsafe")
        elif action == 2 and self.mode == AUTO:  # 2 (deprecated): FS_OPTIONS "continue if in AUTO"
            self.text(M.MAV_SEVERITY_WARNING, "GCS Failsafe - Continuing Auto Mode")
        else:
            self.text(M.MAV_SEVERITY_WARNING, "GCS Failsafe")
            self._failsafe_action(action)

    def _failsafe_action(self, action: int) -> None:
        """FS_GCS_ENABLE's action (Copter::do_failsafe_action); SmartRTL and DO_LAND_START
        are not simulated, so those fall back as ArduPilot does when they are unavailable."""
        if action == 4:
            self.text(M.MAV_SEVERITY_WARNING, "SmartRTL Unavailable, Using Land Mode")
        elif action == 5:
            pass
        elif action == 7:
            if self.set_mode(BRAKE):
                return
            self.text(M.MAV_SEVERITY_WARNING, "Trying Land Mode")
        else:  # 1, 2 and anything else: RTL; 3 SmartRTL or RTL; 6 AUTO DO_LAND_START or RTL
            if action == 3:
                self.text(M.MAV_SEVERITY_WARNING, "SmartRTL Unavailable, Trying RTL Mode")
            elif action == 6:
                self.text(M.MAV_SEVERITY_WARNING, "Trying RTL Mode")
            if self.set_mode(RTL):
                return
        self.set_mode(LAND)

    def _battery_failsafe(self) -> None:
        if self._batt_fs_taken:
            return
        self._batt_fs_taken = True
        b = self.battery
        self.text(
            M.MAV_SEVERITY_CRITICAL,
            f"Battery 1 is low {b.voltage:.2f}V used {b.consumed_mah:.0f} mAh",
        )
        if not self.armed:
            return
        if self.landed:
            self.disarm("battery failsafe")
            return
        action = int(self.params["BATT_FS_LOW_ACT"])
        if action in (2, 3, 4) and self.set_mode(RTL):
            return
        if action != 0:
            self.set_mode(LAND)
