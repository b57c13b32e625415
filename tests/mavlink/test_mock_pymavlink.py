"""The mock autopilot against a raw pymavlink client: real MAVLink 2 over UDP and TCP.

Flights run at a speedup so they take seconds of wall time; every wait is bounded by a
generous timeout and every assertion is on MAVLink content or simulated state.
"""

from __future__ import annotations

import math
import socket
import time

import pytest

from sitl_harness.mock_autopilot import COPTER_MODES, MockSwarm
from tests.mavlink.mockclient import (  # noqa: F401
    HOME,
    SPEEDUP,
    Client,
    M,
    ground_m,
    mavlink,
    mavutil,
    offset,
    upload,
)

pytestmark = pytest.mark.timeout(60)

SWARM_COUNT = 2  # the conftest's `swarm` fixture starts this many vehicles


def test_heartbeat_identity_and_only_requested_streams(swarm, gcs):
    hb = gcs.wait("HEARTBEAT")
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert hb.custom_mode == COPTER_MODES["STABILIZE"] and hb.system_status == M.MAV_STATE_STANDBY
    assert (
        hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    )
    assert hb.get_header().srcComponent == M.MAV_COMP_ID_AUTOPILOT1
    # nothing but heartbeats until asked
    assert gcs.wait(["GLOBAL_POSITION_INT", "ATTITUDE", "SYS_STATUS"], timeout=1.0) is None
    gcs.stream(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5)
    pos = gcs.wait("GLOBAL_POSITION_INT")
    assert (
        pos is not None
        and abs(pos.lat * 1e-7 - HOME[0]) < 1e-6
        and pos.alt == 488000
        and pos.relative_alt == 0
    )
    ack = gcs.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert gcs.wait("MESSAGE_INTERVAL").interval_us == 200000
    # legacy REQUEST_DATA_STREAM, ArduCopter's groups
    gcs.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_EXTRA1, 4, 1)
    att = gcs.wait("ATTITUDE")
    assert att is not None and att.roll == 0.0
    gcs.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_EXTENDED_STATUS, 4, 1)
    assert gcs.wait("SYS_STATUS").voltage_battery > 12000
    assert gcs.wait("GPS_RAW_INT").fix_type == M.GPS_FIX_TYPE_3D_FIX
    # stop them all again
    gcs.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_ALL, 0, 0)
    time.sleep(0.3)
    gcs.conn.recv_match(type="NONE", blocking=False)  # drain what was in flight
    while gcs.conn.recv_match(blocking=False) is not None:
        pass
    assert gcs.wait(["GLOBAL_POSITION_INT", "ATTITUDE", "SYS_STATUS"], timeout=1.0) is None
    # one-shot requests
    assert (
        gcs.result(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        == M.MAV_RESULT_ACCEPTED
    )
    ver = gcs.wait("AUTOPILOT_VERSION")
    assert (
        ver.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        and ver.capabilities & M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    )
    assert (
        gcs.result(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
        == M.MAV_RESULT_ACCEPTED
    )
    assert gcs.wait("HOME_POSITION").altitude == 488000
    assert gcs.result(M.MAV_CMD_REQUEST_MESSAGE, 9999) == M.MAV_RESULT_FAILED
    assert gcs.result(M.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 100000) == M.MAV_RESULT_DENIED
    assert (
        "No ap_message for mavlink id (9999)" in gcs.texts
        or gcs.wait("STATUSTEXT", lambda m: m.text == "No ap_message for mavlink id (9999)", 2.0)
        is not None
    )


def test_every_command_is_acknowledged(gcs, swarm):
    assert gcs.result(12345) == M.MAV_RESULT_UNSUPPORTED
    assert gcs.result(M.MAV_CMD_DO_FLIGHTTERMINATION, 1) == M.MAV_RESULT_UNSUPPORTED
    assert swarm.counters(0).unsupported_commands == 2
    # COMMAND_INT too
    gcs.mav.command_int_send(
        1,
        1,
        0,
        M.MAV_CMD_REQUEST_MESSAGE,
        0,
        0,
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        0,
        0,
        0,
        0,
        0,
        0,
    )
    ack = gcs.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_REQUEST_MESSAGE)
    assert (
        ack.result == M.MAV_RESULT_ACCEPTED
        and ack.target_system == 255
        and ack.target_component == 190
    )
    assert gcs.wait("EXTENDED_SYS_STATE").landed_state == M.MAV_LANDED_STATE_ON_GROUND
    # SET_MODE (the message) is acknowledged with its message id, as ArduPilot does
    gcs.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, COPTER_MODES["LOITER"])
    ack = gcs.wait("COMMAND_ACK", lambda m: m.command == M.MAVLINK_MSG_ID_SET_MODE)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert gcs.wait("HEARTBEAT", lambda m: m.custom_mode == COPTER_MODES["LOITER"]) is not None
    assert gcs.set_mode("FLIP") == M.MAV_RESULT_FAILED  # a mode the mock does not fly
    assert (
        gcs.result(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_SAFETY_ARMED, 4) == M.MAV_RESULT_DENIED
    )  # no custom flag


