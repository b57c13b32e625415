"""Behaviours the mock copies from ArduCopter 4.7's source (issue 14): the navigation target
report, a heartbeat on every mode change, home reset at arming, DO_CHANGE_SPEED and
WPNAV_SPEED, the GCS failsafe on SYSID_MYGCS's heartbeats, and a tlog that cannot be
written. Through a raw pymavlink client; times are simulated."""

from __future__ import annotations

import errno
import logging
import math
import os
import time

import pytest

from sitl_harness.mock_autopilot import COPTER_MODES, MockSwarm
from tests.mavlink import mockclient
from tests.mavlink.mockclient import HOME, Client, M, ground_m, offset, until

pytestmark = pytest.mark.timeout(60)


def airborne(gcs: Client, swarm: MockSwarm, alt: float = 10.0) -> None:
    mockclient.airborne(gcs, swarm, alt)


def no_heartbeat_stream(gcs: Client) -> None:
    """Stop the 1 Hz HEARTBEAT: any heartbeat after this was sent on an event."""
    assert (
        gcs.result(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, -1)
        == M.MAV_RESULT_ACCEPTED
    )
    time.sleep(0.1)
    while gcs.conn.recv_match(blocking=False) is not None:  # what was in flight
        pass


def test_position_target_only_while_there_is_one(gcs, swarm):
    gcs.stream(M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT, 5)
    assert (
        gcs.wait("POSITION_TARGET_GLOBAL_INT", timeout=0.5) is None
    )  # on the ground in STABILIZE: none
    assert (
        gcs.result(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT)
        == M.MAV_RESULT_ACCEPTED
    )
    assert gcs.wait("POSITION_TARGET_GLOBAL_INT", timeout=0.3) is None  # accepted, nothing to send
    airborne(gcs, swarm, 6.0)
    assert (
        gcs.wait("POSITION_TARGET_GLOBAL_INT", timeout=0.5) is None
    )  # GUIDED takeoff has no target
    lat, lon = offset(40.0, 10.0)
    gcs.goto(lat, lon, 12.0)  # relative altitude in; ArduPilot reports AMSL
    tgt = gcs.wait("POSITION_TARGET_GLOBAL_INT")
    assert tgt.coordinate_frame == M.MAV_FRAME_GLOBAL and tgt.type_mask == 0xFDF8
    assert abs(tgt.lat_int - round(lat * 1e7)) <= 1 and abs(tgt.lon_int - round(lon * 1e7)) <= 1
    assert tgt.alt == pytest.approx(HOME[2] + 12.0, abs=0.01)
    assert gcs.set_mode("LOITER") == M.MAV_RESULT_ACCEPTED
    time.sleep(0.1)
    while gcs.conn.recv_match(blocking=False) is not None:
        pass
    assert gcs.wait("POSITION_TARGET_GLOBAL_INT", timeout=0.5) is None  # LOITER: no target
    assert gcs.result(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
    rtl = gcs.wait("POSITION_TARGET_GLOBAL_INT", timeout=5.0)  # RTL's return leg has one
    assert rtl is not None and rtl.alt >= HOME[2] + 15.0 - 0.01


def test_heartbeat_at_once_on_every_mode_change(gcs, swarm):
    no_heartbeat_stream(gcs)
    assert gcs.wait("HEARTBEAT", timeout=0.5) is None  # 10 simulated s: the stream is off
    assert gcs.set_mode("LOITER") == M.MAV_RESULT_ACCEPTED
    hb = gcs.wait("HEARTBEAT", timeout=2.0)
    assert hb is not None and hb.custom_mode == COPTER_MODES["LOITER"]
    assert gcs.set_mode("LOITER") == M.MAV_RESULT_ACCEPTED  # no change, no heartbeat
    assert gcs.wait("HEARTBEAT", timeout=0.5) is None
    assert swarm.faults(0).external_mode("ALT_HOLD")  # a change from elsewhere is announced too
    hb = gcs.wait("HEARTBEAT", timeout=2.0)
    assert hb is not None and hb.custom_mode == COPTER_MODES["ALT_HOLD"]


def test_home_is_reset_where_it_arms_unless_set_by_command(gcs, swarm):
    airborne(gcs, swarm, 5.0)
    there = offset(20.0, 0.0)
    gcs.goto(*there, 5.0)
    assert until(lambda: ground_m(swarm.state(0).lat, swarm.state(0).lon, *there) < 0.3)
    assert gcs.result(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
    assert until(lambda: not swarm.state(0).armed, 20.0)
    assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
    assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    home = gcs.wait("HOME_POSITION", timeout=2.0)  # announced, unasked, after the ACK
    assert home is not None and ground_m(home.latitude * 1e-7, home.longitude * 1e-7, *there) < 0.3
    assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_ACCEPTED
    # DO_SET_HOME locks it: arming keeps that one
    assert (
        gcs.result(M.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, *HOME[:2], HOME[2]) == M.MAV_RESULT_ACCEPTED
    )
    assert gcs.wait("HOME_POSITION", timeout=2.0) is not None
    assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.wait("HOME_POSITION", timeout=0.5) is None
    assert (
        gcs.result(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
        == M.MAV_RESULT_ACCEPTED
    )
    home = gcs.wait("HOME_POSITION")
    assert ground_m(home.latitude * 1e-7, home.longitude * 1e-7, *HOME[:2]) < 0.3


def fly_leg(gcs: Client, north_m: float) -> float:
    """Fly `north_m` from here (GUIDED); the highest VFR_HUD groundspeed on the way."""
    top = [0.0]
    st_lat = gcs.wait("GLOBAL_POSITION_INT").lat * 1e-7
    target = (st_lat + math.degrees(north_m / 6378137.0), HOME[1])
    gcs.goto(*target, 10.0)

    def arrived(m) -> bool:
        if m.get_type() == "VFR_HUD":
            top[0] = max(top[0], m.groundspeed)
            return False
        return abs(m.lat * 1e-7 - target[0]) * 6378137.0 * math.pi / 180 < 0.5 and abs(m.vx) < 10

    assert gcs.wait(["VFR_HUD", "GLOBAL_POSITION_INT"], arrived, 20.0) is not None
    return top[0]


def test_change_speed_is_flown_and_seen_in_vfr_hud(gcs, swarm):
    gcs.mav.param_request_read_send(1, 1, b"WPNAV_SPEED", -1)
    assert (
        gcs.wait("PARAM_VALUE", lambda m: m.param_id == "WPNAV_SPEED").param_value == 1000.0
    )  # 4.7's default
    gcs.stream(M.MAVLINK_MSG_ID_VFR_HUD, 10)
    gcs.stream(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
    airborne(gcs, swarm)
    assert (
        gcs.result(M.MAV_CMD_DO_CHANGE_SPEED, 1, 5.0, -1) == M.MAV_RESULT_ACCEPTED
    )  # before any target ...
    assert (
        fly_leg(gcs, 120.0) > 9.0
    )  # ... forgotten: the first target starts at WPNAV_SPEED (9.8 m/s measured)
    assert gcs.result(M.MAV_CMD_DO_CHANGE_SPEED, 1, 5.0, -1) == M.MAV_RESULT_ACCEPTED
    assert 4.5 < fly_leg(gcs, -120.0) <= 5.0 + 1e-3  # now it holds, target after target
    assert 4.5 < fly_leg(gcs, 60.0) <= 5.0 + 1e-3
    assert gcs.set_mode("LOITER") == M.MAV_RESULT_ACCEPTED
    assert (
        gcs.result(M.MAV_CMD_DO_CHANGE_SPEED, 1, 5.0, -1) == M.MAV_RESULT_FAILED
    )  # LOITER takes no speed
    assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
    assert fly_leg(gcs, -60.0) > 7.0  # a new mode starts at WPNAV_SPEED again


def test_change_speed_above_wpnav_speed_is_obeyed(gcs, swarm):
    swarm.set_param(0, "WPNAV_SPEED", 300)
    gcs.stream(M.MAVLINK_MSG_ID_VFR_HUD, 10)
    gcs.stream(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
    airborne(gcs, swarm, 5.0)
    assert fly_leg(gcs, 30.0) <= 3.0 + 1e-3
    assert (
        gcs.result(M.MAV_CMD_DO_CHANGE_SPEED, 0, 6.0, -1) == M.MAV_RESULT_ACCEPTED
    )  # type 0 (airspeed): as ground
    assert fly_leg(gcs, -100.0) > 5.5  # ArduCopter does not cap it at WPNAV_SPEED


def test_gcs_failsafe_watches_only_sysid_mygcs_heartbeats(swarm):
    swarm.set_param(0, "FS_GCS_ENABLE", 1)
    gcs = Client(swarm.endpoint(0))  # sysid 255 = SYSID_MYGCS
    other = Client(swarm.endpoint(0), sysid=254)  # another system, heartbeating all along
    try:
        gcs.start_heartbeats()  # 0.2 simulated s apart
        other.start_heartbeats()
        airborne(gcs, swarm, 5.0)
        gcs.stop_heartbeats()
        t_quiet = swarm.sim_time()  # (within a tick and a period of the last heartbeat)
        deadline = time.monotonic() + 2.0  # still talking (every 0.4 simulated s), but no heartbeat
        while time.monotonic() < deadline and swarm.state(0).mode != "RTL":
            gcs.mav.param_request_read_send(1, 1, b"RTL_ALT", -1)
            time.sleep(0.02)
        assert swarm.state(0).mode == "RTL"  # the failsafe came while the traffic went on
        assert swarm.sim_time() - t_quiet >= 5.0 - 1.0  # FS_GCS_TIMEOUT, 5 s by default
        hb = gcs.wait("HEARTBEAT", lambda m: m.custom_mode == COPTER_MODES["RTL"], 10.0)
        assert hb is not None and hb.system_status == M.MAV_STATE_CRITICAL
        assert "GCS Failsafe" in gcs.texts
    finally:
        other.close()
        gcs.close()


@pytest.mark.parametrize(("action", "mode"), [(5, "LAND"), (7, "BRAKE"), (3, "RTL")])
def test_gcs_failsafe_actions(swarm, action, mode):
    swarm.set_param(0, "FS_GCS_ENABLE", action)
    swarm.set_param(0, "FS_GCS_TIMEOUT", 2)
    gcs = Client(swarm.endpoint(0))
    try:
        gcs.start_heartbeats()
        airborne(gcs, swarm, 5.0)
        gcs.stop_heartbeats()
        assert (
            gcs.wait("HEARTBEAT", lambda m: m.custom_mode == COPTER_MODES[mode], 10.0) is not None
        )
    finally:
        gcs.close()


def test_gcs_failsafe_disarmed_blocks_arming_until_the_gcs_is_back(swarm):
    swarm.set_param(0, "FS_GCS_ENABLE", 1)
    swarm.set_param(0, "FS_GCS_TIMEOUT", 2)
    gcs = Client(swarm.endpoint(0))
    try:
        assert (
            gcs.wait("STATUSTEXT", lambda m: m.text == "GCS Failsafe", 5.0) is not None
        )  # on the ground too
        assert swarm.state(0).mode == "STABILIZE" and not swarm.state(0).armed
        gcs.texts.clear()
        assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
        assert "Arm: GCS failsafe on" in gcs.texts
        gcs.start_heartbeats()
        assert gcs.wait("STATUSTEXT", lambda m: m.text == "GCS Failsafe Cleared", 5.0) is not None
        assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    finally:
        gcs.close()


@pytest.mark.skipif(
    not os.path.exists("/dev/full"), reason="needs Linux's /dev/full (ENOSPC on write)"
)
def test_tlog_on_a_full_disk_is_dropped_once_and_the_vehicle_flies_on(gcs, swarm, caplog):
    caplog.set_level(logging.ERROR, logger="sitl_harness.autopilot")
    gcs.stream(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 20)
    swarm.start_tlog(0, "/dev/full")  # every buffered write fails with ENOSPC
    assert until(lambda: swarm.counters(0).tlog_errors > 0, 10.0)
    airborne(gcs, swarm, 3.0)  # commands and telemetry go on
    assert gcs.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 2900) is not None
    swarm.stop_tlog(0)
    assert swarm.counters(0).tlog_errors == 1
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "tlog" in errors[0].getMessage()
    assert swarm.errors == 0


def test_tlog_write_error_is_contained_in_the_link(swarm, caplog):
    class Full:
        def write(self, buf: bytes) -> int:
            raise OSError(errno.ENOSPC, "No space left on device")

        def close(self) -> None:
            raise OSError(errno.ENOSPC, "No space left on device")

    caplog.set_level(logging.ERROR, logger="sitl_harness.autopilot")
    gcs = Client(swarm.endpoint(0))
    try:
        with swarm._lock:
            swarm.vehicles[0].link._tlog = Full()
        assert gcs.wait("HEARTBEAT") is not None
        assert gcs.wait("HEARTBEAT") is not None  # and on
        assert swarm.counters(0).tlog_errors == 1
        assert len([r for r in caplog.records if "tlog" in r.getMessage()]) == 1
    finally:
        gcs.close()
