"""The mock's EKF warm-up against ArduCopter 4.7 SITL as measured (issue 14, item 1):
fix ~10 s, HOME_POSITION ~18 s, arming ~40 s after boot, the pre-arm messages of each
phase, the SYS_STATUS pre-arm bit and EKF_STATUS_REPORT. Times are the vehicle's
(simulated seconds since boot), never wall time."""

from __future__ import annotations

import argparse
import time

import pytest

from sitl_harness.mock_autopilot import MockSwarm, Warmup
from tests.mavlink.mockclient import HOME, SPEEDUP, Client, M, until

pytestmark = pytest.mark.timeout(60)

EKF_NAV = M.EKF_ATTITUDE | M.EKF_VELOCITY_HORIZ | M.EKF_POS_HORIZ_ABS | M.EKF_PRED_POS_HORIZ_ABS


@pytest.fixture
def cold():
    """One vehicle with the measured ArduCopter warm-up, and a GCS on it."""
    swarm = MockSwarm(count=1, home=HOME, speedup=SPEEDUP, warmup=True).start()
    gcs = Client(swarm.endpoint(0))
    assert gcs.wait("HEARTBEAT") is not None
    yield swarm, gcs
    gcs.close()
    swarm.stop()
    assert swarm.errors == 0


def boot_s(swarm: MockSwarm) -> float:
    return swarm.state(0).time_boot_s


def arm_texts(gcs: Client) -> tuple[int | None, list[str]]:
    """Arm; the result and the "Arm: ..." STATUSTEXTs it brought."""
    gcs.texts.clear()
    result = gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    return result, [t for t in gcs.texts if t.startswith("Arm: ")]


def test_profile_is_the_measured_one():
    w = Warmup.arducopter()
    assert (w.fix_s, w.home_s, w.ready_s) == (10.0, 18.0, 40.0)
    assert w.fix_s < w.gyros_s < w.home_s  # "Gyros inconsistent" was still seen after the fix
    assert Warmup() == Warmup.of(None) == Warmup.of(False)
    assert Warmup.of(True) == w and Warmup.of(None, 3.0) == Warmup.gps_lock(3.0) == Warmup(
        0, 3, 3, 3
    )
    with pytest.raises(ValueError):
        Warmup(fix_s=20.0, home_s=10.0)
    with pytest.raises(ValueError):
        Warmup(gyros_s=-1.0)
    with pytest.raises(ValueError):
        MockSwarm(count=1, warmup=True, gps_lock_s=5.0)


def test_arming_is_refused_phase_by_phase_until_40_s(cold):
    swarm, gcs = cold
    assert (
        gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
    )  # disarmed: accepted at once, as ArduCopter
    phases = [  # (arm at this time since boot, the refusals expected then)
        (5.0, ["Arm: Gyros inconsistent", "Arm: GPS 1: Bad fix"]),
        (11.0, ["Arm: Gyros inconsistent", "Arm: AHRS: waiting for home"]),
        (14.0, ["Arm: AHRS: waiting for home"]),
        (25.0, ["Arm: Need Position Estimate"]),
        (38.0, ["Arm: Need Position Estimate"]),
    ]
    for t, expected in phases:
        assert until(lambda t=t: boot_s(swarm) >= t)
        result, texts = arm_texts(gcs)
        assert boot_s(swarm) < t + 1.5
        assert (result, texts) == (M.MAV_RESULT_FAILED, expected), f"at {t} s"
    assert until(lambda: boot_s(swarm) >= 40.2)
    assert arm_texts(gcs) == (M.MAV_RESULT_ACCEPTED, [])
    assert swarm.state(0).armed


