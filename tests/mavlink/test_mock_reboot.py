"""Faults from outside the companion (issue 14, items 2 and 3): an autopilot reboot, a
failsafe LAND, a pilot's or another ground station's mode change, LAND or disarm — each
seen through a raw pymavlink client as a companion would see it. Times are simulated."""

from __future__ import annotations

import time

import pytest

from sitl_harness.mock_autopilot import COPTER_MODES, MockSwarm, Warmup
from tests.mavlink import mockclient
from tests.mavlink.mockclient import HOME, SPEEDUP, Client, M, ground_m, offset, until

pytestmark = pytest.mark.timeout(60)


def airborne(gcs: Client, swarm: MockSwarm, alt: float = 8.0) -> None:
    mockclient.airborne(gcs, swarm, alt)


def drain(gcs: Client) -> list:
    time.sleep(0.05)
    out = []
    while (m := gcs.conn.recv_match(blocking=False)) is not None:
        out.append(m)
    return out


@pytest.mark.parametrize("seconds", [2.0, 8.0])  # shorter and longer than a 3-5 s heartbeat timeout
def test_reboot_comes_back_as_a_fresh_autopilot(swarm, seconds):
    gcs = Client(swarm.endpoint(0))
    try:
        gcs.stream(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
        gcs.stream(M.MAVLINK_MSG_ID_ATTITUDE, 10)
        airborne(gcs, swarm)
        there = offset(30.0, 0.0)
        gcs.goto(*there, 8.0)
        assert until(lambda: ground_m(swarm.state(0).lat, swarm.state(0).lon, *there) < 0.2)
        drain(gcs)
        seq_before = gcs.wait("GLOBAL_POSITION_INT").get_seq()
        swarm.faults(0).reboot(seconds)
        t0 = swarm.sim_time()
        if seconds > 5.0:
            assert until(lambda: swarm.state(0).rebooting, 2.0)
        drain(gcs)  # what was in flight
        gcs.heartbeat()  # lost: nothing is read while it reboots
        first = gcs.wait(
            ["HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "HOME_POSITION"], timeout=10.0
        )
        assert first is not None and swarm.sim_time() - t0 >= seconds - 0.5  # silent meanwhile
        assert (
            first.get_type() != "GLOBAL_POSITION_INT" and first.get_seq() < 5 < seq_before
        )  # sequence restarts
        hb = gcs.wait("HEARTBEAT")
        assert (
            hb.custom_mode == COPTER_MODES["STABILIZE"]
            and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        )
        assert hb.system_status == M.MAV_STATE_STANDBY
        assert (
            gcs.wait(["GLOBAL_POSITION_INT", "ATTITUDE"], timeout=0.5) is None
        )  # streams forgotten
        assert (
            gcs.result(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_SYSTEM_TIME)
            == M.MAV_RESULT_ACCEPTED
        )

        def since_reboot() -> float:
            return swarm.sim_time() - (t0 + seconds)

        assert (
            abs(gcs.wait("SYSTEM_TIME").time_boot_ms / 1000 - since_reboot()) < 1.0
        )  # time_boot_ms from 0 again
        gcs.stream(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)  # asked again: they come back
        pos = gcs.wait("GLOBAL_POSITION_INT")
        assert abs(pos.time_boot_ms / 1000 - since_reboot()) < 1.0 and pos.relative_alt == 0
        st = swarm.state(0)
        assert st.boots == 2 and st.mode == "STABILIZE" and not st.rebooting
        assert abs(st.time_boot_s - since_reboot()) < 1.0
        # a reboot in the air would crash it: the mock sets it down, motors off, where it was
        assert st.landed and not st.armed and abs(st.alt_rel) < 0.01
        assert ground_m(st.lat, st.lon, *there) < 0.5
        assert (
            gcs.result(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
            == M.MAV_RESULT_ACCEPTED
        )
        home = gcs.wait("HOME_POSITION")  # no warm-up here: home at once, where it now stands
        assert ground_m(home.latitude * 1e-7, home.longitude * 1e-7, st.lat, st.lon) < 0.1
        assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED  # and it can fly again
        assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    finally:
        gcs.close()


def test_reboot_with_warmup_unsets_home_until_it_warms_up_again():
    warm = Warmup(fix_s=1.0, home_s=3.0, ready_s=6.0)
    with MockSwarm(count=1, home=HOME, speedup=SPEEDUP, warmup=warm) as swarm:
        gcs = Client(swarm.endpoint(0))
        try:
            assert until(lambda: swarm.state(0).armable)
            swarm.faults(0).reboot(2.0)
            assert until(lambda: swarm.state(0).boots == 2, 5.0)
            assert not swarm.state(0).home_set
            assert (
                gcs.result(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
                == M.MAV_RESULT_ACCEPTED
            )
            assert gcs.wait("HOME_POSITION", timeout=0.05) is None
            home = gcs.wait("HOME_POSITION", timeout=5.0)  # announced when the new warm-up sets it
            assert home is not None and swarm.state(0).time_boot_s >= 3.0
            assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
            assert until(lambda: swarm.state(0).time_boot_s >= 6.2)
            assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        finally:
            gcs.close()
        assert swarm.errors == 0


def test_reboot_argument_and_clear():
    with MockSwarm(count=1, home=HOME, speedup=SPEEDUP) as swarm:
        f = swarm.faults(0)
        with pytest.raises(ValueError):
            f.reboot(-1.0)
        f.reboot(4.0)
        f.clear()  # a reboot under way completes
        assert until(lambda: swarm.state(0).boots == 2, 5.0)


def test_failsafe_land_from_gps_loss_is_announced_at_once(gcs, swarm):
    airborne(gcs, swarm)
    assert (
        gcs.result(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, -1)
        == M.MAV_RESULT_ACCEPTED
    )
    drain(gcs)
    swarm.faults(0).gps_loss(60.0)
    hb = gcs.wait("HEARTBEAT", timeout=5.0)  # the 1 Hz stream is off: this one is the mode change's
    assert (
        hb is not None
        and hb.custom_mode == COPTER_MODES["LAND"]
        and hb.system_status == M.MAV_STATE_CRITICAL
    )
    assert "EKF Failsafe: changed to LAND Mode" in gcs.texts
    assert until(lambda: not swarm.state(0).armed, 20.0)


def test_external_mode_change(gcs, swarm):
    f = swarm.faults(0)
    with pytest.raises(ValueError):
        f.external_mode("HOVER")
    assert not f.external_mode("AUTO")  # refused as ArduCopter would: no mission
    airborne(gcs, swarm)
    assert (
        gcs.result(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, -1)
        == M.MAV_RESULT_ACCEPTED
    )
    drain(gcs)
    assert f.external_mode("LOITER")  # a pilot's mode switch
    hb = gcs.wait("HEARTBEAT", timeout=5.0)
    assert hb is not None and hb.custom_mode == COPTER_MODES["LOITER"]
    gcs.goto(*offset(20.0, 0.0), 8.0)  # the companion's target is now ignored, as in ArduCopter
    time.sleep(0.2)
    assert ground_m(swarm.state(0).lat, swarm.state(0).lon, *HOME[:2]) < 1.0
    assert swarm.counters(0).ignored_setpoints >= 1


def test_external_land_and_disarm(gcs, swarm):
    f = swarm.faults(0)
    assert f.external_disarm()  # on the ground: fine (already disarmed)
    airborne(gcs, swarm)
    assert not f.external_disarm()  # in the air: refused, as from any ground station
    assert swarm.state(0).armed
    assert f.external_land()  # another ground station's NAV_LAND
    assert gcs.wait("HEARTBEAT", lambda m: m.custom_mode == COPTER_MODES["LAND"], 5.0) is not None
    assert until(lambda: not swarm.state(0).armed, 20.0)  # lands and disarms
    assert swarm.state(0).landed
    airborne(gcs, swarm)
    assert f.external_disarm(force=True)  # the force magic: motors off in the air
    assert (
        gcs.wait("HEARTBEAT", lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, 5.0)
        is not None
    )
    assert until(lambda: swarm.state(0).landed, 10.0)  # it fell
