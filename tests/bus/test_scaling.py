"""Replicator on a slow broker: the background traffic (digests, repairs) stays flat as
the broker's latency grows, instead of feeding the congestion that slows it down.

LaggyNet is a broker with a latency: every frame reaches every subscriber, its sender
included (as MQTT does), after `latency` * U(0.5, 1.5) seconds. The swarm starts the way
the service starts it (each drone loads the mission's points with its own stamp, so the
maps differ at first), ticks once a second, and visits the points one after the other,
a few drones racing for each.
"""

from __future__ import annotations

import heapq
import random
from collections import Counter

import pytest

from companion.bus import BusConfig, HybridClock, Keyring, Replicator, SharedMap
from companion.bus.codec import Digest, Kind

IDS = [f"d{i}" for i in range(12)]
KEYS = Keyring.generate(IDS)
POINTS = [(6, 2), (8, 19), (11, 5), (22, 1), (25, 9)]


class LaggyNet:
    def __init__(self, latency: float, n: int = len(IDS), seed: int = 0, **kw) -> None:
        self.cfg = BusConfig(keyring=KEYS, **kw)
        self.latency = latency
        self.rng = random.Random(seed)
        self.now = 1.7e9
        self.ids = IDS[:n]
        self.maps = {
            d: SharedMap(32, 32, owner=d, clock=HybridClock(wall=lambda: self.now))
            for d in self.ids
        }
        self.reps = {
            d: Replicator(self.cfg, d, self.maps[d], random.Random(seed * 100 + i))
            for i, d in enumerate(self.ids)
        }
        self.queue: list = []
        self.seq = 0
        self.sent: Counter = Counter()

    def send(self, outs) -> None:
        for o in outs:
            self.sent[o.kind] += 1
            for d in self.ids:
                self.seq += 1
                due = self.now + self.latency * self.rng.uniform(0.5, 1.5)
                heapq.heappush(self.queue, (due, self.seq, d, o))

    def deliver(self) -> None:
        while self.queue and self.queue[0][0] <= self.now:
            _, _, d, o = heapq.heappop(self.queue)
            self.reps[d].receive(o.topic, o.payload, False, self.now)

    def mission(self, seconds: float = 45.0) -> None:
        """Start up, then visit the points one every 6 s, each raced for by three drones."""
        for d in self.ids:  # the service connects before it knows its cell
            self.now += 0.1
            for p in POINTS:
                self.maps[d].add_point(p, 1.0, "mission")
            self.send(self.reps[d].resync(self.now))
        start = self.now
        self.run(2.0)
        for i, d in enumerate(self.ids):
            self.maps[d].set_agent(d, (0, i))
        self.run(seconds - 2.0, start)

    def run(self, seconds: float, visits_from: float | None = None, dt: float = 0.05) -> None:
        start = self.now
        next_tick = {d: self.now + self.rng.random() for d in self.ids}
        while self.now < start + seconds:
            self.now += dt
            self.deliver()
            for k, p in enumerate(POINTS if visits_from is not None else ()):
                t = visits_from + 5 + 6 * k
                for j in range(3):  # racers arrive 1.5 s apart; one who heard the visit stays away
                    d = self.ids[(3 * k + j) % len(self.ids)]
                    if t + 1.5 * j <= self.now < t + 1.5 * j + dt and p not in self.maps[d].visited:
                        self.maps[d].mark_visited(p, d)
            for d in self.ids:
                if self.now >= next_tick[d]:
                    next_tick[d] += 1.0
                    self.send(self.reps[d].tick(self.now))
                else:
                    self.send(self.reps[d].poll(self.now))

    def background(self) -> int:
        return self.sent[Kind.DIGEST] + self.sent[Kind.REPAIR]

    def converged(self) -> bool:
        ref = self.maps[self.ids[0]].content()[1:]
        return all(m.content()[1:] == ref for m in self.maps.values())


@pytest.fixture(scope="module")
def runs() -> dict[float, LaggyNet]:
    out = {}
    for latency in (0.02, 1.5, 3.0):
        net = LaggyNet(latency)
        net.mission()
        out[latency] = net
    return out


def test_maps_converge_on_a_fast_and_on_a_slow_broker(runs):
    for net in runs.values():
        assert net.converged()
        assert all(set(m.visited) == set(POINTS) for m in net.maps.values())


def test_background_traffic_stays_flat_when_the_broker_slows_down(runs):
    fast, slow, slower = (runs[t].background() for t in (0.02, 1.5, 3.0))
    n = len(IDS)
    # 12 start-ups with differing maps and 5 visits raced for by three drones each. The
    # protocol before this test sent 114 digests and repairs here, 511 at 1.5 s and 2653
    # at 3 s of latency: a storm that grows with the congestion that causes it.
    assert fast <= 6 * n, runs[0.02].sent
    assert slow <= 15 * n, runs[1.5].sent
    assert slower <= 1.25 * slow, (runs[1.5].sent, runs[3.0].sent)


