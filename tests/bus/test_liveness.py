"""The transport's liveness watchdog: a link on which the drone's own frames stop coming
back is ended and made again (issue 16: after a broker restart a drone stayed deaf)."""

from __future__ import annotations

import pytest

from companion.bus import PeerBus, SharedMap

pytestmark = pytest.mark.timeout(60)


class DeafFirst(PeerBus):
    """Subscribes to nothing on its first connection: connected, publishing, hearing
    nothing (its own frames included), as a drone on a broker that lost its subscriptions."""

    def subscriptions(self):
        return super().subscriptions() if self.connects else []


async def test_deaf_link_is_reconnected_and_hears_again(make_cfg, until):
    cfg = make_cfg(liveness_s=0.5)
    deaf = DeafFirst(cfg, "d1", SharedMap(8, 8, owner="d1"))
    peer = PeerBus(cfg, "d2", SharedMap(8, 8, owner="d2"))
    for b in (deaf, peer):
        await b.__aenter__()
    try:
        assert await deaf.wait_connected(5) and await peer.wait_connected(5)
        deaf.smap.set_agent("d1", (1, 1))
        await deaf.publish_state()  # not heard back: the watchdog ends this connection
        await until(lambda: deaf.deaf_reconnects == 1 and deaf.connects >= 2, 10, "reconnect")
        peer.smap.set_agent("d2", (3, 3))
        await peer.publish_state()
        await until(lambda: "d2" in deaf.smap.agents, 5, "the peer heard after reconnecting")
        assert deaf.smap.agents["d2"].cell == (3, 3)
    finally:
        for b in (deaf, peer):
            await b.close()


async def test_quiet_deaf_link_is_found_by_a_probe(make_cfg, until):
    """A drone that publishes nothing (idle, waiting for a start) still finds out."""
    deaf = DeafFirst(make_cfg(liveness_s=0.5), "d1", SharedMap(8, 8, owner="d1"))
    async with deaf:
        assert await deaf.wait_connected(5)
        await until(lambda: deaf.deaf_reconnects == 1 and deaf.connects >= 2, 10, "reconnect")


async def test_live_link_is_not_reconnected(make_cfg, until):
    """Own frames come back: the probes and states keep the watchdog quiet."""
    bus = PeerBus(make_cfg(liveness_s=1.0), "d1", SharedMap(8, 8, owner="d1"))
    async with bus:
        assert await bus.wait_connected(5)
        bus.smap.set_agent("d1", (1, 1))
        for _ in range(6):
            await bus.publish_state()
            await until(lambda: bus._unechoed_since is None, 5, "own state back")
        await until(lambda: bus.counters.own >= 6, 5, "own frames heard")
        assert bus.deaf_reconnects == 0 and bus.connects == 1
