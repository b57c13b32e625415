"""Unit tests of the mock autopilot's parts: kinematics, parameters, streams, parser
robustness (hypothesis), mission item validation, and the CLI's argument errors."""

from __future__ import annotations

import math
import random
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as M

from sitl_harness.autopilot.faults import Faults
from sitl_harness.autopilot.kinematics import Limits, LocalFrame, PointMass
from sitl_harness.autopilot.link import Counters, Link
from sitl_harness.autopilot.mission import MissionItem
from sitl_harness.autopilot.params import Params
from sitl_harness.autopilot.telemetry import Streams
from sitl_harness.mock_autopilot import MockSwarm
from swarm_companion.cli import main as cli_main

ROOT = Path(__file__).resolve().parents[2]


def fly(pm: PointMass, target, limits: Limits, dt: float = 0.02, steps: int = 5000):
    speeds, accels = [], []
    for _ in range(steps):
        v0 = (pm.vn, pm.ve, pm.vd)
        pm.step(dt, limits, target=target)
        speeds.append((math.hypot(pm.vn, pm.ve), pm.vd))
        accels.append((math.hypot(pm.vn - v0[0], pm.ve - v0[1]) / dt, abs(pm.vd - v0[2]) / dt))
    return speeds, accels


@pytest.mark.parametrize("dt", [0.02, 0.05])
def test_point_mass_respects_limits_and_stops_on_target(dt):
    lim = Limits(speed_xy=5.0, speed_up=2.5, speed_down=1.5, accel_xy=2.5, accel_z=2.5)
    pm = PointMass()
    speeds, accels = fly(pm, (80.0, -60.0, -20.0), lim, dt, int(60 / dt))
    assert max(s for s, _ in speeds) <= 5.0 + 1e-9
    assert max(s for s, _ in speeds) > 4.99  # it does reach cruise speed over 100 m
    assert min(vd for _, vd in speeds) >= -2.5 - 1e-9  # climb limit (NED: up is negative)
    assert max(a for a, _ in accels) <= 2.5 + 1e-6 and max(a for _, a in accels) <= 2.5 + 1e-6
    assert math.dist((pm.n, pm.e, pm.d), (80.0, -60.0, -20.0)) < 0.01
    assert math.hypot(pm.vn, pm.ve, pm.vd) < 0.01
    speeds, _ = fly(pm, (80.0, -60.0, -2.0), lim, dt, int(30 / dt))
    assert max(vd for _, vd in speeds) <= 1.5 + 1e-9  # descent limit
    assert abs(pm.d + 2.0) < 0.01


def test_point_mass_attitude_and_ground():
    pm = PointMass(d=-10.0)
    pm.step(0.02, Limits(), target=(100.0, 0.0, -10.0))
    assert pm.pitch < 0  # nose down to accelerate north
    assert abs(pm.roll) < 1e-9
    pm2 = PointMass()
    pm2.step(0.1, Limits(), target=(0.0, 0.0, 5.0))  # below the ground: it stays on it
    assert pm2.d == 0.0
    pm3 = PointMass()
    pm3.step(0.1, Limits(), target=(10.0, 10.0, 0.0), on_ground=True)
    assert (pm3.n, pm3.e) == (0.0, 0.0)


def test_local_frame_round_trip():
    f = LocalFrame(47.397742, 8.545594, 488.0)
    lat, lon = f.to_latlon(123.4, -56.7)
    n, e = f.to_ne(lat, lon)
    assert n == pytest.approx(123.4, abs=1e-6) and e == pytest.approx(-56.7, abs=1e-6)
    assert f.to_latlon(math.pi / 180 * 6378137.0, 0.0)[0] == pytest.approx(
        48.397742
    )  # 1 degree of latitude


