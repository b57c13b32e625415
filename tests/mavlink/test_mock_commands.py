"""The less common commands and messages of the mock, through a raw pymavlink client:
DO_SET_HOME, DO_CHANGE_SPEED, velocity targets and their timeout, TIMESYNC, MISSION_START,
DO_SET_MISSION_CURRENT, loiter items, forced disarm in the air, concurrent uploads."""

from __future__ import annotations

import math
import time

import pytest

from sitl_harness.mock_autopilot import MockSwarm
from tests.mavlink import mockclient
from tests.mavlink.mockclient import HOME, SPEEDUP, Client, M, ground_m, offset, until, upload  # noqa: F401

pytestmark = pytest.mark.timeout(60)


def airborne(gcs: Client, swarm: MockSwarm, alt: float = 5.0) -> None:
    mockclient.airborne(gcs, swarm, alt)


def test_set_home_then_rtl_goes_to_the_new_home(gcs, swarm):
    new_home = offset(25.0, 25.0)
    assert (
        gcs.result(M.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, *new_home, HOME[2]) == M.MAV_RESULT_ACCEPTED
    )
    home = gcs.wait("HOME_POSITION")  # follows the ACK
    # COMMAND_LONG carries float32 degrees: ~0.2 m resolution here
    assert abs(home.latitude - new_home[0] * 1e7) < 30 and home.altitude == 488000
    assert gcs.result(M.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 91.0, 0, 0) == M.MAV_RESULT_FAILED
    airborne(gcs, swarm)
    assert gcs.result(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
    assert until(lambda: ground_m(swarm.state(0).lat, swarm.state(0).lon, *new_home) < 1.0, 20)
    t_home = swarm.sim_time()
    assert until(lambda: swarm.state(0).alt_rel < 14.5, 20)  # the final descent from RTL_ALT 15 m
    assert swarm.sim_time() - t_home >= 5.0 - 1.0  # after RTL_LOIT_TIME (5 s) above home
    assert until(lambda: not swarm.state(0).armed, 30)
    st = swarm.state(0)
    assert ground_m(st.lat, st.lon, *new_home) < 1.0


def test_change_speed_and_velocity_targets(gcs, swarm):
    airborne(gcs, swarm)
    gcs.goto(
        *offset(60.0, 0.0), 5.0
    )  # in position control first: a speed sent before would be forgotten
    assert gcs.result(M.MAV_CMD_DO_CHANGE_SPEED, 1, 2.0, -1) == M.MAV_RESULT_ACCEPTED
    assert (
        gcs.result(M.MAV_CMD_DO_CHANGE_SPEED, 1, math.nan, -1) == M.MAV_RESULT_DENIED
    )  # ArduCopter 4.7's answers
    assert gcs.result(M.MAV_CMD_DO_CHANGE_SPEED, 1, -1.0, -1) == M.MAV_RESULT_DENIED
    assert gcs.result(M.MAV_CMD_DO_CHANGE_SPEED, 4, 2.0, -1) == M.MAV_RESULT_DENIED
    assert gcs.result(M.MAV_CMD_DO_CHANGE_SPEED, 9, 2.0, -1) == M.MAV_RESULT_FAILED
    top = []
    until(lambda: top.append(math.hypot(swarm.state(0).vn, swarm.state(0).ve)) and False, 1.5)
    assert 1.9 < max(top) <= 2.0 + 1e-9
    # velocity-only target: east at 1.5 m/s, then it stops by itself after 3 simulated s
    gcs.mav.set_position_target_global_int_send(
        0,
        1,
        1,
        M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        0b110111000111,
        0,
        0,
        0,
        0.0,
        1.5,
        0.0,
        0,
        0,
        0,
        0,
        0,
    )
    assert until(lambda: swarm.state(0).ve > 1.4, 5)
    t0 = swarm.sim_time()
    assert until(lambda: swarm.sim_time() - t0 > 5.0 and abs(swarm.state(0).ve) < 0.05, 10)
    # a mode change drops the override (ArduCopter re-initialises its waypoint controller)
    assert (
        gcs.set_mode("LOITER") == M.MAV_RESULT_ACCEPTED
        and gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
    )
    gcs.goto(*offset(-60.0, 0.0), 5.0)
    assert until(lambda: math.hypot(swarm.state(0).vn, swarm.state(0).ve) > 4.5, 5)


def test_heading_and_velocity_telemetry_follow_the_motion(gcs, swarm):
    gcs.stream(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
    gcs.stream(M.MAVLINK_MSG_ID_ATTITUDE, 10)
    airborne(gcs, swarm)
    gcs.goto(*offset(0.0, 80.0), 5.0)  # due east
    pos = gcs.wait("GLOBAL_POSITION_INT", lambda m: m.vy > 400, 10)
    assert pos is not None and abs(pos.vx) < 20 and abs(pos.hdg - 9000) < 200
    att = gcs.wait("ATTITUDE", lambda m: abs(m.yaw - math.pi / 2) < 0.05, 10)
    assert att is not None


def test_timesync(gcs):
    gcs.mav.timesync_send(0, 123456789)
    ts = gcs.wait("TIMESYNC", lambda m: m.ts1 == 123456789)
    assert ts is not None and ts.tc1 > 0


def test_mission_start_set_current_and_loiter(gcs, swarm):
    rel = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    a, b = offset(10.0, 0.0), offset(10.0, 10.0)
    items = [
        (M.MAV_CMD_NAV_TAKEOFF, rel, 0, 0.0, 0.0, 5.0),
        (M.MAV_CMD_NAV_LOITER_TIME, rel, 4.0, *a, 5.0),
        (M.MAV_CMD_NAV_LOITER_UNLIM, rel, 0, *b, 5.0),
        (M.MAV_CMD_NAV_LAND, rel, 0, 0.0, 0.0, 0.0),
    ]
    assert upload(gcs, items) == M.MAV_MISSION_ACCEPTED
    assert gcs.result(M.MAV_CMD_MISSION_START) == M.MAV_RESULT_FAILED  # not armed
    assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
    assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.result(M.MAV_CMD_MISSION_START) == M.MAV_RESULT_ACCEPTED
    assert until(lambda: ground_m(swarm.state(0).lat, swarm.state(0).lon, *a) < 1.0, 20)
    t_arrive = swarm.sim_time()
    assert until(lambda: swarm.state(0).mission_current == 3, 20)
    assert swarm.sim_time() - t_arrive >= 4.0 - 0.5  # loitered its 4 s at a
    assert until(lambda: ground_m(swarm.state(0).lat, swarm.state(0).lon, *b) < 1.0, 20)
    time.sleep(1.0)  # LOITER_UNLIM: stays there
    assert swarm.state(0).mission_current == 3 and swarm.state(0).armed
    assert (
        gcs.result(M.MAV_CMD_DO_SET_MISSION_CURRENT, 4) == M.MAV_RESULT_ACCEPTED
    )  # skip to the landing
    assert gcs.result(M.MAV_CMD_DO_SET_MISSION_CURRENT, 9) == M.MAV_RESULT_FAILED
    assert until(lambda: not swarm.state(0).armed, 30)
    assert ground_m(swarm.state(0).lat, swarm.state(0).lon, *b) < 1.0


def test_forced_disarm_in_the_air_falls(gcs, swarm):
    airborne(gcs, swarm, 10.0)
    assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == M.MAV_RESULT_ACCEPTED
    assert until(lambda: swarm.state(0).landed, 10)
    assert not swarm.state(0).armed and swarm.state(0).alt_rel == 0.0


def test_second_uploader_is_denied_and_stall_is_cancelled(swarm, gcs, monkeypatch):
    from sitl_harness.autopilot import mission

    monkeypatch.setattr(mission, "UPLOAD_TIMEOUT_S", 2.5)  # ArduPilot-like 8 s makes a slow test
    other = Client(swarm.endpoint(0), sysid=254)
    try:
        gcs.mav.mission_count_send(1, 1, 3, 0)
        assert gcs.wait("MISSION_REQUEST_INT").seq == 0
        other.mav.mission_count_send(1, 1, 2, 0)
        assert other.wait("MISSION_ACK").type == M.MAV_MISSION_DENIED
        # the first uploader goes silent: the vehicle asks again after 1 s, then gives up (wall clock)
        assert gcs.wait("MISSION_REQUEST_INT", lambda m: m.seq == 0, 2.0) is not None
        assert gcs.wait("MISSION_ACK", timeout=6.0).type == M.MAV_MISSION_OPERATION_CANCELLED
        assert (
            upload(
                other,
                [
                    (
                        M.MAV_CMD_NAV_WAYPOINT,
                        M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                        0,
                        *offset(5, 5),
                        5.0,
                    )
                ],
            )
            == M.MAV_MISSION_ACCEPTED
        )
    finally:
        other.close()


def test_stopped_swarm_cannot_restart():
    s = MockSwarm(count=1).start()
    s.stop()
    s.stop()  # idempotent
    with pytest.raises(RuntimeError):
        s.start()


def test_force_arm_uses_ardupilots_magic(gcs, swarm):
    swarm.faults(0).battery_failsafe()  # a failing pre-arm check the magic skips
    assert until(lambda: swarm.state(0).battery_pct <= 10.0)
    assert (
        gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196) == M.MAV_RESULT_FAILED
    )  # PX4's; ArduPilot checks anyway
    assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 2989) == M.MAV_RESULT_ACCEPTED
    assert swarm.state(0).armed
    assert (
        gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_ACCEPTED
    )  # on the ground: fine
    assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 7) == M.MAV_RESULT_UNSUPPORTED


