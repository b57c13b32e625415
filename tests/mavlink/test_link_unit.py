"""The autopilot link against a tiny scripted pymavlink peer (not a vehicle simulation).

The peer answers exactly what each test scripts, so these tests pin the link's own
behaviour: connection strings, retries and the confirmation field, rejection names,
timeouts, link loss, hostile bytes, PX4 encodings, signing, validation of targets.
"""

from __future__ import annotations

import asyncio
import math
import random
import socket
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.autopilot import (
    CommandRejected,
    CommandTimeout,
    LinkConfig,
    LinkLost,
    NotConnected,
    WrongMode,
    connect,
    connection,
    flavours,
    signing,
)
from companion.errors import ConfigError

pytestmark = pytest.mark.timeout(30)

KEY = bytes(range(32))
LAT, LON = 47.3977419, 8.5455938


class Peer:
    """A scripted MAVLink 2 peer on a loopback UDP port (the link connects with udpout:)."""

    def __init__(
        self,
        sysid: int = 7,
        *,
        custom_mode: int = 4,
        autopilot: int = 3,
        signing_key: bytes | None = None,
    ):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.port = self.sock.getsockname()[1]
        self.sysid = sysid
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.rx = mavlink.MAVLink(None)
        if signing_key is not None:
            for m in (self.mav, self.rx):
                m.signing.secret_key = signing_key
                m.signing.timestamp = int((time.time() - 1420070400) * 1e5)
            self.mav.signing.sign_outgoing = True
        self.custom_mode = custom_mode
        self.autopilot = autopilot
        self.armed = False
        self.heartbeats = True
        self.received: list = []
        self.bad = 0
        self.addr = None
        self.on_command = lambda msg: 0  # -> MAV_RESULT, or None for silence
        self.on_message = lambda msg: None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @property
    def url(self) -> str:
        return f"udpout:127.0.0.1:{self.port}"

    def __enter__(self) -> Peer:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()

    def send(self, msg, mav=None) -> None:
        if self.addr is not None:
            self.sock.sendto(msg.pack(mav or self.mav), self.addr)

    def raw(self, data: bytes) -> None:
        if self.addr is not None:
            self.sock.sendto(data, self.addr)

    def of_type(self, mtype: str) -> list:
        return [m for m in self.received if m.get_type() == mtype]

    def _run(self) -> None:
        last_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.heartbeats and now - last_hb > 0.2:
                last_hb = now
                self.send(
                    mavlink.MAVLink_heartbeat_message(
                        2, self.autopilot, 1 | (128 if self.armed else 0), self.custom_mode, 4, 3
                    )
                )
                self.send(
                    mavlink.MAVLink_global_position_int_message(
                        0, int(LAT * 1e7), int(LON * 1e7), 500_000, 10_000, 0, 0, 0, 0
                    )
                )
            try:
                data, addr = self.sock.recvfrom(4096)
            except (TimeoutError, OSError):
                continue
            self.addr = addr
            try:
                msgs = self.rx.parse_buffer(data) or []
            except mavlink.MAVError:
                self.bad += 1
                continue
            for msg in msgs:
                self.received.append(msg)
                self.on_message(msg)
                if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT"):
                    result = self.on_command(msg)
                    if result is not None:
                        self.send(
                            mavlink.MAVLink_command_ack_message(
                                msg.command,
                                result,
                                0,
                                0,
                                msg.get_srcSystem(),
                                msg.get_srcComponent(),
                            )
                        )


async def open_link(peer: Peer, **kw):
    kw.setdefault("connect_timeout", 5.0)
    kw.setdefault("command_timeout", 0.3)
    return await connect(peer.url, **kw)


# ------------------------------------------------------------------ connection strings


@pytest.mark.parametrize(
    "url,kind,host,port",
    [
        ("udpin:0.0.0.0:14550", "udpin", "0.0.0.0", 14550),
        ("udp::14550", "udpin", "0.0.0.0", 14550),
        ("udpout:127.0.0.1:14551", "udpout", "127.0.0.1", 14551),
        ("tcp:localhost:5760", "tcp", "localhost", 5760),
        ("tcpin:0.0.0.0:5762", "tcpin", "0.0.0.0", 5762),
    ],
)
def test_parse_network_urls(url, kind, host, port):
    spec = connection.parse(url)
    assert (spec.kind, spec.host, spec.port) == (kind, host, port)


