"""The companion's link against the mock autopilot harness (real MAVLink 2 on loopback).

Flights run at a speedup so they take seconds; durations given to the mock's faults are
simulated seconds (wall = simulated / speedup).
"""

from __future__ import annotations

import asyncio
import random
import socket

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.autopilot import (
    Autopilot,
    CommandTimeout,
    LinkLost,
    MissionItem,
    NotConnected,
    connect,
    distance_m,
)
from sitl_harness.mock_autopilot import MockSwarm

pytestmark = pytest.mark.timeout(60)

HOME = (47.397742, 8.545594, 488.0)
SPEEDUP = 10.0
KEY = bytes(range(100, 132))


def offset(lat: float, lon: float, north_m: float, east_m: float) -> tuple[float, float]:
    """A point north_m / east_m from (lat, lon), flat-Earth (fine over tens of metres)."""
    import math

    dlat = north_m / 6378137.0
    dlon = east_m / (6378137.0 * math.cos(math.radians(lat)))
    return lat + math.degrees(dlat), lon + math.degrees(dlon)


@pytest.fixture
def swarm():
    s = MockSwarm(count=1, home=HOME, speedup=SPEEDUP).start()
    yield s
    s.stop()


async def ready(ap) -> None:
    """Wait for a position, home and a 3D fix, as the service does before arming."""
    await ap.wait_for(lambda t: t.has_position and t.home is not None and t.gps_fix >= 3, 10.0)


async def take_off(ap, alt: float = 10.0) -> None:
    await ap.set_mode("GUIDED")
    await ap.arm()
    res = await ap.takeoff(alt)
    assert res.result_name == "MAV_RESULT_ACCEPTED"
    await ap.wait_for(lambda t: t.alt_rel >= alt - 0.5, 20.0)


@pytest.mark.parametrize("kind", ["udp", "tcp"])
async def test_arm_takeoff_gotos_rtl(swarm, kind):
    ap = await connect(swarm.endpoint(0, kind), connect_timeout=5.0)
    try:
        await ready(ap)
        t = ap.telemetry
        assert isinstance(ap, Autopilot)
        assert ap.sysid == swarm.vehicles[0].sysid and t.mode != "UNKNOWN"
        assert t.home[0] == pytest.approx(HOME[0], abs=1e-6) and t.home[2] == pytest.approx(
            HOME[2], abs=0.1
        )
        await take_off(ap, 10.0)
        assert ap.telemetry.armed and ap.telemetry.mode == "GUIDED"
        for north, east, alt in [(20, 0, 10), (20, 20, 12), (0, 20, 10)]:
            lat, lon = offset(HOME[0], HOME[1], north, east)
            res = await ap.goto(lat, lon, alt)
            assert res.confirmed and res.how == "position_target_echo", res
            reached = await ap.wait_reached(lat, lon, alt, radius_m=1.5, timeout=20.0)
            truth = swarm.state(0)
            assert distance_m(truth.lat, truth.lon, lat, lon) < 3.0
            assert reached.alt_rel == pytest.approx(alt, abs=1.5)
        await ap.rtl()
        await ap.wait_for(lambda t: t.mode == "RTL", 5.0)
        await ap.wait_for(lambda t: not t.armed, 40.0)  # lands and disarms at the end of RTL
        t = ap.telemetry
        assert distance_m(t.lat, t.lon, HOME[0], HOME[1]) < 3.0 and t.alt_rel < 0.5
        assert ap.stats.bad_data == 0 and ap.stats.bad_signature == 0
    finally:
        await ap.close()


async def test_refusals_come_back_named(swarm):
    ap = await connect(swarm.endpoint(0), connect_timeout=5.0, command_retries=0)
    try:
        await ready(ap)
        await ap.set_mode("GUIDED")
        from companion.autopilot import CommandRejected

        with pytest.raises(CommandRejected) as info:  # NAV_TAKEOFF needs the vehicle armed
            await ap.takeoff(10.0)
        assert info.value.result_name in (
            "MAV_RESULT_DENIED",
            "MAV_RESULT_FAILED",
            "MAV_RESULT_TEMPORARILY_REJECTED",
        )
        with pytest.raises(CommandRejected) as info:
            await ap.command_long(31337)  # no such command: UNSUPPORTED, not silence
        assert info.value.result_name == "MAV_RESULT_UNSUPPORTED"
    finally:
        await ap.close()


async def test_mission_upload_and_fly(swarm):
    ap = await connect(swarm.endpoint(0), connect_timeout=5.0)
    try:
        await ready(ap)
        wps = [offset(HOME[0], HOME[1], n, e) for n, e in [(15, 0), (15, 15)]]
        items = [MissionItem(HOME[0], HOME[1], 10.0, command=mavlink.MAV_CMD_NAV_TAKEOFF)]
        items += [MissionItem(lat, lon, 10.0) for lat, lon in wps]
        assert await ap.upload_mission(items) == 4  # home at seq 0, as ArduPilot keeps it
        await ap.set_mode("GUIDED")
        await ap.arm()
        await ap.start_mission()
        assert ap.telemetry.mode == "AUTO"
        await ap.wait_reached(*wps[-1], 10.0, radius_m=2.0, timeout=30.0)
        # a second upload replaces the first
        assert await ap.upload_mission([(*wps[0], 12.0)]) == 2
        with pytest.raises(ValueError):
            await ap.upload_mission([wps[0]])  # no altitude
    finally:
        await ap.close()


