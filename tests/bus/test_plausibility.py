"""One compromised drone cannot end the coverage (issue 14 item 11): a visit heard from
the network counts only once the drone it names reported standing on that cell itself
(its STATE frames or its retained TRACK). Honest visits still count, in any order of
arrival, and the merge stays convergent; held-back claims are bounded and counted."""

from __future__ import annotations

import asyncio
import random

from hypothesis import given, settings
from hypothesis import strategies as st

from companion.bus import BusConfig, HybridClock, Keyring, PeerBus, Replicator, SharedMap, VisitInfo
from companion.bus.codec import Kind, Records, State, Track
from companion.bus.shared_map import HELD_LIMIT, TRACK_LIMIT
from companion.bus.sync import ROUTES, Outgoing, drone_topic

IDS = ["d0", "d1", "d2", "d3"]
KEYS = Keyring.generate(IDS)
POINTS = [(1, 1), (1, 5), (1, 8), (4, 2), (4, 6), (6, 9), (8, 1), (8, 4), (9, 8)]


class Swarm:
    """In-process drones that hear every frame; `hold` keeps frames back to reorder them."""

    def __init__(self, n: int = 3, seed: int = 0) -> None:
        self.t = 1.75e9
        self.ids = IDS[:n]
        self.cfg = BusConfig(keyring=KEYS, mission="plaus", persist_state=False)
        self.maps = {
            d: SharedMap(10, 10, owner=d, clock=HybridClock(wall=lambda: self.t)) for d in self.ids
        }
        self.reps = {
            d: Replicator(self.cfg, d, self.maps[d], random.Random(seed)) for d in self.ids
        }
        for i, d in enumerate(self.ids):
            self.maps[d].set_agent(d, (0, i))
            for p in POINTS:  # the mission's points, the same stamp everywhere
                self.maps[d].add_point(p, 1.0, "mission", stamp=0.0)

    def deliver(self, outs, to=None) -> None:
        for o in outs:
            for d in to or self.ids:
                self.reps[d].receive(o.topic, o.payload, False, self.t)

    def step(self, dt: float = 0.5) -> None:
        self.t += dt
        for d in self.ids:
            self.deliver(self.reps[d].tick(self.t))

    def fly(self, d: str, cell) -> None:
        """d flies to `cell` and visits it (as the service does: telemetry, then the tick)."""
        self.maps[d].set_agent(d, cell)
        if cell in self.maps[d].unvisited():
            self.maps[d].mark_visited(cell, d)

    def frame(self, sender: str, kind: Kind, body) -> Outgoing:
        leaf, qos, retain = ROUTES[kind]
        return Outgoing(
            drone_topic(self.cfg.prefix, sender, leaf),
            self.reps[sender].sealer.seal(kind, body),
            qos,
            retain,
            kind,
        )


def test_a_single_forged_events_frame_does_not_end_the_coverage():
    sw = Swarm(3)
    sw.step()
    # d2 is taken over: with its valid credentials it claims every point, in its own name
    # and in its peers' names (a relay: REPAIR frames carry other drones' visits)
    claims = [(p, VisitInfo("d2", sw.t)) for p in POINTS]
    sw.deliver([sw.frame("d2", Kind.EVENTS, Records([], claims))], to=["d0", "d1"])
    sw.deliver(
        [sw.frame("d2", Kind.REPAIR, Records([], [(p, VisitInfo("d1", sw.t)) for p in POINTS]))],
        to=["d0"],
    )
    for d in ("d0", "d1"):
        assert sw.maps[d].visited == {}
        assert sw.maps[d].unvisited() == set(POINTS)  # nobody goes home
    assert sw.reps["d0"].counters.rejected["implausible_visit"] == 2 * len(POINTS)
    assert sw.reps["d1"].counters.rejected["implausible_visit"] == len(POINTS)
    # the honest drones cover 5 points; those visits count everywhere, d2's claims never do
    for cell in POINTS[:3]:
        sw.fly("d0", cell)
        sw.step()
    for cell in POINTS[3:5]:
        sw.fly("d1", cell)
        sw.step()
    for d in ("d0", "d1"):
        assert set(sw.maps[d].visited) == set(POINTS[:5])
        assert {v.by for v in sw.maps[d].visited.values()} == {"d0", "d1"}
        assert sw.maps[d].unvisited() == set(POINTS[5:])
    # what is still held is bounded, and only what could still matter
    assert all(c in POINTS for c, _ in sw.maps["d0"].held_visits())