def test_fix_home_and_estimate_arrive_on_time(cold):
    swarm, gcs = cold
    gcs.stream(M.MAVLINK_MSG_ID_GPS_RAW_INT, 5)
    gcs.stream(M.MAVLINK_MSG_ID_SYS_STATUS, 5)
    gcs.mav.request_data_stream_send(
        1, 1, M.MAV_DATA_STREAM_EXTRA3, 5, 1
    )  # EKF_STATUS_REPORT is in EXTRA3
    assert (
        gcs.result(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
        == M.MAV_RESULT_ACCEPTED
    )
    assert gcs.wait("HOME_POSITION", timeout=0.3) is None  # no home yet: nothing to send
    ekf = gcs.wait("EKF_STATUS_REPORT")
    assert ekf.flags == M.EKF_CONST_POS_MODE  # no estimate yet
    sys_status = gcs.wait("SYS_STATUS")
    assert sys_status.onboard_control_sensors_present & M.MAV_SYS_STATUS_PREARM_CHECK
    assert sys_status.onboard_control_sensors_enabled & M.MAV_SYS_STATUS_PREARM_CHECK
    assert not sys_status.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    fix = gcs.wait("GPS_RAW_INT", lambda m: m.fix_type >= M.GPS_FIX_TYPE_3D_FIX, 10.0)
    assert (
        fix is not None and 10.0 <= fix.time_usec / 1e6 < 10.0 + 1.0
    )  # time_usec: since boot here
    home = gcs.wait("HOME_POSITION", timeout=10.0)  # announced, unasked, when home is set
    assert home is not None and 18.0 <= boot_s(swarm) < 18.0 + 1.5
    assert home.altitude == 488000
    assert (
        gcs.wait("EKF_STATUS_REPORT", lambda m: m.flags & M.EKF_POS_HORIZ_ABS, 0.5) is None
    )  # home is not enough
    assert (
        gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
    )  # the pre-arm bit is about this mode's checks
    ready = gcs.wait("EKF_STATUS_REPORT", lambda m: m.flags & EKF_NAV == EKF_NAV, 10.0)
    assert ready is not None and not ready.flags & M.EKF_CONST_POS_MODE
    assert 40.0 <= boot_s(swarm) < 40.0 + 1.5
    healthy = gcs.wait(
        "SYS_STATUS",
        lambda m: m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK,
        5.0,
    )
    assert healthy is not None and boot_s(swarm) >= 40.0
    assert swarm.state(0).armable and swarm.state(0).home_set


def test_prearm_report_every_30_s_while_failing(cold):
    swarm, gcs = cold
    assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
    report = gcs.wait(
        "STATUSTEXT", lambda m: m.text.startswith("PreArm: "), 10.0
    )  # the first one, 30 s after boot
    assert report is not None and report.text == "PreArm: Need Position Estimate"
    assert report.severity == M.MAV_SEVERITY_CRITICAL and 30.0 <= boot_s(swarm) < 30.0 + 2.0
    assert not any(t.startswith("PreArm: ") for t in gcs.texts[:-1])  # nothing before it
    assert until(lambda: boot_s(swarm) >= 62.0)  # passing from 40 s: no more reports
    assert gcs.wait("STATUSTEXT", lambda m: m.text.startswith("PreArm: "), 0.3) is None


def test_prearm_failing_again_is_reported_within_seconds(gcs, swarm):
    assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
    time.sleep(0.1)
    swarm.faults(0).gps_loss(60.0)
    t0 = swarm.sim_time()
    report = gcs.wait("STATUSTEXT", lambda m: m.text == "PreArm: GPS 1: Bad fix", 5.0)
    assert report is not None and swarm.sim_time() - t0 < 4.0 + 2.5  # not 30 s later


def test_ekf_status_report_on_request(gcs, swarm):
    assert (
        gcs.result(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_EKF_STATUS_REPORT)
        == M.MAV_RESULT_ACCEPTED
    )
    ekf = gcs.wait("EKF_STATUS_REPORT")
    assert ekf.flags & EKF_NAV == EKF_NAV and ekf.get_msgId() == 193  # no warm-up: good at once
    gcs.stream(M.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 4)
    swarm.faults(0).gps_loss(60.0)
    lost = gcs.wait("EKF_STATUS_REPORT", lambda m: not m.flags & M.EKF_POS_HORIZ_ABS, 5.0)
    assert lost is not None and lost.flags & M.EKF_CONST_POS_MODE and lost.flags & M.EKF_ATTITUDE


def test_warmup_runs_on_the_simulated_clock():
    with MockSwarm(
        count=1,
        home=HOME,
        speedup=4 * SPEEDUP,
        rate_hz=100,
        warmup=Warmup(fix_s=1.0, home_s=2.0, ready_s=60.0),
    ) as swarm:
        gcs = Client(swarm.endpoint(0))
        try:
            assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
            result, texts = arm_texts(gcs)
            assert boot_s(swarm) < 60.0 and result == M.MAV_RESULT_FAILED
            assert until(
                lambda: boot_s(swarm) > 60.5, 5.0
            )  # 60 simulated s: under a wall second at x80
            assert arm_texts(gcs) == (M.MAV_RESULT_ACCEPTED, [])
        finally:
            gcs.close()


def test_cli_warmup_flag():
    from swarm_companion.commands.harness_autopilots import _parse, configure

    parser = argparse.ArgumentParser()
    configure(parser)
    assert _parse(parser.parse_args(["--warmup"]))["warmup"] is True
    assert not _parse(parser.parse_args([]))["warmup"]