def test_parse_serial_and_mavsdk_urls():
    spec = connection.parse("/dev/ttyUSB0,57600")
    assert (spec.kind, spec.device, spec.baud) == ("serial", "/dev/ttyUSB0", 57600)
    assert connection.parse("/dev/ttyACM0:921600").baud == 921600
    assert connection.parse("/dev/ttyACM0").baud == 115200
    assert spec.mavsdk_url == "serial:///dev/ttyUSB0:57600"
    assert connection.parse("tcp:127.0.0.1:5760").mavsdk_url == "tcpout://127.0.0.1:5760"
    assert connection.parse("udpin:0.0.0.0:14540").mavsdk_url == "udpin://0.0.0.0:14540"


@pytest.mark.parametrize(
    "bad",
    [
        "",
        "udpout:127.0.0.1",
        "udpout:127.0.0.1:99999",
        "tcp::5760",
        "http://x:1",
        "/dev/ttyUSB0,12345",
        "udpin:host:port",
    ],
)
def test_parse_rejects_malformed(bad):
    with pytest.raises(ValueError):
        connection.parse(bad)


def test_link_config_validation():
    cfg = LinkConfig.from_mapping(
        {"url": "tcp:127.0.0.1:5760", "flavour": "px4", "signing_key": KEY.hex()}
    )
    assert cfg.flavour == "px4" and cfg.signing_key == KEY.hex()
    for bad in (
        {"url": "nonsense"},
        {"flavour": "inav"},
        {"signing_key": "abc"},
        {"command_timeout": -1},
        {"colour": "red"},
        {"backend": "grpc"},
    ):
        with pytest.raises(ConfigError):
            LinkConfig.from_mapping(bad)


def test_signing_keys():
    assert signing.parse_key(KEY.hex()) == KEY
    assert signing.parse_key(KEY) == KEY
    assert len(signing.key_from_passphrase("swarm")) == 32
    assert signing.key_from_config({"signing_key": ""}) is None
    with pytest.raises(ValueError):
        signing.parse_key(b"short")
    with pytest.raises(ValueError):
        signing.parse_key("zz" * 32)


# ----------------------------------------------------------------------------- flavours


def test_flavour_mode_tables():
    ap = flavours.ARDUPILOT
    assert (
        ap.mode_name(4) == "GUIDED" and ap.mode_name(6) == "RTL" and ap.mode_name(99) == "MODE(99)"
    )
    assert ap.set_mode_params("guided") == (1.0, 4.0, 0.0)
    assert ap.resolve("hold") == "LOITER"
    px4 = flavours.PX4
    hold = (4 << 16) | (3 << 24)
    assert px4.mode_name(hold) == "AUTO.LOITER" and px4.resolve("GUIDED") == "AUTO.LOITER"
    assert px4.set_mode_params("RTL") == (1.0, 4.0, 5.0)
    assert px4.set_mode_params("POSCTL") == (1.0, 3.0, 0.0)
    with pytest.raises(ValueError):
        ap.resolve("WARP")
    with pytest.raises(ValueError):
        flavours.get("inav")


# ------------------------------------------------------------------------------ the link


async def test_identity_heartbeat_and_telemetry():
    with Peer() as peer:
        ap = await open_link(peer)
        try:
            assert ap.sysid == 7 and ap.link_ok and ap.heartbeat_age < 1.0
            t = await ap.wait_for(lambda t: t.has_position, 2.0)
            assert t.lat == pytest.approx(LAT) and t.alt_rel == pytest.approx(10.0)
            assert t.mode == "GUIDED" and not t.armed and t.stamp <= time.monotonic()
            await asyncio.sleep(1.2)
            hbs = [m for m in peer.of_type("HEARTBEAT")]
            assert hbs, "the companion sends heartbeats"
            hb = hbs[-1]
            assert hb.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
            assert hb.get_srcComponent() == mavlink.MAV_COMP_ID_ONBOARD_COMPUTER == 191
            assert hb.get_srcSystem() == 7
            # streams were requested by SET_MESSAGE_INTERVAL
            intervals = {
                int(m.param1): m.param2
                for m in peer.of_type("COMMAND_LONG")
                if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
            }
            assert intervals[33] == pytest.approx(1e5) and 30 in intervals and 87 in intervals
        finally:
            await ap.close()


