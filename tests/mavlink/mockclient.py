"""Helpers shared by the mock-autopilot tests: a raw pymavlink client and geometry."""

from __future__ import annotations

import math
import os
import threading
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from sitl_harness.mock_autopilot import COPTER_MODES  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # imported earlier without MAVLINK20
    mavutil.set_dialect("ardupilotmega")

M = mavlink
HOME = (47.397742, 8.545594, 488.0)
SPEEDUP = 20.0


def offset(
    north_m: float, east_m: float, home: tuple[float, float, float] = HOME
) -> tuple[float, float]:
    lat = home[0] + math.degrees(north_m / 6378137.0)
    lon = home[1] + math.degrees(east_m / (6378137.0 * math.cos(math.radians(home[0]))))
    return lat, lon


def ground_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    dn = math.radians(lat2 - lat1) * 6378137.0
    de = math.radians(lon2 - lon1) * 6378137.0 * math.cos(math.radians(lat1))
    return math.hypot(dn, de)


class Client:
    """A GCS (sysid 255) on one vehicle, with the few helpers the tests need."""

    def __init__(
        self, url: str, target: int = 1, key: bytes | None = None, sysid: int = 255
    ) -> None:
        self.conn = mavutil.mavlink_connection(
            url, source_system=sysid, source_component=190, autoreconnect=False
        )
        self.target = target
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.mav: mavlink.MAVLink = self.conn.mav
        self.texts: list[str] = []  # every STATUSTEXT seen while waiting for something
        self._beating: threading.Event | None = None
        self._beat_thread: threading.Thread | None = None
        self.heartbeat()

    def heartbeat(self) -> None:
        self.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def start_heartbeats(self, period_s: float = 0.01) -> None:
        """Send a heartbeat every `period_s` wall seconds from a thread, as a GCS does."""
        self.stop_heartbeats()
        stop = self._beating = threading.Event()

        def beat() -> None:
            while not stop.wait(period_s):
                self.heartbeat()

        self._beat_thread = threading.Thread(target=beat, daemon=True)
        self._beat_thread.start()

    def stop_heartbeats(self) -> None:
        """Stop the heartbeat thread; returns once the last heartbeat has been sent."""
        if self._beating is not None and self._beat_thread is not None:
            self._beating.set()
            self._beat_thread.join()
        self._beating = self._beat_thread = None

    def close(self) -> None:
        self.stop_heartbeats()
        self.conn.close()

    def wait(self, types, cond=lambda m: True, timeout: float = 10.0):
        """First message of `types` satisfying `cond`, or None after `timeout` wall seconds."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            msg = self.conn.recv_match(blocking=True, timeout=min(left, 0.5))
            if msg is None or msg.get_srcSystem() != self.target:
                continue
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
            if msg.get_type() in ([types] if isinstance(types, str) else types) and cond(msg):
                return msg
        return None

    def command(self, cmd: int, *params: float, timeout: float = 5.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(self.target, 1, cmd, 0, *p)
        return self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout)

    def result(self, cmd: int, *params: float, timeout: float = 5.0) -> int | None:
        ack = self.command(cmd, *params, timeout=timeout)
        return None if ack is None else ack.result

    def stream(self, msg_id: int, hz: float) -> None:
        assert (
            self.result(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz) == M.MAV_RESULT_ACCEPTED
        )

    def set_mode(self, name: str, timeout: float = 5.0) -> int | None:
        return self.result(
            M.MAV_CMD_DO_SET_MODE,
            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            COPTER_MODES[name],
            timeout=timeout,
        )

    def goto(
        self, lat: float, lon: float, alt: float, frame: int = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    ) -> None:
        self.mav.set_position_target_global_int_send(
            0,
            self.target,
            1,
            frame,
            0b110111111000,
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            alt,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def takeoff(self, alt: float) -> None:
        assert self.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
        assert self.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert self.result(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == M.MAV_RESULT_ACCEPTED


def upload(
    gcs: Client,
    items: list[tuple[int, int, float, float, float, float]],
    use_int: bool = True,
    seen: list[str] | None = None,
) -> int | None:
    """Upload (command, frame, param1, lat, lon, alt) items after a dummy home; returns the MISSION_ACK type.

    `seen`, when given, collects the request types the vehicle used."""
    gcs.mav.mission_count_send(1, 1, len(items) + 1, 0)
    while True:
        req = gcs.wait(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], timeout=5.0)
        if req is None or req.get_type() == "MISSION_ACK":
            return None if req is None else req.type
        if seen is not None:
            seen.append(req.get_type())
        if req.seq == 0:
            item = (M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL, 0, 0.0, 0.0, 0.0)
        else:
            item = items[req.seq - 1]
        cmd, frame, p1, lat, lon, alt = item
        if use_int:
            gcs.mav.mission_item_int_send(
                1,
                1,
                req.seq,
                frame,
                cmd,
                0,
                1,
                p1,
                0,
                0,
                0,
                int(round(lat * 1e7)),
                int(round(lon * 1e7)),
                alt,
                0,
            )
        else:
            gcs.mav.mission_item_send(
                1, 1, req.seq, frame, cmd, 0, 1, p1, 0, 0, 0, lat, lon, alt, 0
            )


def until(pred, timeout: float = 15.0) -> bool:
    """Poll ``pred`` (wall clock, bounded) until it holds; its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not pred():
        time.sleep(0.01)
    return pred()


def airborne(gcs: Client, swarm, alt: float) -> None:
    """Take off with ``gcs`` and wait until vehicle 0 of ``swarm`` is at ``alt``."""
    gcs.takeoff(alt)
    assert until(lambda: swarm.state(0).alt_rel >= alt - 0.1)
