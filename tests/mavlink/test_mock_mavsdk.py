"""MAVSDK (an independent MAVLink implementation, in-process C++ core) against the mock.

If the mock only satisfied our own pymavlink code it could share our misreadings of the
protocol; MAVSDK's ArduPilot support is written against the real thing.
"""

from __future__ import annotations

import asyncio
import math

import pytest

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.action import ActionError  # noqa: E402
from mavsdk.plugins.mission_raw import MissionItem  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402

from sitl_harness.mock_autopilot import MockSwarm  # noqa: E402
from tests.mavlink.mockclient import HOME, ground_m, offset  # noqa: E402

pytestmark = pytest.mark.timeout(90)

SPEEDUP = 10.0


async def until(pred, timeout: float = 20.0) -> bool:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while loop.time() < deadline:
        if pred():
            return True
        await asyncio.sleep(0.05)
    return pred()


@pytest.fixture
def swarm():
    s = MockSwarm(count=2, home=HOME, speedup=SPEEDUP).start()
    yield s
    s.stop()


class Drone:
    """The discovered System and the plugins a test opens on it.

    Plugins are destroyed here, on the loop thread, before the Mavsdk instance: left to
    the garbage collector, a plugin's ``__del__`` can run on an executor thread (where its
    last call held the final reference) at the same moment as ``Mavsdk.destroy`` on this
    one, and the native core aborts the process.
    """

    def __init__(self, system):
        self.system = system
        self._plugins = []

    def plugin(self, cls):
        plugin = cls(self.system)
        self._plugins.append(plugin)
        return plugin

    def destroy_plugins(self) -> None:
        for plugin in self._plugins:
            plugin.destroy()


@pytest.fixture(params=["udp", "tcp"])
async def drone(request, swarm):
    config = mavsdk_asyncio.Configuration.create_with_component_type(
        mavsdk_asyncio.ComponentType.GROUND_STATION
    )
    async with mavsdk_asyncio.Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(swarm.endpoint(0, request.param, scheme="mavsdk"))
        system = await mavsdk.first_autopilot(timeout_s=15.0)
        assert system is not None, "MAVSDK never discovered the mock"
        vehicle = Drone(system)
        try:
            yield vehicle
        finally:
            vehicle.destroy_plugins()


async def test_connect_identifies_an_ardupilot_copter(drone, swarm):
    assert await drone.system.get_system_id() == 1
    assert await drone.system.autopilot_type() == mavsdk_asyncio.Autopilot.ARDUPILOT
    assert await drone.system.vehicle_type() == mavsdk_asyncio.Vehicle.MULTICOPTER
    tel = drone.plugin(TelemetryAsync)
    await tel.set_rate_position(10.0)
    assert await until(
        lambda: (
            [p.get(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0) for p in swarm.stream_intervals(0)]
            == [pytest.approx(0.1)]
        ),
        10,
    )
    pos = None
    for _ in range(100):
        pos = await tel.position()
        if not math.isnan(pos.latitude_deg):
            break
        await asyncio.sleep(0.1)
    assert pos.latitude_deg == pytest.approx(HOME[0], abs=1e-6)
    assert pos.absolute_altitude_m == pytest.approx(HOME[2], abs=0.01)


async def test_arm_takeoff_goto_rtl(drone, swarm):
    action = drone.plugin(ActionAsync)
    await action.arm()
    assert swarm.state(0).armed
    await action.set_takeoff_altitude(10.0)
    await action.takeoff()  # MAVSDK switches to GUIDED, then NAV_TAKEOFF
    assert await until(lambda: swarm.state(0).alt_rel > 9.9)
    assert swarm.state(0).mode == "GUIDED"
    lat, lon = offset(30.0, 20.0)
    await action.goto_location(lat, lon, HOME[2] + 15.0, 0.0)  # DO_REPOSITION, AMSL altitude
    assert await until(
        lambda: (
            ground_m(swarm.state(0).lat, swarm.state(0).lon, lat, lon) < 0.5
            and abs(swarm.state(0).alt_rel - 15.0) < 0.2
        )
    )
    await action.hold()  # MAVSDK's Hold on ArduCopter: a position-holding mode
    assert await until(lambda: swarm.state(0).mode in ("LOITER", "BRAKE"), 5)
    await action.return_to_launch()
    assert await until(lambda: swarm.state(0).mode == "RTL", 5)
    assert await until(lambda: not swarm.state(0).armed, 40)
    st = swarm.state(0)
    assert st.landed and ground_m(st.lat, st.lon, HOME[0], HOME[1]) < 1.0
    assert swarm.errors == 0


async def test_refusals_reach_mavsdk_as_errors(drone, swarm):
    action = drone.plugin(ActionAsync)
    swarm.faults(0).battery_failsafe()  # a pre-arm check that fails in every mode
    assert await until(lambda: swarm.state(0).battery_pct <= 10.0, 5)
    with pytest.raises(ActionError):
        await action.arm()
    assert not swarm.state(0).armed


async def test_mission_raw_upload_download_and_fly(drone, swarm):
    rel = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    wp = offset(12.0, -8.0)

    def item(seq, cmd, frame=rel, lat=0.0, lon=0.0, alt=0.0, p1=0.0):
        return MissionItem(
            seq,
            frame,
            cmd,
            int(seq == 1),
            1,
            p1,
            0.0,
            0.0,
            0.0,
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            alt,
            0,
        )

    items = [
        item(
            0, M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL, HOME[0], HOME[1], HOME[2]
        ),  # home, ArduPilot style
        item(1, M.MAV_CMD_NAV_TAKEOFF, alt=6.0),
        item(2, M.MAV_CMD_NAV_WAYPOINT, lat=wp[0], lon=wp[1], alt=8.0),
        item(3, M.MAV_CMD_NAV_RETURN_TO_LAUNCH),
    ]
    mission = drone.plugin(MissionRawAsync)
    await mission.upload_mission(items)
    assert [i.command for i in swarm.vehicles[0].mission.items] == [i.command for i in items]
    down = await mission.download_mission()
    assert [(i.seq, i.command, i.x, i.y) for i in down][1:] == [
        (i.seq, i.command, i.x, i.y) for i in items
    ][1:]
    action = drone.plugin(ActionAsync)
    await action.arm()  # in STABILIZE; AUTO then starts with the takeoff item
    await mission.start_mission()  # AUTO
    assert await until(lambda: swarm.state(0).mode == "AUTO", 5)
    assert await until(lambda: ground_m(swarm.state(0).lat, swarm.state(0).lon, *wp) < 1.0, 30)
    assert await until(lambda: not swarm.state(0).armed, 40)  # the RTL item lands and disarms
    st = swarm.state(0)
    assert ground_m(st.lat, st.lon, HOME[0], HOME[1]) < 1.0
    await mission.clear_mission()
    assert swarm.vehicles[0].mission.count == 1