async def test_telemetry_updates_yields_fresh_immutable_snapshots():
    import dataclasses

    with Peer() as peer:
        ap = await open_link(peer)
        try:
            seen = []
            async for snap in ap.telemetry_updates():
                seen.append(snap)
                if len(seen) == 4:
                    break
            stamps = [s.stamp for s in seen]
            assert stamps == sorted(stamps) and len(set(map(id, seen))) == 4
            with pytest.raises(dataclasses.FrozenInstanceError):
                seen[0].lat = 0.0
            assert ap.telemetry.stamp >= seen[-1].stamp
        finally:
            await ap.close()


async def test_stream_fallback_to_request_data_stream():
    with Peer() as peer:
        peer.on_command = lambda m: 3 if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL else 0
        ap = await open_link(peer)
        try:
            await asyncio.sleep(0.2)
            assert {m.req_stream_id for m in peer.of_type("REQUEST_DATA_STREAM")} >= {2, 6, 10}
        finally:
            await ap.close()


async def test_retry_increments_confirmation_then_accepts():
    with Peer() as peer:
        ap = await open_link(peer)
        seen = []

        def answer(m):
            if m.command != mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                return 0
            seen.append(m.confirmation)
            return 0 if len(seen) == 3 else None  # silent twice, then ACCEPTED

        peer.on_command = answer
        try:
            res = await ap.rtl()
            assert res.result_name == "MAV_RESULT_ACCEPTED" and res.attempts == 3
            assert seen == [0, 1, 2]
            assert res.name == "MAV_CMD_NAV_RETURN_TO_LAUNCH" and res.rtt_s >= 0
        finally:
            await ap.close()


async def test_rejection_and_timeout_errors():
    with Peer() as peer:
        ap = await open_link(peer, command_retries=1)
        try:
            peer.on_command = lambda m: 2 if m.command == mavlink.MAV_CMD_NAV_LAND else None
            with pytest.raises(CommandRejected) as info:
                await ap.land()
            assert info.value.result_name == "MAV_RESULT_DENIED"
            assert "MAV_CMD_NAV_LAND" in str(info.value)
            with pytest.raises(CommandTimeout) as tinfo:
                await ap.rtl()
            assert tinfo.value.attempts == 2
            assert len([m for m in peer.of_type("COMMAND_LONG") if m.command == 20]) == 2
        finally:
            await ap.close()


async def test_acks_from_another_system_or_for_another_target_do_not_count():
    with Peer() as peer:
        ap = await open_link(peer, command_retries=1)
        other = mavlink.MAVLink(None, srcSystem=99, srcComponent=1)

        def answer(m):
            if m.command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                peer.send(mavlink.MAVLink_command_ack_message(20, 0, 0, 0, 7, 191), mav=other)
                peer.send(mavlink.MAVLink_command_ack_message(20, 0, 0, 0, 200, 190))  # not for us
                return None
            return 0

        peer.on_command = answer
        try:
            with pytest.raises(CommandTimeout):
                await ap.rtl()
            assert ap.stats.foreign >= 2
        finally:
            await ap.close()


async def test_in_progress_extends_the_wait():
    with Peer() as peer:
        ap = await open_link(peer)

        def answer(m):
            if m.command == mavlink.MAV_CMD_NAV_TAKEOFF:

                def later():
                    time.sleep(0.5)  # longer than the 0.3 s command timeout
                    peer.send(mavlink.MAVLink_command_ack_message(m.command, 0, 0, 0, 7, 191))

                threading.Thread(target=later, daemon=True).start()
                return 5  # MAV_RESULT_IN_PROGRESS
            return 0

        peer.on_command = answer
        try:
            res = await ap.takeoff(10.0)
            assert res.attempts == 1 and res.result_name == "MAV_RESULT_ACCEPTED"
            assert (
                len([m for m in peer.of_type("COMMAND_LONG") if m.command == 22]) == 1
            )  # no resend
        finally:
            await ap.close()