def test_params_types_ranges_and_overrides():
    p = Params({"WPNAV_SPEED": 800})
    assert p["WPNAV_SPEED"] == 800 and p["RTL_ALT"] == 1500
    assert (
        not p.set("WPNAV_SPEED", math.nan)
        and not p.set("WPNAV_SPEED", 1e9)
        and not p.set("NOPE", 1)
    )
    assert p.set("RTL_ALT", 2000.4) and p["RTL_ALT"] == 2000  # integer parameter
    assert (
        p.type_of("RTL_ALT") == M.MAV_PARAM_TYPE_INT32
        and p.type_of("WPNAV_SPEED") == M.MAV_PARAM_TYPE_REAL32
    )
    with pytest.raises(ValueError):
        Params({"WPNAV_SPEED": -1})


def test_streams_schedule():
    s = Streams()
    assert s.due(0.0) == [M.MAVLINK_MSG_ID_HEARTBEAT]
    s.set_interval(M.MAVLINK_MSG_ID_ATTITUDE, 0.1)
    sent = sum(M.MAVLINK_MSG_ID_ATTITUDE in s.due(t * 0.02) for t in range(1, 501))  # 10 s at 50 Hz
    assert 99 <= sent <= 101
    assert s.interval_us(M.MAVLINK_MSG_ID_ATTITUDE) == 100000
    s.set_interval(M.MAVLINK_MSG_ID_ATTITUDE, None)
    assert s.interval_us(
        M.MAVLINK_MSG_ID_ATTITUDE
    ) == -1 and M.MAVLINK_MSG_ID_ATTITUDE not in s.due(20.0)


def test_mission_item_validation():
    rel = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    ok = MissionItem(1, rel, M.MAV_CMD_NAV_WAYPOINT, x=473977420, y=85455940, z=10.0)
    assert ok.validate() == M.MAV_MISSION_ACCEPTED
    assert (
        MissionItem(1, rel, M.MAV_CMD_NAV_WAYPOINT, x=910000000, y=0, z=1).validate()
        == M.MAV_MISSION_INVALID_PARAM5_X
    )
    assert (
        MissionItem(1, rel, M.MAV_CMD_NAV_WAYPOINT, x=0, y=1810000000, z=1).validate()
        == M.MAV_MISSION_INVALID_PARAM6_Y
    )
    assert (
        MissionItem(1, rel, M.MAV_CMD_NAV_WAYPOINT, z=math.inf).validate()
        == M.MAV_MISSION_INVALID_PARAM7
    )
    assert MissionItem(1, 77, M.MAV_CMD_NAV_WAYPOINT).validate() == M.MAV_MISSION_UNSUPPORTED_FRAME
    # DO_ commands carry no position: their x/y are not checked
    assert (
        MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, x=2**31 - 1).validate()
        == M.MAV_MISSION_ACCEPTED
    )


class _Clock:
    t = 0.0

    def __call__(self) -> float:
        return self.t


@settings(max_examples=200, deadline=None)
@given(chunks=st.lists(st.binary(min_size=0, max_size=300), min_size=1, max_size=8))
def test_link_parser_survives_any_bytes(chunks):
    """Random datagrams (and valid frames mixed in) never raise, and good frames still parse."""
    counters = Counters()
    link = Link(1, Faults(_Clock(), threading.RLock()), counters)
    try:
        peer_mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
        good = M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(peer_mav)
        from sitl_harness.autopilot.link import Peer

        peer = Peer("udp", ("127.0.0.1", 9), link._new_parser())
        for chunk in chunks:
            link._receive(peer, chunk, 0.0, datagram=True)
            link._receive(peer, good, 0.0, datagram=True)
        got = list(link.received(0.0))
        assert sum(m.get_type() == "HEARTBEAT" for m, _ in got) >= len(
            chunks
        )  # every good one, despite the junk
    finally:
        link.close()


