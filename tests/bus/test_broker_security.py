"""Broker-level security against a real Mosquitto running the shipped ACL
(deploy/mosquitto/acl): passwords required, per-drone topic rights, TLS."""

from __future__ import annotations

import asyncio
import ssl

import aiomqtt
import pytest

from companion.bus import PeerBus, SharedMap
from tests.bus.conftest import PASSWORDS

pytestmark = pytest.mark.timeout(60)


def client(mq, user=None, password=None, **kw):
    return aiomqtt.Client(
        "127.0.0.1", kw.pop("port", mq.port), username=user, password=password, timeout=3, **kw
    )


async def test_password_is_required(secure_broker):
    with pytest.raises(aiomqtt.MqttError):
        async with client(secure_broker):
            pass
    with pytest.raises(aiomqtt.MqttError):
        async with client(secure_broker, "d1", "wrong"):
            pass
    async with client(secure_broker, "d1", PASSWORDS["d1"]):
        pass


async def test_bus_without_credentials_never_connects(secure_broker, make_cfg):
    cfg = make_cfg(port=secure_broker.port, username="d1", password="wrong")
    async with PeerBus(cfg, "d1", SharedMap(4, 4)) as bus:
        assert not await bus.wait_connected(1.0)
        assert bus.last_error is not None


async def _received(mq, publisher: str, topics: list[str], mission: str) -> list[str]:
    """Publish on each topic as `publisher`, then a sentinel; what did the operator see?"""
    seen: list[str] = []
    async with client(mq, "operator", PASSWORDS["operator"]) as watcher:
        await watcher.subscribe(f"swarm/{mission}/#", qos=1)
        async with client(mq, publisher, PASSWORDS[publisher]) as pub:
            for t in topics:
                await pub.publish(t, b"x", qos=1)
            await pub.publish(f"swarm/{mission}/drones/{publisher}/state", b"sentinel", qos=1)

        async def read():
            async for m in watcher.messages:
                if m.payload == b"sentinel":
                    return
                seen.append(m.topic.value)

        await asyncio.wait_for(read(), 5)
    return seen


async def test_drone_cannot_publish_on_another_drones_topics(secure_broker, mission):
    own = [f"swarm/{mission}/drones/d1/events", f"swarm/{mission}/drones/d1/presence"]
    foreign = [
        f"swarm/{mission}/drones/d2/state",
        f"swarm/{mission}/drones/d2/events",
        f"swarm/{mission}/drones/d2/presence",
        f"swarm/{mission}/ops/command",
    ]
    seen = await _received(secure_broker, "d1", own + foreign, mission)
    assert seen == own  # the broker dropped every foreign publish; it never arrived


async def test_operator_may_command_but_not_impersonate(secure_broker, mission):
    # the operator's publish on a drone topic is dropped, the command goes through
    seen: list[str] = []
    async with client(secure_broker, "d2", PASSWORDS["d2"]) as drone:
        await drone.subscribe(f"swarm/{mission}/#", qos=1)
        async with client(secure_broker, "operator", PASSWORDS["operator"]) as op:
            await op.publish(f"swarm/{mission}/drones/d2/state", b"fake", qos=1)
            await op.publish(f"swarm/{mission}/ops/command", b"cmd", qos=1)

        async def read():
            async for m in drone.messages:
                seen.append(m.topic.value)
                if m.payload == b"cmd":
                    return

        await asyncio.wait_for(read(), 5)
    assert seen == [f"swarm/{mission}/ops/command"]


async def test_tls_listener(secure_broker, make_cfg, until):
    tls = secure_broker.tls
    params = aiomqtt.TLSParameters(ca_certs=str(tls.ca), cert_reqs=ssl.CERT_REQUIRED)
    async with client(
        secure_broker, "d1", PASSWORDS["d1"], port=secure_broker.tls_port, tls_params=params
    ):
        pass
    # a client that does not trust our CA refuses the server
    with pytest.raises(aiomqtt.MqttError):
        async with client(
            secure_broker,
            "d1",
            PASSWORDS["d1"],
            port=secure_broker.tls_port,
            tls_params=aiomqtt.TLSParameters(cert_reqs=ssl.CERT_REQUIRED),
        ):
            pass
    # two drones share their maps over TLS with passwords and the ACL in force
    maps = {d: SharedMap(8, 8, owner=d) for d in ("d1", "d2")}
    buses = [
        PeerBus(
            make_cfg(
                port=secure_broker.tls_port, tls_ca=str(tls.ca), username=d, password=PASSWORDS[d]
            ),
            d,
            maps[d],
        )
        for d in maps
    ]
    for b in buses:
        await b.__aenter__()
    try:
        for b in buses:
            assert await b.wait_connected(5), b.last_error
        maps["d1"].add_point((3, 3), 0.7, "d1")
        maps["d1"].set_agent("d1", (0, 0))
        await buses[0].publish_state()
        await until(
            lambda: (3, 3) in maps["d2"].found and "d1" in maps["d2"].agents, 5, "tls share"
        )
    finally:
        for b in buses:
            await b.close()