async def test_set_mode_waits_for_the_heartbeat():
    with Peer(custom_mode=0) as peer:
        ap = await open_link(peer)

        def answer(m):
            if m.command == mavlink.MAV_CMD_DO_SET_MODE:
                peer.custom_mode = int(m.param2)
            if m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                peer.armed = m.param1 == 1
            return 0

        peer.on_command = answer
        try:
            assert ap.telemetry.mode == "STABILIZE"
            with pytest.raises(WrongMode):
                await ap.goto(LAT, LON, 10)
            await ap.set_mode("guided")
            assert ap.telemetry.mode == "GUIDED"
            await ap.arm()
            assert ap.telemetry.armed
        finally:
            await ap.close()


async def test_goto_confirmed_by_position_target_echo():
    with Peer() as peer:
        ap = await open_link(peer)
        target = {}

        def on_msg(m):
            if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT":
                target.update(
                    lat=m.lat_int,
                    lon=m.lon_int,
                    alt=m.alt,
                    frame=m.coordinate_frame,
                    mask=m.type_mask,
                )
            if (
                m.get_type() == "COMMAND_LONG"
                and m.command == 512
                and int(m.param1) == 87
                and target
            ):
                peer.send(
                    mavlink.MAVLink_position_target_global_int_message(
                        0,
                        6,
                        target["mask"],
                        target["lat"],
                        target["lon"],
                        target["alt"],
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                    )
                )

        peer.on_message = on_msg
        try:
            res = await ap.goto(LAT + 0.001, LON, 25.0)
            assert res.confirmed and res.how == "position_target_echo" and res.rtt_s is not None
            assert target["frame"] == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
            assert target["lat"] == round((LAT + 0.001) * 1e7) and target["alt"] == pytest.approx(
                25.0
            )
            assert target["mask"] & 0b111 == 0 and target["mask"] & 0b111111000 == 0b111111000
        finally:
            await ap.close()


async def test_goto_unconfirmed_when_no_echo():
    with Peer() as peer:
        ap = await open_link(peer)
        try:
            first = await ap.goto(LAT, LON + 0.001, 20.0)
            assert not first.confirmed and first.how == "sent"
            second = await ap.goto(LAT, LON + 0.002, 20.0)
            assert second.how == "sent" and second.attempts == 1
            await asyncio.sleep(0.1)
            assert len(peer.of_type("SET_POSITION_TARGET_GLOBAL_INT")) == 2
            echo_requests = [
                m for m in peer.of_type("COMMAND_LONG") if m.command == 512 and int(m.param1) == 87
            ]
            assert len(echo_requests) == 1  # asked once; the second goto no longer waits for one
        finally:
            await ap.close()


@pytest.mark.parametrize(
    "lat,lon,alt",
    [
        (math.nan, LON, 10),
        (LAT, math.inf, 10),
        (91.0, LON, 10),
        (LAT, -180.5, 10),
        (LAT, LON, -5.0),
        (LAT, LON, 1e6),
        (LAT, LON, math.nan),
    ],
)
async def test_goto_rejects_bad_targets_before_sending(lat, lon, alt):
    with Peer() as peer:
        ap = await open_link(peer)
        try:
            with pytest.raises(ValueError):
                await ap.goto(lat, lon, alt)
            with pytest.raises(ValueError):
                await ap.upload_mission([(LAT, LON, 10.0), (lat, lon, alt)])
            assert not peer.of_type("SET_POSITION_TARGET_GLOBAL_INT")
            assert not peer.of_type("MISSION_COUNT")
        finally:
            await ap.close()