def test_takeoff_frames(gcs, swarm):
    assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
    assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    gcs.mav.command_int_send(
        1, 1, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, 500.0
    )
    assert (
        gcs.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF).result
        == M.MAV_RESULT_DENIED
    )
    gcs.mav.command_int_send(
        1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, 4.0
    )
    assert (
        gcs.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF).result
        == M.MAV_RESULT_ACCEPTED
    )
    assert until(lambda: swarm.state(0).alt_rel > 3.9)


def test_boot_without_fix_sets_home_at_first_fix():
    with MockSwarm(count=1, home=HOME, speedup=SPEEDUP, gps_lock_s=3.0 * SPEEDUP) as swarm:
        gcs = Client(swarm.endpoint(0))
        try:
            assert (
                gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
            )  # disarmed: any mode (ArduCopter)
            assert (
                gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
            )  # ... but no arming
            assert "Arm: GPS 1: Bad fix" in gcs.texts
            assert (
                gcs.result(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
                == M.MAV_RESULT_ACCEPTED
            )
            assert gcs.wait("HOME_POSITION", timeout=0.5) is None  # nothing to send yet
            assert (
                gcs.result(M.MAV_CMD_DO_SET_HOME, 1) == M.MAV_RESULT_FAILED
            )  # no current position either
            home = gcs.wait("HOME_POSITION", timeout=10.0)  # announced at the first fix
            assert home is not None and swarm.sim_time() >= 3.0 * SPEEDUP
            assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
            assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        finally:
            gcs.close()
        assert swarm.errors == 0
