"""The embedded broker carries a small swarm: amqtt in-process, and the mosquitto binary
that ``kind="auto"`` (the default) starts when one is installed."""

from __future__ import annotations

import pytest

from companion.bus import BusConfig, EmbeddedBroker, Keyring, OperatorClient, PeerBus, SharedMap
from companion.bus.broker import find_mosquitto
from companion.errors import ConfigError

pytestmark = pytest.mark.timeout(60)


@pytest.mark.parametrize("kind", ["amqtt", "auto"])
async def test_two_drones_and_operator_over_the_embedded_broker(kind, until):
    if kind == "auto" and find_mosquitto() is None:
        pytest.skip("mosquitto not installed")
    keys = Keyring.generate(["a", "b"])
    async with EmbeddedBroker(kind=kind) as broker:
        assert broker.port > 0
        assert broker.kind_used == ("amqtt" if kind == "amqtt" else "mosquitto")
        assert broker.kind_used in broker.describe()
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


async def test_mosquitto_restarts_on_its_port_and_is_gone_after_close(until):
    if find_mosquitto() is None:
        pytest.skip("mosquitto not installed")
    import socket

    def accepts(port: int) -> bool:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return True
        except OSError:
            return False

    broker = await EmbeddedBroker(kind="mosquitto").start()
    port = broker.port
    assert accepts(port)
    await broker.stop()
    assert not accepts(port)
    await broker.start()
    assert broker.port == port and accepts(port)
    await broker.close()
    assert not accepts(port)


def test_unknown_kind_is_one_clear_error():
    with pytest.raises(ConfigError, match="broker kind must be one of auto, mosquitto, amqtt"):
        EmbeddedBroker(kind="rabbit")