def test_link_parser_stream_mode_resyncs():
    """On TCP (a byte stream) garbage between frames costs nothing but the garbage."""
    link = Link(1, Faults(_Clock(), threading.RLock()), Counters())
    try:
        from sitl_harness.autopilot.link import Peer

        mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
        frames = [M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav) for _ in range(20)]
        rng = random.Random(3)
        junk = b"".join(
            bytes(rng.choice(b"abcxyz\x00\x01") for _ in range(rng.randrange(1, 30))) + f
            for f in frames
        )
        peer = Peer("tcp", ("127.0.0.1", 9), link._new_parser())
        for i in range(0, len(junk), 7):  # arbitrary segmentation
            link._receive(peer, junk[i : i + 7], 0.0, datagram=False)
        assert sum(1 for _ in link.received(0.0)) == 20
        assert link.counters.bad_prefix > 0
    finally:
        link.close()


def test_swarm_argument_errors():
    with pytest.raises(ValueError):
        MockSwarm(count=0)
    with pytest.raises(ValueError):
        MockSwarm(count=2, signing_keys=[b"short", None])
    with pytest.raises(ValueError):
        MockSwarm(count=1, speedup=math.nan)
    with pytest.raises(ValueError):
        MockSwarm(count=1, home=(95.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        MockSwarm(count=1, params={"RTL_ALT": -5})


@pytest.mark.parametrize(
    "argv",
    [
        ["--count", "0"],
        ["--home", "1,2"],
        ["--signing-key", "abcd"],
        ["--param", "WPNAV_SPEED"],
        ["--param", "NOPE=1"],
        ["--base-port", "80"],
    ],
)
def test_cli_bad_arguments_exit_2(argv, capsys):
    assert cli_main(["harness", "autopilots", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("swarm-companion: error:")


@pytest.mark.timeout(60)
def test_cli_prints_endpoints_and_stops_on_ctrl_c():
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "swarm_companion.cli",
            "--log-level",
            "WARNING",
            "harness",
            "autopilots",
            "--count",
            "2",
            "--speedup",
            "5",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        lines = [proc.stdout.readline() for _ in range(3)]
        assert "2 mock ArduCopter(s)" in lines[0]
        assert (
            lines[1].split()[:2] == ["sysid", "1"]
            and "udpout:127.0.0.1:" in lines[1]
            and "tcp:127.0.0.1:" in lines[1]
        )
        assert lines[2].split()[:2] == ["sysid", "2"]
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


_floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=32),
    st.sampled_from([0.0, 1.0, -1.0, 4.0, 2989.0, 21196.0, 1e6, 33.0, 148.0]),
)
_ints32 = st.integers(-(2**31), 2**31 - 1)
_u8, _u16 = st.integers(0, 255), st.integers(0, 65535)
_commands = st.one_of(
    st.sampled_from([400, 176, 22, 20, 21, 192, 178, 511, 510, 512, 520, 224, 300, 179]), _u16
)


def _messages(mav: M.MAVLink):
    target = st.sampled_from([0, 1])
    return st.one_of(
        st.builds(lambda c, *p: mav.command_long_encode(1, 1, c, 0, *p), _commands, *[_floats] * 7),
        st.builds(
            lambda c, f, p1, p2, p3, p4, x, y, z: mav.command_int_encode(
                1, 1, f, c, 0, 0, p1, p2, p3, p4, x, y, z
            ),
            _commands,
            _u8,
            _floats,
            _floats,
            _floats,
            _floats,
            _ints32,
            _ints32,
            _floats,
        ),
        st.builds(
            lambda f, m, la, lo, a, vx, vy, vz: mav.set_position_target_global_int_encode(
                0, 1, 1, f, m, la, lo, a, vx, vy, vz, 0, 0, 0, 0, 0
            ),
            _u8,
            _u16,
            _ints32,
            _ints32,
            _floats,
            _floats,
            _floats,
            _floats,
        ),
        st.builds(lambda b, c: mav.set_mode_encode(1, b, c), _u8, st.integers(0, 2**32 - 1)),
        st.builds(lambda i, r, s: mav.request_data_stream_encode(1, 1, i, r, s), _u8, _u16, _u8),
        st.builds(
            lambda n, v: mav.param_set_encode(1, 1, n, v, 9),
            st.sampled_from([b"WPNAV_SPEED", b"RTL_ALT", b"X", b"\xff\xfe"]),
            _floats,
        ),
        st.builds(
            lambda n, i: mav.param_request_read_encode(1, 1, n, i),
            st.sampled_from([b"RTL_ALT", b"", b"NOPE"]),
            st.integers(-32768, 32767),
        ),
        st.builds(lambda t: mav.param_request_list_encode(1, t), target),
        st.builds(lambda n, t: mav.mission_count_encode(1, 1, n, t), _u16, _u8),
        st.builds(
            lambda s, f, c, p1, x, y, z: mav.mission_item_int_encode(
                1, 1, s, f, c, 0, 1, p1, 0, 0, 0, x, y, z, 0
            ),
            st.integers(0, 5),
            _u8,
            _commands,
            _floats,
            _ints32,
            _ints32,
            _floats,
        ),
        st.builds(
            lambda s, f, c, x, y, z: mav.mission_item_encode(
                1, 1, s, f, c, 0, 1, 0, 0, 0, 0, x, y, z, 0
            ),
            st.integers(0, 5),
            _u8,
            _commands,
            _floats,
            _floats,
            _floats,
        ),
        st.builds(lambda s, t: mav.mission_request_int_encode(1, 1, s, t), _u16, _u8),
        st.builds(lambda s: mav.mission_request_encode(1, 1, s, 0), _u16),
        st.builds(lambda s: mav.mission_set_current_encode(1, 1, s), _u16),
        st.builds(lambda t: mav.mission_clear_all_encode(1, 1, t), _u8),
        st.builds(lambda t: mav.mission_request_list_encode(1, 1, t), _u8),
        st.builds(
            lambda a, b: mav.timesync_encode(a, b),
            st.integers(-(2**63), 2**63 - 1),
            st.integers(-(2**63), 2**63 - 1),
        ),
    )


_GCS = M.MAVLink(None, srcSystem=255, srcComponent=190)


@settings(max_examples=300, deadline=None)
@given(msgs=st.lists(_messages(_GCS), min_size=1, max_size=25), flying=st.booleans())
def test_any_sequence_of_wellformed_messages_never_breaks_a_vehicle(msgs, flying):
    """Random field values in every message type the vehicle handles: no exception, ever."""
    from sitl_harness.autopilot.link import Peer
    from sitl_harness.autopilot.vehicle import MockVehicle

    clock = _Clock()
    v = MockVehicle(
        1, (47.397742, 8.545594, 488.0), clock, threading.RLock(), params={"DISARM_DELAY": 0}
    )
    try:
        peer = Peer("udp", ("127.0.0.1", 9), v.link._new_parser())
        if flying:  # half the cases start in the air, in GUIDED
            assert v.set_mode(4) and v.arm()[0]
            v.takeoff(10.0)
            for k in range(1, 30):
                v.step(k * 0.5)
            clock.t = 15.0
        for msg in msgs:
            # over the wire and back, so field values are what a real packet can carry
            wire = M.MAVLink(None)
            wire.robust_parsing = True
            (decoded,) = wire.parse_buffer(msg.pack(_GCS))
            v.handle(decoded, peer)
            clock.t += 0.5
            v.step(clock.t)
        for k in range(1, 200):  # and let it fly whatever it was told
            v.step(clock.t + k * 0.5)
        assert v.counters.bad_other == 0
        st_ = v.state()
        assert all(
            math.isfinite(x)
            for x in (st_.lat, st_.lon, st_.alt_rel, st_.vn, st_.ve, st_.vd, st_.yaw)
        )
        assert -90 <= st_.lat <= 90 and st_.alt_rel >= -0.01
    finally:
        v.link.close()
