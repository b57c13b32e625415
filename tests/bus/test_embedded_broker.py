"""The embedded amqtt broker carries a small swarm (the single-machine default)."""

from __future__ import annotations

import pytest

from companion.bus import BusConfig, EmbeddedBroker, Keyring, OperatorClient, PeerBus, SharedMap

pytestmark = pytest.mark.timeout(60)


async def test_two_drones_and_operator_over_amqtt(until):
    keys = Keyring.generate(["a", "b"])
    async with EmbeddedBroker() as broker:
        assert broker.port > 0
        cfg = BusConfig(
            port=broker.port, mission="emb", keyring=keys, digest_period_s=0.5, repair_jitter_s=0.05
        )
        maps = {d: SharedMap(10, 10, owner=d) for d in ("a", "b")}
        buses = [PeerBus(cfg, d, maps[d]) for d in maps]
        for b in buses:
            await b.__aenter__()
        try:
            for b in buses:
                assert await b.wait_connected(5)
            maps["a"].add_point((2, 8), 0.9, "a")
            await buses[0].publish_state((0, 0), target=(2, 8))
            await until(lambda: (2, 8) in maps["b"].found and "a" in maps["b"].agents, 5, "share")
            async with OperatorClient(cfg) as op:
                await op.start('name = "m"\n')
                cmd = await anext(aiter(buses[1].commands()))
                assert cmd.action == "start"
        finally:
            for b in buses:
                await b.close()