async def test_px4_flavour_encodings():
    hold = (4 << 16) | (3 << 24)
    with Peer(custom_mode=hold, autopilot=mavlink.MAV_AUTOPILOT_PX4) as peer:
        peer.on_message = lambda m: (
            m.get_type() == "COMMAND_LONG"
            and m.command == 512
            and int(m.param1) == 242
            and peer.send(
                mavlink.MAVLink_home_position_message(
                    int(LAT * 1e7), int(LON * 1e7), 488_000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0
                )
            )
        )
        ap = await open_link(peer, flavour="px4")
        try:
            await ap.wait_for(lambda t: t.home is not None, 2.0)
            assert ap.telemetry.mode == "AUTO.LOITER"
            res = await ap.goto(LAT + 0.001, LON, 30.0)
            assert res.confirmed and res.how == "command_ack"
            rep = [m for m in peer.of_type("COMMAND_INT") if m.command == 192][-1]
            assert rep.x == round((LAT + 0.001) * 1e7) and rep.frame == 0
            assert rep.z == pytest.approx(488.0 + 30.0) and rep.param2 == 1
            await ap.takeoff(15.0)
            to = [m for m in peer.of_type("COMMAND_LONG") if m.command == 22][-1]
            assert to.param7 == pytest.approx(503.0)
            peer.on_command = lambda m: 0
            with pytest.raises(CommandTimeout):  # the peer never changes mode: not confirmed
                ap.confirm_timeout = 0.3
                await ap.set_mode("RTL")
            sm = [m for m in peer.of_type("COMMAND_LONG") if m.command == 176][-1]
            assert (sm.param1, sm.param2, sm.param3) == (1, 4, 5)
        finally:
            await ap.close()


# --------------------------------------------------------------- link loss, hostile input


async def test_link_loss_and_recovery():
    with Peer() as peer:
        ap = await open_link(peer, heartbeat_timeout=0.6)
        try:
            peer.on_command = lambda m: None  # a command in flight when the link drops
            task = asyncio.create_task(ap.command_long(mavlink.MAV_CMD_NAV_LAND, timeout=5.0))
            await asyncio.sleep(0.05)
            peer.heartbeats = False
            with pytest.raises(LinkLost):
                await task
            assert not ap.link_ok and ap.heartbeat_age > 0.6
            with pytest.raises(LinkLost):
                await ap.rtl()
            peer.on_command = lambda m: 0
            peer.heartbeats = True
            await ap.wait_for(lambda t: ap.link_ok, 3.0)
            assert ap.stats.link_losses == 1
            assert (await ap.rtl()).attempts == 1
        finally:
            await ap.close()


async def test_hostile_input_is_counted_and_dropped():
    with Peer() as peer:
        ap = await open_link(peer)
        try:
            before = ap.telemetry
            await ap.wait_for(lambda t: t.has_position, 2.0)
            rng = random.Random(5)
            for _ in range(200):
                peer.raw(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))))
            good = mavlink.MAVLink_global_position_int_message(
                0, int(1e7), int(1e7), 0, 0, 0, 0, 0, 0
            )
            frame = bytearray(good.pack(peer.mav))
            for i in range(50):  # corrupted copies of a valid frame: CRC fails
                bad = bytearray(frame)
                bad[10 + i % 10] ^= 0xFF
                peer.raw(bytes(bad))
            other = mavlink.MAVLink(None, srcSystem=99, srcComponent=1)
            for _ in range(20):  # a different vehicle: well-formed, but not ours
                peer.send(
                    mavlink.MAVLink_global_position_int_message(
                        0, int(1e7), int(1e7), 0, 0, 0, 0, 0, 0
                    ),
                    mav=other,
                )
                peer.send(mavlink.MAVLink_command_ack_message(20, 0, 0, 0, 7, 191), mav=other)
            # an out-of-range position from our vehicle itself
            peer.send(
                mavlink.MAVLink_global_position_int_message(0, int(95e7), 0, 0, 0, 0, 0, 0, 0)
            )
            await asyncio.sleep(0.5)
            s = ap.stats
            assert s.bad_data > 50 and s.foreign >= 40
            assert ap.tracker.rejected >= 1
            t = ap.telemetry
            assert t.lat == pytest.approx(LAT) and t.lon == pytest.approx(LON)
            assert ap.link_ok and before is not t
            assert (await ap.rtl()).result == 0  # still works
        finally:
            await ap.close()


# -------------------------------------------------------------------------------- signing


