"""The service in-process against a mock autopilot and a broker: safety reactions."""

import asyncio
import dataclasses

import pytest

from companion.bus import BusConfig, EmbeddedBroker, OperatorClient
from companion.config import SafetySection, ServiceConfig
from companion.mission import State
from companion.service import Companion
from sitl_harness.mock_autopilot import MockSwarm
from sitl_harness.sim import SimOptions, Simulation, free_port

pytestmark = pytest.mark.timeout(180)


def mission_text() -> str:
    sim = Simulation(SimOptions(drones=1, grid=6, perception=False, damaged=2))
    sim.build()
    return sim.make_mission([]).to_toml(), sim


async def wait_for(pred, timeout=60.0):
    t0 = asyncio.get_running_loop().time()
    while not pred():
        if asyncio.get_running_loop().time() - t0 > timeout:
            raise TimeoutError("condition not met")
        await asyncio.sleep(0.1)


async def fly_one(tmp_path, safety: SafetySection, during=None):
    text, sim = mission_text()
    (tmp_path / "mission.toml").write_text(text)
    port = free_port()
    broker = await EmbeddedBroker("127.0.0.1", port).start()
    swarm = MockSwarm(1, sim.home, speedup=4.0).start()
    bus = BusConfig(port=port, mission="safety")
    cfg = ServiceConfig(base_dir=str(tmp_path), bus=bus, safety=safety)
    cfg = dataclasses.replace(
        cfg,
        drone=dataclasses.replace(cfg.drone, id="d1", mission="mission.toml"),
        autopilot=dataclasses.replace(cfg.autopilot, url=swarm.endpoint(0, "udp")),
    )
    comp = Companion(cfg)
    task = asyncio.create_task(comp.run())
    try:
        async with OperatorClient(BusConfig(port=port, mission="safety")) as op:
            await wait_for(
                lambda: comp.ap is not None and comp.bus is not None and comp.bus.connected.is_set()
            )
            await op.start(text)
            await wait_for(
                lambda: comp.sm.state not in (State.IDLE, State.PREFLIGHT, State.TAKEOFF)
            )
            if during is not None:
                await during(broker)
            await wait_for(lambda: comp.sm.state in (State.RETURNING, State.LANDED), 90.0)
            await wait_for(lambda: swarm.state(0).mode == "RTL" or swarm.state(0).landed, 30.0)
    finally:
        comp.stop.set()
        await asyncio.wait_for(task, 30)
        swarm.stop()
        await broker.stop()
    return comp, swarm


async def test_low_battery_returns_and_releases_the_points(tmp_path):
    # the mock's battery starts full and drains in flight: a 99.9 % threshold trips it at once
    comp, _ = await fly_one(tmp_path, SafetySection(low_battery_pct=99.9))
    events = [h[2] for h in comp.sm.history]
    assert "low_battery" in events
    assert comp._released and comp.target is None


async def test_bus_lost_returns_when_configured(tmp_path):
    async def kill_broker(broker):
        await broker.stop()

    comp, _ = await fly_one(
        tmp_path, SafetySection(bus_lost_action="rtl", bus_timeout_s=1.0), during=kill_broker
    )
    assert any(h[2] == "abort:rtl" for h in comp.sm.history)
    assert comp.sm.reason == "bus lost" or comp.sm.state == State.LANDED
