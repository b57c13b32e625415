"""A broker that refuses the drone's credentials: one error, the companion stops (exit 2),
the vehicle is never armed; no retry loop (issue 17)."""

import asyncio
import dataclasses

import pytest

from companion.bus import BusConfig
from companion.config import ServiceConfig
from companion.service import Companion
from sitl_harness.mock_autopilot import MockSwarm
from tests.brokers import Mosquitto, have_mosquitto
from tests.service.fault_rig import HOME

pytestmark = pytest.mark.skipif(not have_mosquitto(), reason="mosquitto not installed")


async def test_refused_credentials_stop_a_grounded_companion(tmp_path, caplog):
    with (
        Mosquitto(tmp_path, passwords={"d1": "right"}) as mq,
        MockSwarm(1, HOME, speedup=4.0, homes=[HOME]) as swarm,
    ):
        bus = BusConfig(port=mq.port, mission="faults", username="d1", password="wrong")
        cfg = ServiceConfig(base_dir=str(tmp_path), bus=bus)
        cfg = dataclasses.replace(
            cfg,
            drone=dataclasses.replace(cfg.drone, id="d1"),
            autopilot=dataclasses.replace(cfg.autopilot, url=swarm.endpoint(0, "udp")),
        )
        comp = Companion(cfg)
        assert await asyncio.wait_for(comp.run(), 60) == 2
        assert not swarm.state(0).armed
    refusals = [r for r in caplog.records if r.getMessage() == "bus refused for good"]
    assert len(refusals) == 1 and "Not authorized" in refusals[0].error