def test_a_visit_counts_once_the_visitor_reported_the_cell_in_any_order():
    sw = Swarm(2)
    sw.maps["d1"].set_agent("d1", (4, 6))
    sw.maps["d1"].mark_visited((4, 6), "d1")
    outs = sw.reps["d1"].tick(sw.t)
    kinds = [o.kind for o in outs]
    assert kinds.index(Kind.TRACK) < kinds.index(Kind.EVENTS)  # the evidence is sent first
    events = [o for o in outs if o.kind == Kind.EVENTS]
    rest = [o for o in outs if o.kind != Kind.EVENTS]
    sw.deliver(events, to=["d0"])  # the visit overtakes its evidence
    assert (4, 6) not in sw.maps["d0"].visited and sw.maps["d0"].n_held == 1
    sw.deliver(rest, to=["d0"])
    assert sw.maps["d0"].visited[(4, 6)].by == "d1" and sw.maps["d0"].n_held == 0


def test_a_state_frame_is_evidence_too():
    sw = Swarm(2)
    sw.deliver([sw.frame("d1", Kind.STATE, State((8, 4)))], to=["d0"])
    sw.deliver(
        [sw.frame("d1", Kind.EVENTS, Records([], [((8, 4), VisitInfo("d1", sw.t))]))], to=["d0"]
    )
    assert (8, 4) in sw.maps["d0"].visited
    sw.deliver([sw.frame("d1", Kind.TRACK, Track(((9, 8),)))], to=["d0"])
    sw.deliver(
        [sw.frame("d1", Kind.REPAIR, Records([], [((9, 8), VisitInfo("d1", sw.t))]))], to=["d0"]
    )
    assert (9, 8) in sw.maps["d0"].visited
    # a TRACK heard from d0's peer d1 says nothing about d2: relayed claims for d2 stay held
    sw.deliver(
        [sw.frame("d1", Kind.REPAIR, Records([], [((1, 1), VisitInfo("d2", sw.t))]))], to=["d0"]
    )
    assert (1, 1) not in sw.maps["d0"].visited


def test_the_owners_own_visits_always_count():
    m = SharedMap(10, 10, owner="me")
    assert m.mark_visited((3, 3), "me")
    assert (3, 3) in m.visited and list(m.own_visits) == [(3, 3)]


def test_a_late_joiner_gets_the_evidence_and_converges():
    sw = Swarm(4, seed=3)
    late = sw.ids.pop()
    for d, cell in zip(sw.ids, POINTS[:3], strict=True):
        sw.fly(d, cell)
    for _ in range(3):
        sw.step()
    sw.ids.append(late)  # no retained frames in-process: the request digest brings the tracks
    sw.deliver(sw.reps[late].resync(sw.t))
    for _ in range(8):
        sw.step(0.3)
    assert set(sw.maps[late].visited) == set(POINTS[:3])
    assert sw.maps[late].content()[1:] == sw.maps["d0"].content()[1:]