def test_prearm_checks_and_takeoff_rules(gcs, swarm):
    # NAV_TAKEOFF needs GUIDED and armed
    assert gcs.result(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == M.MAV_RESULT_FAILED
    # no arming in AUTO/RTL/LAND
    assert gcs.set_mode("LAND") == M.MAV_RESULT_ACCEPTED
    assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
    assert "Arm: LAND mode not armable" in gcs.texts
    # without a GPS fix: GUIDED can be selected disarmed (as in ArduCopter) but not armed
    swarm.faults(0).gps_loss(5.0 * SPEEDUP)
    assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
    assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
    assert "Arm: GPS 1: Bad fix" in gcs.texts
    swarm.faults(0).clear()
    assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
    assert (
        gcs.result(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == M.MAV_RESULT_FAILED
    )  # not armed
    assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.result(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, math.nan) == M.MAV_RESULT_FAILED
    assert gcs.result(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 8) == M.MAV_RESULT_ACCEPTED
    gcs.stream(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
    assert gcs.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 7900, 15.0) is not None
    assert swarm.state(0).alt_rel <= 8.05  # stops at the takeoff altitude
    # a second takeoff while flying fails; disarm in the air needs the force magic
    assert gcs.result(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20) == M.MAV_RESULT_FAILED
    assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_FAILED


def test_guided_goto_kinematics_and_rtl(gcs, swarm):
    gcs.stream(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
    gcs.takeoff(10.0)
    assert gcs.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 9900, 15.0) is not None
    lat, lon = offset(60.0, 30.0)
    gcs.goto(lat, lon, 20.0)
    speeds = []

    def arrived(m) -> bool:
        speeds.append(math.hypot(m.vx, m.vy) / 100.0)
        return (
            ground_m(m.lat * 1e-7, m.lon * 1e-7, lat, lon) < 0.5
            and abs(m.relative_alt - 20000) < 200
        )

    assert gcs.wait("GLOBAL_POSITION_INT", arrived, 20.0) is not None
    assert max(speeds) <= 10.0 + 1e-6  # WPNAV_SPEED 1000 cm/s (ArduCopter 4.7 default)
    assert max(speeds) > 4.0  # and it did cruise
    # AMSL frame and the deprecated non-INT synonym both work
    lat2, lon2 = offset(60.0, 0.0)
    gcs.goto(lat2, lon2, HOME[2] + 15.0, M.MAV_FRAME_GLOBAL_INT)
    assert (
        gcs.wait(
            "GLOBAL_POSITION_INT",
            lambda m: (
                ground_m(m.lat * 1e-7, m.lon * 1e-7, lat2, lon2) < 0.5 and abs(m.alt - 503000) < 200
            ),
            20.0,
        )
        is not None
    )
    gcs.goto(lat2, lon2, 12.0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT)
    assert (
        gcs.wait("GLOBAL_POSITION_INT", lambda m: abs(m.relative_alt - 12000) < 200, 20.0)
        is not None
    )
    # RTL: climbs to RTL_ALT (15 m) first, then returns, lands and disarms
    assert gcs.result(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
    peak = []
    assert (
        gcs.wait(
            "GLOBAL_POSITION_INT",
            lambda m: (
                peak.append(m.relative_alt)
                or ground_m(m.lat * 1e-7, m.lon * 1e-7, HOME[0], HOME[1]) < 1.5
            ),
            30.0,
        )
        is not None
    )
    assert max(peak) >= 14800
    hb = gcs.wait("HEARTBEAT", lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, 40.0)
    assert hb is not None and hb.custom_mode == COPTER_MODES["RTL"]
    st = swarm.state(0)
    assert st.landed and not st.armed and abs(st.alt_rel) < 0.05
    assert ground_m(st.lat, st.lon, HOME[0], HOME[1]) < 1.0


def test_do_reposition_and_land(gcs, swarm):
    gcs.takeoff(5.0)
    lat, lon = offset(20.0, -10.0)
    gcs.mav.command_int_send(
        1,
        1,
        M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        M.MAV_CMD_DO_REPOSITION,
        0,
        0,
        -1,
        M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE,
        0,
        0,
        int(lat * 1e7),
        int(lon * 1e7),
        6.0,
    )
    assert (
        gcs.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_REPOSITION).result
        == M.MAV_RESULT_ACCEPTED
    )
    deadline = time.monotonic() + 20
    while (
        time.monotonic() < deadline
        and ground_m(swarm.state(0).lat, swarm.state(0).lon, lat, lon) > 0.5
    ):
        time.sleep(0.1)
    assert ground_m(swarm.state(0).lat, swarm.state(0).lon, lat, lon) <= 0.5
    assert gcs.set_mode("LOITER") == M.MAV_RESULT_ACCEPTED
    # outside GUIDED, DO_REPOSITION without the change-mode flag is denied
    gcs.mav.command_int_send(
        1,
        1,
        M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        M.MAV_CMD_DO_REPOSITION,
        0,
        0,
        -1,
        0,
        0,
        0,
        int(lat * 1e7),
        int(lon * 1e7),
        6.0,
    )
    assert (
        gcs.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_REPOSITION).result
        == M.MAV_RESULT_DENIED
    )
    assert gcs.result(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
    hb = gcs.wait("HEARTBEAT", lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, 30.0)
    assert hb is not None and hb.custom_mode == COPTER_MODES["LAND"]
    assert ground_m(swarm.state(0).lat, swarm.state(0).lon, lat, lon) < 0.5


def test_mission_upload_download_and_auto(gcs, swarm):
    rel = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    wp1, wp2 = offset(15.0, 0.0), offset(15.0, 15.0)
    items = [
        (M.MAV_CMD_NAV_TAKEOFF, rel, 0, 0.0, 0.0, 8.0),
        (M.MAV_CMD_NAV_WAYPOINT, rel, 0, *wp1, 10.0),
        (M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_FRAME_MISSION, 1, 0.0, 0.0, 0.0),
        (M.MAV_CMD_NAV_WAYPOINT, rel, 1.0, *wp2, 10.0),
        (M.MAV_CMD_NAV_LAND, rel, 0, 0.0, 0.0, 0.0),
    ]
    assert gcs.set_mode("AUTO") == M.MAV_RESULT_FAILED  # no mission yet
    assert upload(gcs, items) == M.MAV_MISSION_ACCEPTED
    # download with MISSION_REQUEST_INT, and the deprecated MISSION_REQUEST fallback
    gcs.mav.mission_request_list_send(1, 1, 0)
    assert gcs.wait("MISSION_COUNT").count == len(items) + 1
    gcs.mav.mission_request_int_send(1, 1, 0, 0)
    home = gcs.wait("MISSION_ITEM_INT")
    assert (
        home.seq == 0 and home.x == int(round(HOME[0] * 1e7)) and home.z == pytest.approx(HOME[2])
    )
    gcs.mav.mission_request_send(1, 1, 2, 0)
    it = gcs.wait("MISSION_ITEM")
    assert it.seq == 2 and it.x == pytest.approx(wp1[0], abs=1e-6) and it.z == pytest.approx(10.0)
    gcs.mav.mission_request_int_send(1, 1, 99, 0)
    assert gcs.wait("MISSION_ACK").type == M.MAV_MISSION_INVALID_SEQUENCE
    # fly it: arm in GUIDED, switch to AUTO (ArduCopter needs the takeoff item first)
    assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
    assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.set_mode("AUTO") == M.MAV_RESULT_ACCEPTED
    reached: list[int] = []
    currents: list[int] = []

    def landed(m) -> bool:
        if m.get_type() == "MISSION_ITEM_REACHED":
            reached.append(m.seq)
        elif m.get_type() == "MISSION_CURRENT":
            currents.append(m.seq)
        return m.get_type() == "HEARTBEAT" and not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED

    assert (
        gcs.wait(["MISSION_ITEM_REACHED", "MISSION_CURRENT", "HEARTBEAT"], landed, 40.0) is not None
    )
    assert reached[:3] == [1, 2, 4]
    assert {1, 2, 3, 4, 5} <= set(currents)
    st = swarm.state(0)
    assert st.landed and ground_m(st.lat, st.lon, *wp2) < 2.0  # within WPNAV_RADIUS: LAND is "here"
    # clear
    gcs.mav.mission_clear_all_send(1, 1, 0)
    assert gcs.wait("MISSION_ACK").type == M.MAV_MISSION_ACCEPTED
    gcs.mav.mission_request_list_send(1, 1, 0)
    assert gcs.wait("MISSION_COUNT").count == 1  # home only


def test_mission_rejects_bad_items_and_float_items(gcs, swarm):
    rel = M.MAV_FRAME_GLOBAL_RELATIVE_ALT
    assert (
        upload(gcs, [(M.MAV_CMD_NAV_WAYPOINT, rel, 0, 95.0, 8.5, 10.0)], use_int=False)
        == M.MAV_MISSION_INVALID_PARAM5_X
    )
    assert (
        upload(gcs, [(M.MAV_CMD_NAV_WAYPOINT, rel, 0, 47.0, 8.5, math.nan)])
        == M.MAV_MISSION_INVALID_PARAM7
    )
    assert (
        upload(gcs, [(M.MAV_CMD_NAV_WAYPOINT, 99, 0, 47.0, 8.5, 10)])
        == M.MAV_MISSION_UNSUPPORTED_FRAME
    )
    assert swarm.counters(0).invalid_values == 3
    kinds: list[str] = []
    assert (
        upload(
            gcs,
            [(M.MAV_CMD_NAV_WAYPOINT, rel, 0, *offset(5, 5), 10.0)] * 2,
            use_int=False,
            seen=kinds,
        )
        == M.MAV_MISSION_ACCEPTED
    )
    assert kinds == [
        "MISSION_REQUEST_INT",
        "MISSION_REQUEST",
        "MISSION_REQUEST",
    ]  # falls back after a float item
    gcs.mav.mission_request_list_send(1, 1, 0)
    assert gcs.wait("MISSION_COUNT").count == 3
    # MISSION_SET_CURRENT -> MISSION_CURRENT
    gcs.mav.mission_set_current_send(1, 1, 1)
    assert gcs.wait("MISSION_CURRENT", lambda m: m.seq == 1) is not None


def test_params(gcs, swarm):
    gcs.mav.param_request_list_send(1, 1)
    seen = {}
    while (m := gcs.wait("PARAM_VALUE", timeout=2.0)) is not None:
        seen[m.param_id] = m
        if len(seen) == m.param_count:
            break
    assert {"WPNAV_SPEED", "WPNAV_SPEED_UP", "RTL_ALT", "BATT_LOW_VOLT", "SYSID_THISMAV"} <= set(
        seen
    )
    assert seen["SYSID_THISMAV"].param_value == 1 and seen["RTL_ALT"].param_value == 1500
    gcs.mav.param_set_send(1, 1, b"WPNAV_SPEED", 300.0, M.MAV_PARAM_TYPE_REAL32)
    assert gcs.wait("PARAM_VALUE", lambda m: m.param_id == "WPNAV_SPEED").param_value == 300.0
    gcs.mav.param_request_read_send(1, 1, b"RTL_ALT", -1)
    assert gcs.wait("PARAM_VALUE", lambda m: m.param_id == "RTL_ALT").param_value == 1500
    before = swarm.counters(0).invalid_values
    gcs.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32)
    gcs.mav.param_set_send(1, 1, b"WPNAV_SPEED", math.nan, M.MAV_PARAM_TYPE_REAL32)
    gcs.mav.param_set_send(1, 1, b"WPNAV_SPEED", 1e9, M.MAV_PARAM_TYPE_REAL32)
    deadline = time.monotonic() + 5
    while swarm.counters(0).invalid_values < before + 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert swarm.counters(0).invalid_values == before + 3
    # the new speed is flown
    gcs.stream(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
    gcs.takeoff(5.0)
    assert gcs.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 4900, 15.0) is not None
    gcs.goto(*offset(50.0, 0.0), 5.0)
    top = []
    gcs.wait("GLOBAL_POSITION_INT", lambda m: top.append(math.hypot(m.vx, m.vy)) and False, 2.0)
    assert 250 < max(top) <= 300


def test_hostile_input_is_counted_and_survived(gcs, swarm):
    v = swarm.endpoint(0).split(":")
    addr = (v[1], int(v[2]))
    other = mavlink.MAVLink(None, srcSystem=42, srcComponent=190)
    spoof = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(b"\x00\x01garbage that is not mavlink" * 3, addr)
        good = other.command_long_encode(
            1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
        ).pack(other)
        bad = bytearray(good)
        bad[-1] ^= 0xFF  # corrupt the CRC
        s.sendto(bytes(bad), addr)
        s.sendto(good[: len(good) // 2], addr)  # truncated frame
        # addressed to another system, and one claiming to be the autopilot itself
        s.sendto(
            other.command_long_encode(
                7, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
            ).pack(other),
            addr,
        )
        s.sendto(
            spoof.command_long_encode(
                1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
            ).pack(spoof),
            addr,
        )
    time.sleep(0.5)
    c = swarm.counters(0)
    assert c.bad_prefix >= 1 and c.bad_crc == 1 and c.bad_length >= 1
    assert c.wrong_target == 1 and c.spoofed_source == 1
    assert c.bad_other == 0  # every bad input had a proper name
    assert not swarm.state(0).armed  # none of those armed it
    # absurd targets are rejected, not flown
    gcs.takeoff(5.0)
    deadline = time.monotonic() + 10
    while swarm.state(0).alt_rel < 4.9 and time.monotonic() < deadline:
        time.sleep(0.05)
    before = swarm.counters(0).invalid_values
    gcs.goto(91.0, HOME[1], 10.0)
    gcs.goto(HOME[0], 200.0, 10.0)
    gcs.goto(HOME[0], HOME[1], math.nan)
    gcs.goto(HOME[0], HOME[1], 1e7)
    gcs.goto(HOME[0] + 5.0, HOME[1], 10.0)  # 550 km away
    gcs.mav.set_position_target_global_int_send(
        0,
        1,
        1,
        M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        0b110111000111,
        0,
        0,
        0,
        math.nan,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
    )
    assert gcs.result(M.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, 123.0, 8.5, 10) == M.MAV_RESULT_DENIED
    deadline = time.monotonic() + 5
    while swarm.counters(0).invalid_values < before + 7 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert swarm.counters(0).invalid_values == before + 7
    st = swarm.state(0)
    assert ground_m(st.lat, st.lon, HOME[0], HOME[1]) < 0.5 and abs(st.alt_rel - 5.0) < 0.2
    # still answering
    assert (
        gcs.result(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
        == M.MAV_RESULT_ACCEPTED
    )


def test_mavlink1_input_is_understood_and_answered_in_mavlink2(swarm):
    from pymavlink.dialects.v10 import ardupilotmega as v1

    old = v1.MAVLink(None, srcSystem=250, srcComponent=190)
    host, port = swarm.endpoint(0).split(":")[1:]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(5.0)
        s.sendto(
            old.command_long_encode(
                1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0
            ).pack(old),
            (host, int(port)),
        )
        parser = mavlink.MAVLink(None)
        deadline = time.monotonic() + 5.0
        ack = None
        while ack is None and time.monotonic() < deadline:
            data = s.recv(2048)
            assert data[0] == 0xFD  # MAVLink 2, like SERIALn_PROTOCOL = 2
            ack = next(
                (m for m in parser.parse_buffer(data) or [] if m.get_type() == "COMMAND_ACK"), None
            )
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED and ack.target_system == 250


def test_several_clients_and_vehicles(swarm):
    a = Client(swarm.endpoint(0))
    b = Client(swarm.endpoint(0), sysid=254)
    t = Client(swarm.endpoint(0, "tcp"), sysid=253)
    other = Client(swarm.endpoint(1, "tcp"), target=2)
    try:
        for c in (a, b, t):
            assert c.wait("HEARTBEAT") is not None
        assert other.wait("HEARTBEAT") is not None
        # a reply goes to the one who asked; a state change is seen by all
        assert b.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
        for c in (a, t):
            assert (
                c.wait("HEARTBEAT", lambda m: m.custom_mode == COPTER_MODES["GUIDED"]) is not None
            )
        assert other.wait("HEARTBEAT").custom_mode == COPTER_MODES["STABILIZE"]
        # stream rates are per client (one MAVLink channel each): a's request is a's alone
        a.stream(M.MAVLINK_MSG_ID_ATTITUDE, 10)
        assert a.wait("ATTITUDE") is not None
        assert t.wait("ATTITUDE", timeout=1.0) is None and b.wait("ATTITUDE", timeout=0.5) is None
        assert {v.sysid for v in swarm.vehicles} == {1, 2}
        assert len({v.udp_port for v in swarm.vehicles} | {v.tcp_port for v in swarm.vehicles}) == 4
        # commands for vehicle 2 sent to vehicle 1's port are not obeyed there
        a.mav.command_long_send(
            2, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, COPTER_MODES["LAND"], 0, 0, 0, 0, 0
        )
        time.sleep(0.3)
        assert swarm.state(0).mode == "GUIDED" and swarm.state(1).mode == "STABILIZE"
        assert swarm.counters(0).wrong_target >= 1
    finally:
        for c in (a, b, t, other):
            c.close()


def test_fixed_base_port_and_tlog(tmp_path):
    with socket.socket() as probe:  # a free base port, ArduPilot SITL-style 10 apart per vehicle
        probe.bind(("127.0.0.1", 0))
        base = probe.getsockname()[1]
    base = min(base, 60000)
    try:
        swarm = MockSwarm(
            count=2, home=HOME, speedup=SPEEDUP, base_port=base, tlog_dir=str(tmp_path)
        ).start()
    except OSError:
        pytest.skip("the probed ports were taken meanwhile")
    try:
        assert [(v.udp_port, v.tcp_port) for v in swarm.vehicles] == [
            (base, base + 1),
            (base + 10, base + 11),
        ]
        c = Client(f"udpout:127.0.0.1:{base + 10}", target=2)
        c.stream(M.MAVLINK_MSG_ID_ATTITUDE, 10)
        assert c.wait("ATTITUDE") is not None
        c.close()
    finally:
        swarm.stop()
    log = mavutil.mavlink_connection(str(tmp_path / "vehicle_2.tlog"))
    types = []
    while (m := log.recv_match()) is not None:
        types.append((m.get_type(), m.get_srcSystem()))
    assert ("HEARTBEAT", 2) in types and ("ATTITUDE", 2) in types and ("COMMAND_LONG", 255) in types
    assert log.recv_match() is None


def test_signing(swarm_signed):
    swarm, key = swarm_signed
    signed = Client(swarm.endpoint(0), key=key)
    unsigned = Client(swarm.endpoint(0), sysid=254)
    wrong = Client(swarm.endpoint(0), key=bytes(32), sysid=253)
    try:
        assert signed.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
        assert signed.conn.mav.signing.goodsig_count > 0  # telemetry is signed with the key
        assert unsigned.set_mode("LOITER", timeout=1.0) is None  # rejected, no answer
        assert wrong.set_mode("LOITER", timeout=1.0) is None
        assert swarm.state(0).mode == "GUIDED"
        assert swarm.counters(0).bad_signature >= 4  # their heartbeats and commands
        # the other vehicle has no key and answers anyone
        plain = Client(swarm.endpoint(1), target=2, sysid=252)
        assert plain.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
        plain.close()
    finally:
        for c in (signed, unsigned, wrong):
            c.close()


@pytest.fixture
def swarm_signed():
    key = bytes(range(32))
    s = MockSwarm(count=2, home=HOME, speedup=SPEEDUP, signing_keys=[key, None]).start()
    yield s, key
    s.stop()
    assert s.errors == 0


def test_auto_disarm_on_the_ground(gcs, swarm):
    assert gcs.set_mode("GUIDED") == M.MAV_RESULT_ACCEPTED
    assert gcs.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    t0 = swarm.sim_time()
    hb = gcs.wait("HEARTBEAT", lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, 10.0)
    assert hb is not None and swarm.sim_time() - t0 >= 10.0  # DISARM_DELAY, simulated seconds
