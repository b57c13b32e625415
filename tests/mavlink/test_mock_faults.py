"""Fault injection on the mock autopilot, observed through a raw pymavlink client.

Fault durations are simulated seconds; assertions compare simulated time, never wall time.
"""

from __future__ import annotations

import math
import time

import pytest

from sitl_harness.mock_autopilot import COPTER_MODES, MockSwarm
from tests.mavlink.mockclient import HOME, SPEEDUP, Client, M, offset  # noqa: F401

pytestmark = pytest.mark.timeout(60)


def _until(pred, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def _flying(gcs: Client, swarm: MockSwarm, alt: float = 5.0) -> None:
    gcs.takeoff(alt)
    assert _until(lambda: swarm.state(0).alt_rel >= alt - 0.1, 15.0)


def test_link_drop_silences_both_ways_then_recovers(gcs, swarm):
    swarm.faults(0).link_drop(2.0 * SPEEDUP)
    t0 = swarm.sim_time()
    time.sleep(0.1)
    while gcs.conn.recv_match(blocking=False) is not None:  # in flight before the drop
        pass
    assert gcs.set_mode("GUIDED", timeout=1.0) is None  # the command is lost, so is any answer
    hb = gcs.wait("HEARTBEAT", timeout=10.0)
    assert hb is not None and swarm.sim_time() - t0 >= 2.0 * SPEEDUP - 1.0
    assert hb.custom_mode == COPTER_MODES["STABILIZE"]  # the lost command was never obeyed
    assert swarm.counters(0).dropped_fault > 0
    assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED


def test_message_loss_and_latency(gcs, swarm):
    f = swarm.faults(0)
    f.message_loss(1.0)
    assert gcs.set_mode("GUIDED", timeout=1.0) is None
    f.message_loss(0.0)
    assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
    f.latency(3.0)  # each way
    t0 = swarm.sim_time()
    ack = gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    assert swarm.sim_time() - t0 >= 6.0 - 0.5  # there and back, in simulated seconds
    f.clear()
    with pytest.raises(ValueError):
        f.message_loss(1.5)
    with pytest.raises(ValueError):
        f.latency(-1.0)
    with pytest.raises(ValueError):
        f.link_drop(math.nan)


def test_partial_loss_loses_some_not_all(gcs, swarm):
    gcs.stream(M.MAVLINK_MSG_ID_ATTITUDE, 20)
    swarm.faults(0).message_loss(0.5)
    before = swarm.counters(0).dropped_fault
    got = 0
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        if gcs.conn.recv_match(type="ATTITUDE", blocking=True, timeout=0.2) is not None:
            got += 1
    assert got > 0 and swarm.counters(0).dropped_fault - before > 0


def test_gps_loss_in_flight_lands(gcs, swarm):
    gcs.stream(M.MAVLINK_MSG_ID_GPS_RAW_INT, 5)
    _flying(gcs, swarm, 8.0)
    swarm.faults(0).gps_loss(60.0)
    assert gcs.wait("GPS_RAW_INT", lambda m: m.fix_type == M.GPS_FIX_TYPE_NO_FIX) is not None
    hb = gcs.wait("HEARTBEAT", lambda m: m.custom_mode == COPTER_MODES["LAND"], 10.0)
    assert hb is not None and hb.system_status == M.MAV_STATE_CRITICAL
    assert any("EKF Failsafe" in t for t in gcs.texts)
    assert gcs.set_mode("GUIDED") == M.MAV_RESULT_FAILED  # no position modes without GPS
    assert _until(lambda: not swarm.state(0).armed, 20.0)
    assert swarm.state(0).landed


def test_battery_failsafe_returns_home(gcs, swarm):
    _flying(gcs, swarm, 5.0)
    gcs.goto(*offset(20.0, 0.0), 5.0)
    assert _until(lambda: swarm.state(0).lat > HOME[0] + 1e-4, 10.0)
    swarm.faults(0).battery_failsafe()
    hb = gcs.wait("HEARTBEAT", lambda m: m.custom_mode == COPTER_MODES["RTL"], 5.0)
    assert hb is not None and hb.system_status == M.MAV_STATE_CRITICAL
    assert any(t.startswith("Battery 1 is low") for t in gcs.texts)
    gcs.stream(M.MAVLINK_MSG_ID_BATTERY_STATUS, 5)
    bat = gcs.wait("BATTERY_STATUS")
    assert bat.battery_remaining <= 10 and bat.charge_state == M.MAV_BATTERY_CHARGE_STATE_LOW
    assert _until(lambda: not swarm.state(0).armed, 30.0)
    # and it will not arm again
    assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
    assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED


def test_low_voltage_failsafe_from_drain(swarm):
    # a tiny battery drains below BATT_LOW_VOLT while hovering; after BATT_LOW_TIMER the action is LAND
    swarm.set_param(0, "BATT_CAPACITY", 100)
    swarm.set_param(0, "BATT_FS_LOW_ACT", 1)
    gcs = Client(swarm.endpoint(0))
    try:
        _flying(gcs, swarm, 3.0)
        assert (
            gcs.wait("HEARTBEAT", lambda m: m.custom_mode == COPTER_MODES["LAND"], 20.0) is not None
        )
        assert swarm.state(0).battery_v < 10.5
    finally:
        gcs.close()


def test_freeze_stops_everything(gcs, swarm):
    gcs.stream(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
    _flying(gcs, swarm, 5.0)
    gcs.goto(*offset(40.0, 0.0), 5.0)
    assert _until(lambda: math.hypot(swarm.state(0).vn, swarm.state(0).ve) > 2.0, 10.0)
    swarm.faults(0).freeze(2.0 * SPEEDUP)
    time.sleep(0.1)
    while gcs.conn.recv_match(blocking=False) is not None:
        pass
    frozen_at = swarm.state(0)
    assert gcs.wait(["GLOBAL_POSITION_INT", "HEARTBEAT"], timeout=1.0) is None
    assert swarm.state(0).lat == frozen_at.lat  # it does not move either
    assert gcs.wait("GLOBAL_POSITION_INT", timeout=10.0) is not None  # and then it is back
    assert _until(lambda: swarm.state(0).lat > frozen_at.lat, 5.0)


def test_gcs_failsafe_when_enabled(swarm):
    swarm.set_param(0, "FS_GCS_ENABLE", 1)
    swarm.set_param(0, "FS_GCS_TIMEOUT", 3)
    gcs = Client(swarm.endpoint(0))  # sysid 255 = SYSID_MYGCS
    try:
        gcs.start_heartbeats()  # 0.2 simulated s apart at SPEEDUP 20
        _flying(gcs, swarm, 5.0)
        time.sleep(1.0)  # 20 simulated s of heartbeats: no failsafe
        assert swarm.state(0).mode == "GUIDED"
        gcs.stop_heartbeats()  # the GCS goes quiet
        t_quiet = swarm.sim_time()  # (after the last one: the mock may have it already)
        hb = gcs.wait("HEARTBEAT", lambda m: m.custom_mode == COPTER_MODES["RTL"], 10.0)
        assert hb is not None and hb.system_status == M.MAV_STATE_CRITICAL
        assert swarm.sim_time() - t_quiet >= 3.0 - 1.5  # FS_GCS_TIMEOUT after the last heartbeat
        assert "GCS Failsafe" in gcs.texts
        gcs.heartbeat()
        assert gcs.wait("STATUSTEXT", lambda m: m.text == "GCS Failsafe Cleared", 5.0) is not None
    finally:
        gcs.close()