async def test_signed_link_both_ways():
    with Peer(signing_key=KEY) as peer:
        ap = await open_link(peer, signing_key=KEY.hex())
        try:
            await ap.rtl()
            cmds = [m for m in peer.of_type("COMMAND_LONG") if m.command == 20]
            assert cmds and all(m._signed for m in cmds)
            # frames signed with another key are dropped and counted
            wrong = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
            wrong.signing.secret_key = bytes(32)
            wrong.signing.sign_outgoing = True
            wrong.signing.timestamp = int((time.time() - 1420070400) * 1e5)
            for _ in range(5):
                peer.send(mavlink.MAVLink_heartbeat_message(2, 3, 1, 6, 4, 3), mav=wrong)
            unsigned = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
            for _ in range(5):
                peer.send(mavlink.MAVLink_heartbeat_message(2, 3, 1, 6, 4, 3), mav=unsigned)
            await asyncio.sleep(0.3)
            assert ap.stats.bad_signature >= 10
            assert ap.telemetry.mode == "GUIDED"  # the forged RTL heartbeats did not count
        finally:
            await ap.close()


async def test_unsigned_link_cannot_hear_signed_vehicle():
    with Peer(signing_key=KEY) as peer:
        with pytest.raises(NotConnected):
            await open_link(peer, signing_key=bytes(32), connect_timeout=0.8)


async def test_connect_timeout_and_closed_link():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        with pytest.raises(NotConnected):
            await connect(f"udpout:127.0.0.1:{s.getsockname()[1]}", connect_timeout=0.5)
    with Peer() as peer:
        ap = await open_link(peer)
        await ap.close()
        with pytest.raises(NotConnected):
            await ap.rtl()
        await ap.close()  # idempotent


async def test_tlog_records_both_directions(tmp_path):
    from pymavlink import mavutil

    path = tmp_path / "link.tlog"
    with Peer() as peer:
        ap = await open_link(peer, tlog=str(path))
        try:
            await ap.rtl()
            await ap.wait_for(lambda t: t.has_position, 2.0)
        finally:
            await ap.close()
    log = mavutil.mavlink_connection(str(path))
    seen = set()
    while (msg := log.recv_match()) is not None:
        seen.add((msg.get_srcComponent(), msg.get_type()))
    assert (191, "HEARTBEAT") in seen and (191, "COMMAND_LONG") in seen
    assert (
        (1, "HEARTBEAT") in seen
        and (1, "COMMAND_ACK") in seen
        and (1, "GLOBAL_POSITION_INT") in seen
    )


@given(
    lat=st.integers(-(2**31), 2**31 - 1),
    lon=st.integers(-(2**31), 2**31 - 1),
    alt=st.integers(-(2**31), 2**31 - 1),
    att=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=3, max_size=3),
    custom_mode=st.integers(0, 2**32 - 1),
    base_mode=st.integers(0, 255),
)
@settings(max_examples=200, deadline=None)
def test_tracker_keeps_sane_values_for_any_field_values(lat, lon, alt, att, custom_mode, base_mode):
    from companion.autopilot.telemetry import TelemetryTracker

    tracker = TelemetryTracker(flavours.ARDUPILOT)
    mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    msgs = [
        mavlink.MAVLink_global_position_int_message(0, lat, lon, alt, alt, 0, 0, 0, 0),
        mavlink.MAVLink_attitude_message(0, *att, 0, 0, 0),
        mavlink.MAVLink_heartbeat_message(2, 3, base_mode, custom_mode, 4, 3),
        mavlink.MAVLink_home_position_message(lat, lon, alt, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0),
    ]
    rx = mavlink.MAVLink(None)
    for m in msgs:  # through the wire format, as the link sees them
        (decoded,) = rx.parse_buffer(m.pack(mav))
        tracker.apply(decoded, 1.0)
    t = tracker.current
    assert math.isnan(t.lat) or (abs(t.lat) <= 90 and abs(t.lon) <= 180)
    assert all(math.isnan(a) or math.isfinite(a) for a in (t.roll, t.pitch, t.yaw))
    assert not (math.isnan(t.roll) ^ math.isnan(t.yaw))  # attitude is all-or-nothing
    assert t.home is None or abs(t.home[0]) <= 90
    assert isinstance(t.mode, str) and t.armed == bool(base_mode & 128)