async def test_link_loss_and_recovery(swarm):
    ap = await connect(swarm.endpoint(0), connect_timeout=5.0, heartbeat_timeout=1.0)
    try:
        await ready(ap)
        swarm.faults(0).link_drop(3.0 * SPEEDUP)  # 3 wall seconds
        await ap.wait_for(lambda t: not ap.link_ok, 3.0)
        with pytest.raises(LinkLost):
            await ap.set_mode("GUIDED")
        assert ap.heartbeat_age > 1.0
        await ap.wait_for(lambda t: ap.link_ok, 6.0)
        assert ap.stats.link_losses == 1
        await ap.set_mode("GUIDED")  # commands work again
        stamp = ap.telemetry.position_stamp
        await ap.wait_for(lambda t: t.position_stamp > stamp, 3.0)  # telemetry flows again
    finally:
        await ap.close()


async def test_hostile_bytes_while_flying(swarm):
    ap = await connect(swarm.endpoint(0), connect_timeout=5.0)
    try:
        await ready(ap)
        await take_off(ap, 5.0)
        ours = ap.link.conn.port.getsockname()
        rng = random.Random(1)
        other = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(100):
                s.sendto(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 280))), ours)
                s.sendto(mavlink.MAVLink_heartbeat_message(2, 3, 129, 6, 4, 3).pack(other), ours)
        lat, lon = offset(HOME[0], HOME[1], 10, 0)
        assert (await ap.goto(lat, lon, 5.0)).confirmed
        await ap.wait_reached(lat, lon, 5.0, radius_m=1.5, timeout=20.0)
        assert ap.stats.bad_data > 0 and ap.stats.foreign >= 100
        assert ap.telemetry.mode == "GUIDED"  # the forged RTL heartbeats from sysid 42 were dropped
    finally:
        await ap.close()


async def test_wrong_target_system_is_never_heard(swarm):
    with pytest.raises(NotConnected):
        await connect(swarm.endpoint(0), target_system=200, connect_timeout=1.0)


async def test_signing_on():
    with MockSwarm(count=1, home=HOME, speedup=SPEEDUP, signing_keys=KEY) as swarm:
        ap = await connect(swarm.endpoint(0), signing_key=KEY, connect_timeout=5.0)
        try:
            await ready(ap)
            await ap.set_mode("GUIDED")
            await ap.arm()
            assert ap.telemetry.armed and ap.stats.bad_signature == 0
        finally:
            await ap.close()
        # Without the key we still hear the vehicle (an unkeyed pymavlink does not check
        # signatures), but every command we send is dropped by the vehicle.
        rejected_before = swarm.counters(0).bad_signature
        ap = await connect(
            swarm.endpoint(0), connect_timeout=5.0, command_timeout=0.3, command_retries=1
        )
        try:
            with pytest.raises(CommandTimeout):
                await ap.set_mode("LOITER")
            assert swarm.counters(0).bad_signature > rejected_before
            assert swarm.state(0).mode == "GUIDED"
        finally:
            await ap.close()
        # A wrong key: the vehicle's own frames fail our check, so we never connect.
        with pytest.raises(NotConnected):
            await connect(swarm.endpoint(0), signing_key=bytes(32), connect_timeout=1.0)


async def test_signing_off_accepts_unsigned(swarm):
    ap = await connect(swarm.endpoint(0), connect_timeout=5.0)
    try:
        await ap.set_mode("LOITER")
        assert swarm.state(0).mode == "LOITER" and swarm.counters(0).bad_signature == 0
    finally:
        await ap.close()


async def test_mavsdk_backend_same_interface(swarm):
    ap = await connect(swarm.endpoint(0), backend="mavsdk", connect_timeout=10.0)
    try:
        assert isinstance(ap, Autopilot)
        assert ap.backend == "mavsdk" and ap.sysid == swarm.vehicles[0].sysid
        await ready(ap)
        await take_off(ap, 10.0)
        lat, lon = offset(HOME[0], HOME[1], 15, 5)
        res = await ap.goto(lat, lon, 10.0)
        assert res.confirmed and res.how == "mavsdk_action"
        await ap.wait_reached(lat, lon, 10.0, radius_m=1.5, timeout=20.0)
        await ap.rtl()
        await ap.wait_for(lambda t: t.mode == "RTL", 5.0)
        n = await ap.upload_mission([offset(HOME[0], HOME[1], 5, 5) + (10.0,)])
        assert n == 2
        await ap.wait_for(lambda t: not t.armed, 40.0)
    finally:
        await ap.close()
    with pytest.raises(ValueError):
        await connect(swarm.endpoint(0), backend="mavsdk", signing_key=KEY)
    await asyncio.sleep(0)


async def test_mavsdk_backend_link_loss_and_recovery(swarm):
    ap = await connect(
        swarm.endpoint(0), backend="mavsdk", connect_timeout=10.0, heartbeat_timeout=1.0
    )
    try:
        await ready(ap)
        swarm.faults(0).link_drop(3.0 * SPEEDUP)
        await ap.wait_for(lambda t: not ap.link_ok, 3.0)
        with pytest.raises(LinkLost):
            await ap.rtl()
        await ap.wait_for(lambda t: ap.link_ok, 8.0)
        await ap.set_mode("LOITER")
        assert swarm.state(0).mode == "LOITER" and ap.stats.link_losses == 1
        from companion.autopilot import CommandRejected

        with pytest.raises(CommandRejected) as info:
            await ap.command_long(31337)
        assert info.value.result_name == "MAV_RESULT_UNSUPPORTED"
    finally:
        await ap.close()