def test_converged_swarm_sends_about_one_digest_per_round():
    """Once the maps agree, a digest heard from anyone counts as one's own."""
    net = LaggyNet(0.02, digest_idle_s=4.0)
    net.mission(seconds=45.0)
    before = net.sent[Kind.DIGEST]
    net.run(20.0)
    assert net.converged()
    quiet = net.sent[Kind.DIGEST] - before
    rounds = 20.0 / 4.0
    assert quiet <= 2 * rounds + 2, quiet  # not one per drone (12) per round


def test_lag_is_measured_on_authentic_own_echoes_only():
    net = LaggyNet(0.0, n=2)
    rep, smap = net.reps["d0"], net.maps["d0"]
    smap.set_agent("d0", (1, 1))
    out = rep.state()
    rep.receive(out.topic, out.payload, False, net.now + 0.7)
    assert rep.lag == pytest.approx(0.7, abs=1e-3)
    assert rep.grace == pytest.approx(max(net.cfg.repair_grace_s, 1.4), abs=1e-2)
    assert rep.slot == pytest.approx(net.cfg.repair_jitter_s + 1.4, abs=1e-2)
    forged = out.payload[:-1] + bytes([out.payload[-1] ^ 1])
    rep.receive(out.topic, forged, False, net.now + 60.0)  # bad MAC: not ours
    rep.receive(out.topic, rep.state().payload, True, net.now + 60.0)  # retained: old copy
    assert rep.lag == pytest.approx(0.7, abs=1e-3)
    # the estimate decays (half-life 10 s) when echoes come back quickly again
    net.now += 20.0
    rep.receive(out.topic, rep.state().payload, False, net.now)
    assert rep.lag < 0.7 / 3


def test_answer_turns_are_one_order_shared_by_every_drone():
    net = LaggyNet(0.0, n=8)
    for d in net.ids:
        net.send(net.reps[d].resync(net.now))
    net.deliver()  # everybody has heard everybody
    key, requester = b"r7", "d3"
    ranks = sorted(
        int(net.reps[d]._turn(key, requester, net.now) // net.reps[d].slot)
        for d in net.ids
        if d != requester
    )
    assert ranks == list(range(len(net.ids) - 1))


def test_identical_request_digest_gets_no_answer_and_different_one_does():
    net = LaggyNet(0.0, n=2)
    a, b = net.reps["d0"], net.reps["d1"]
    for d in ("d0", "d1"):
        net.maps[d].add_point((3, 3), 0.5, "x", stamp=1.0)
    req = b.digest(request=True, now=net.now)
    a.receive(req.topic, req.payload, False, net.now)
    assert a._pending.digest_due is None and not a._pending.repair
    net.maps["d1"].add_point((9, 9), 0.5, "x", stamp=2.0)  # d1 now holds more than d0
    req = b.digest(request=True, now=net.now)
    assert isinstance(a.receive(req.topic, req.payload, False, net.now).body, Digest)
    assert a._pending.digest_due is not None  # d0 asks d1 to repair it


def test_goodbye_stops_the_state_heartbeat_until_the_next_tick():
    """After a goodbye the peers release the drone's targets; a heartbeat would bring its
    last target back to them."""
    net = LaggyNet(0.0, n=2)
    rep = net.reps["d0"]
    net.maps["d0"].set_agent("d0", (1, 1), target=(5, 5))
    assert rep.goodbye().kind == Kind.WILL
    kinds = [o.kind for t in range(10) for o in rep.poll(net.now + t)]
    assert Kind.STATE not in kinds
    assert [o.kind for o in rep.resync(net.now + 11)][0] == Kind.WILL  # stays offline
    back = [o.kind for o in rep.tick(net.now + 12)]
    assert back[:2] == [Kind.BIRTH, Kind.STATE]
    assert Kind.STATE in [o.kind for o in rep.poll(net.now + 20)]


def test_a_visit_goes_out_at_the_next_poll_not_the_next_tick():
    net = LaggyNet(0.0, n=2)
    rep, smap = net.reps["d0"], net.maps["d0"]
    smap.set_agent("d0", (1, 1))
    rep.tick(net.now)
    smap.mark_visited((4, 4), "d0")
    outs = rep.poll(net.now + 0.05)
    events = [o for o in outs if o.kind == Kind.EVENTS]
    assert len(events) == 1 and smap.pending() == 0
    assert [o.kind for o in outs][:2] == [Kind.TRACK, Kind.EVENTS]  # the evidence first
    other = net.reps["d1"]
    for o in outs:
        other.receive(o.topic, o.payload, False, net.now + 0.05)
    assert (4, 4) in net.maps["d1"].visited