@settings(max_examples=60, deadline=None)
@given(st.randoms(use_true_random=False), st.integers(0, 3))
def test_convergence_with_reordering_and_duplicates(rnd, dup):
    """Every frame of a mission, delivered to a fresh receiver in any order, any number of
    times, gives the same map (and the same held-back claims)."""
    sw = Swarm(3, seed=1)
    frames: list[Outgoing] = []
    for k, cell in enumerate(POINTS[:6]):
        d = sw.ids[k % 3]
        sw.fly(d, cell)
        sw.t += 0.5
        frames += [o for o in sw.reps[d].tick(sw.t) if o.kind != Kind.DIGEST]
    frames.append(
        sw.frame("d2", Kind.EVENTS, Records([], [(p, VisitInfo("d2", 1.0)) for p in POINTS]))
    )

    def receive(order) -> tuple:
        m = SharedMap(10, 10, owner="rx", clock=HybridClock(wall=lambda: sw.t))
        for p in POINTS:
            m.add_point(p, 1.0, "mission", stamp=0.0)
        rep = Replicator(
            BusConfig(
                keyring=Keyring(
                    {
                        **{d: KEYS.key(d) for d in IDS},
                        "rx": b"r" * 32,
                        "operator": KEYS.key("operator"),
                    }
                ),
                mission="plaus",
                replay_window_s=3600.0,
                persist_state=False,
            ),
            "rx",
            m,
        )
        for o in order:
            rep.receive(o.topic, o.payload, False, sw.t)
        return m.content()[1:], tuple(m.held_visits())

    reference = receive(frames)
    shuffled = frames + [frames[i % len(frames)] for i in range(dup * len(frames) // 2)]
    rnd.shuffle(shuffled)
    assert receive(shuffled) == reference
    (_, visited), held = reference
    assert {c for c, _ in visited} == set(POINTS[:6])
    assert held and all(v.by == "d2" for _, v in held)  # the forged claims, held in every order


def test_held_claims_and_tracks_are_bounded():
    m = SharedMap(200, 200, owner="me")
    liar = [((r, c), VisitInfo("liar", 1.0)) for r in range(80) for c in range(80)]
    verdicts = [m.offer_visit(c, v) for c, v in liar]
    assert verdicts.count("held") == len(liar)
    assert m.n_held == HELD_LIMIT == len(m.held_visits())
    assert m.visited == {}
    m.record_track("walker", [(r, c) for r in range(100) for c in range(100)])
    assert len(m.tracks["walker"]) == TRACK_LIMIT
    assert (
        m.offer_visit((99, 99), VisitInfo("walker", 1.0)) == "merged"
    )  # the latest cells are kept
    assert m.offer_visit((0, 0), VisitInfo("walker", 1.0)) == "held"  # the oldest went


async def test_forged_visits_through_mosquitto_and_a_restart(make_cfg, until):
    """Over a real broker: d3 (compromised) claims every point; d1 and d2 ignore it, count
    d1's real visit, and a restarted d1 gets its own evidence back from the broker."""
    cfg = make_cfg()
    maps = {d: SharedMap(10, 10, owner=d) for d in ("d1", "d2", "d3")}
    for m in maps.values():
        for p in POINTS:
            m.add_point(p, 1.0, "mission", stamp=0.0)
    buses = {d: PeerBus(cfg, d, maps[d]) for d in maps}
    for b in buses.values():
        await b.__aenter__()
    try:
        assert all([await b.wait_connected(5) for b in buses.values()])
        await buses["d3"].publish_state((0, 0))
        rep3 = buses["d3"].replicator  # d3 claims everything in one frame, never having been there
        claims = Records([], [(p, VisitInfo("d3", maps["d3"].clock.now())) for p in POINTS])
        await buses["d3"].publish(
            [
                Outgoing(
                    drone_topic(cfg.prefix, "d3", "events"),
                    rep3.sealer.seal(Kind.EVENTS, claims),
                    1,
                    False,
                    Kind.EVENTS,
                )
            ]
        )
        maps["d1"].set_agent("d1", POINTS[0])
        maps["d1"].mark_visited(POINTS[0], "d1")
        await buses["d1"].publish_state()
        await until(lambda: POINTS[0] in maps["d2"].visited, 5, "d1's visit at d2")
        await until(
            lambda: buses["d2"].counters.rejected["implausible_visit"] >= len(POINTS) - 1,
            5,
            "d3's claims held at d2",
        )
        assert set(maps["d2"].visited) == {POINTS[0]}
        await buses["d1"].close()
        # d1 restarts with an empty map; the retained TRACK gives it back its own evidence
        fresh = SharedMap(10, 10, owner="d1")
        for p in POINTS:
            fresh.add_point(p, 1.0, "mission", stamp=0.0)
        buses["d1"] = PeerBus(cfg, "d1", fresh)
        await buses["d1"].__aenter__()
        await until(lambda: POINTS[0] in fresh.own_visits, 5, "own track back from the broker")
        await until(lambda: POINTS[0] in fresh.visited, 10, "own visit back through the repairs")
        assert set(fresh.visited) == {POINTS[0]}
    finally:
        await asyncio.gather(*(b.close() for b in buses.values()))
