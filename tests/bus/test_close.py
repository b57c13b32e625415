"""Nothing published before close() (or before an operator command returns) is lost.

amqtt reads a client's publishes into a queue and hands them on one at a time; when the
client's DISCONNECT arrives, whatever is still queued is dropped (QoS 1 included: it was
acknowledged when queued). A busy broker is simulated by making amqtt take 50 ms per
publish it hands on. Mosquitto does not drop them; the same API is checked against it.
"""

from __future__ import annotations

import asyncio
import contextlib

import pytest

from companion.bus import BusConfig, EmbeddedBroker, Keyring, OperatorClient, PeerBus, SharedMap

pytestmark = pytest.mark.timeout(60)
KEYS = Keyring.generate(["d1", "operator"])


@contextlib.asynccontextmanager
async def slow_amqtt(per_message_s: float = 0.05):
    async with EmbeddedBroker(kind="amqtt") as broker:
        inner = broker._broker
        handle = inner._handle_message_delivery

        async def slowly(*args, **kwargs):
            await asyncio.sleep(per_message_s)
            return await handle(*args, **kwargs)

        inner._handle_message_delivery = slowly
        yield broker


async def statuses_seen(cfg: BusConfig, n: int) -> list[str]:
    """Publish n statuses and close at once; the states the operator received."""
    seen: list[str] = []
    async with OperatorClient(cfg) as op:
        assert await op.wait_connected(5)

        async def collect():
            async for r in op.status():
                seen.append(r.status.state)

        task = asyncio.create_task(collect())
        bus = PeerBus(cfg, "d1", SharedMap(8, 8, owner="d1"))
        await bus.__aenter__()
        assert await bus.wait_connected(5)
        await asyncio.sleep(0.2)
        for i in range(n):
            await bus.publish_status(
                state=f"s{i}",
                mode="GUIDED",
                cell=(0, 0),
                battery_pct=50.0,
                link_age_s=0.0,
                found=0,
                visited=0,
            )
        await bus.close()
        await asyncio.sleep(0.5 + n * 0.05)  # everything the broker still has gets out
        task.cancel()
    return seen


async def test_close_flushes_every_status_through_a_busy_amqtt():
    async with slow_amqtt() as broker:
        cfg = BusConfig(port=broker.port, mission="flush", keyring=KEYS)
        assert await statuses_seen(cfg, 6) == [f"s{i}" for i in range(6)]
        # the control: without waiting for the echo, the busy broker drops the tail
        no_wait = BusConfig(port=broker.port, mission="noflush", keyring=KEYS, flush_timeout_s=0.0)
        assert "s5" not in await statuses_seen(no_wait, 6)


async def test_operator_command_survives_an_immediate_disconnect_from_a_busy_amqtt(until):
    async with slow_amqtt() as broker:
        cfg = BusConfig(port=broker.port, mission="cmd", keyring=KEYS)
        async with PeerBus(cfg, "d1", SharedMap(8, 8, owner="d1")) as bus:
            assert await bus.wait_connected(5)
            async with OperatorClient(cfg) as op:
                assert await op.wait_connected(5)
                for _ in range(3):  # a queue in front of the command
                    await op.abort("hold", drones="d9")
                await op.start('name = "m"\n')
            got = []

            async def commands():
                async for c in bus.commands():
                    got.append(c.action)

            task = asyncio.create_task(commands())
            await until(lambda: "start" in got, 5, "the start command")
            task.cancel()


async def test_publish_confirmed_against_mosquitto(make_cfg):
    cfg = make_cfg()
    bus = PeerBus(cfg, "d1", SharedMap(8, 8, owner="d1"))
    await bus.__aenter__()
    try:
        assert await bus.wait_connected(5)
        assert await bus.publish_confirmed(bus.replicator.birth(), 3.0) is True
        # a drone does not subscribe to status: published, but never handed back
        st = bus.replicator.status(_status())
        assert await bus.publish_confirmed(st, 0.3) is False
    finally:
        await bus.close()
    assert await bus.publish_confirmed(bus.replicator.birth(), 0.3) is None  # not connected


async def test_close_delivers_the_last_status_through_mosquitto(make_cfg):
    cfg = make_cfg()
    assert (await statuses_seen(cfg, 4))[-1] == "s3"


def _status():
    from companion.bus import Status

    return Status(
        state="landed",
        mode="LAND",
        cell=(0, 0),
        battery_pct=40.0,
        link_age_s=0.1,
        found=0,
        visited=0,
    )


class SlowAckClient:
    """Stands in for aiomqtt.Client: records the order publishes are handed over (their
    first step, as aiomqtt hands them to paho) and holds QoS 1 until `ack` is set."""

    def __init__(self) -> None:
        self.order: list[str] = []
        self.ack = asyncio.Event()
        self.fail_qos1 = False

    async def publish(self, topic, payload, qos=0, retain=False):
        import aiomqtt

        self.order.append(topic.rsplit("/", 1)[-1])
        if qos == 1:
            await self.ack.wait()
            if self.fail_qos1:
                raise aiomqtt.MqttError("connection lost")


async def test_a_slow_acknowledgement_does_not_hold_back_later_frames():
    smap = SharedMap(8, 8, owner="d1")
    bus = PeerBus(BusConfig(keyring=KEYS, mission="acks"), "d1", smap)
    bus._client = fake = SlowAckClient()
    smap.set_agent("d1", (1, 1))
    smap.mark_visited((2, 2), "d1")
    outs = bus.replicator.tick(0.0)  # state, track and events (QoS 1), a digest
    assert [o.kind.name for o in outs[:3]] == ["STATE", "TRACK", "EVENTS"]
    first = asyncio.create_task(bus.publish(outs))
    await asyncio.sleep(0.01)
    smap.set_agent("d1", (1, 2))
    assert await asyncio.wait_for(bus.publish([bus.replicator.state()]), 1.0) == 1
    assert not first.done()  # still waiting for its PUBACK
    # handed over in stamp order
    assert fake.order == [o.topic.rsplit("/", 1)[-1] for o in outs] + ["state"]
    fake.fail_qos1 = True
    fake.ack.set()
    assert await first == len(outs) - 2  # all but the track and the events went out...
    assert smap.pending() == 1  # ...and are back in the outbox for the next tick
    assert [o.kind.name for o in bus.replicator.events()] == ["TRACK", "EVENTS"]


@pytest.mark.parametrize("scheme, leaf", [("delta", "events"), ("naive", "snapshot")])
async def test_goodbye_first_sends_what_is_unsent(scheme, leaf):
    """The service stops ticking once it said goodbye: a visit made just before must go out
    with the goodbye, or the peers never hear it (and fly to the point again)."""
    smap = SharedMap(8, 8, owner="d1")
    bus = PeerBus(BusConfig(keyring=KEYS, mission="bye", scheme=scheme), "d1", smap)
    bus._client = fake = SlowAckClient()
    fake.ack.set()
    smap.set_agent("d1", (1, 1))
    smap.mark_visited((2, 2), "d1")
    await bus.goodbye()
    assert fake.order == ["track", leaf, "presence"]  # the track: the peers' evidence for the visit
    assert smap.pending() == 0
    await bus.goodbye()  # nothing left: just the presence
    assert fake.order == ["track", leaf, "presence", "presence"]
