"""Replicator, in-process: swarms converge under loss, duplication and reordering, late
joiners catch up, and hostile payloads are counted and never merged."""

from __future__ import annotations

import random

import pytest

from companion.bus import BusConfig, HybridClock, Keyring, Replicator, SharedMap
from companion.bus.codec import Command, Kind, Records, State, Track, encode
from companion.bus.security import MAC_LEN, Sealer
from companion.bus.shared_map import PointInfo, VisitInfo

KEYS = Keyring.generate([f"d{i}" for i in range(8)])


class Net:
    """Broadcast medium: QoS-0 frames may be lost, everything may be duplicated or reordered."""

    def __init__(self, n: int, rows=12, cols=12, loss=0.0, seed=0, scheme="delta", **kw):
        self.cfg = BusConfig(keyring=KEYS, scheme=scheme, digest_period_s=2.0, **kw)
        self.rng = random.Random(seed)
        self.loss = loss
        self.ids = [f"d{i}" for i in range(n)]
        self.now = 1.7e9
        # every drone's HLC follows the simulated time
        self.maps = {
            d: SharedMap(rows, cols, owner=d, clock=HybridClock(wall=lambda: self.now))
            for d in self.ids
        }
        self.reps = {
            d: Replicator(self.cfg, d, self.maps[d], random.Random(seed + i))
            for i, d in enumerate(self.ids)
        }
        self.queue: list = []

    def send(self, outs):
        for o in outs:
            if o.qos == 0 and self.rng.random() < self.loss:
                continue
            self.queue.append(o)
            if self.rng.random() < 0.2:
                self.queue.append(o)  # duplicate

    def flush(self, reorder=True):
        q, self.queue = self.queue, []
        if reorder:
            self.rng.shuffle(q)
        for o in q:
            for d in self.ids:
                self.reps[d].receive(o.topic, o.payload, False, self.now)

    def step(self, dt=0.5):
        self.now += dt
        for d in self.ids:
            self.send(self.reps[d].tick(self.now))
        self.flush()

    def converged(self) -> bool:
        ref = self.maps[self.ids[0]].content()[1:]
        return all(m.content()[1:] == ref for m in self.maps.values())


def test_swarm_converges_despite_loss_duplicates_and_reordering():
    net = Net(5, loss=0.3, seed=1)
    for i, d in enumerate(net.ids):
        net.maps[d].set_agent(d, (i, i))
    rng = random.Random(7)
    for t in range(30):
        d = net.ids[t % 5]
        cell = (rng.randrange(12), rng.randrange(12))
        net.maps[d].add_point(cell, rng.random(), d)
        if t % 3 == 0:
            net.maps[net.ids[(t + 1) % 5]].mark_visited(cell, net.ids[(t + 1) % 5])
        net.step()
    for _ in range(20):  # quiet period: digests and repairs heal what QoS-0 loss dropped
        net.step()
    assert net.converged()
    assert len(net.maps["d0"].found) > 20
    for d in net.ids:  # everybody knows where everybody is
        assert set(net.maps[d].agents) == set(net.ids)


def test_periodic_digests_heal_a_partition():
    """d3 hears nothing (QoS 1 included) for a while and never reconnects: only the
    periodic digests and repairs can bring it back, once the grace period has passed."""
    net = Net(4, seed=5)
    for d in net.ids:
        net.maps[d].set_agent(d, (0, 0))
    cut = net.ids.pop()  # d3 stops hearing; what it says still reaches the others
    for t in range(6):
        net.maps[net.ids[t % 3]].add_point((t, 1), 0.7, net.ids[t % 3])
        net.now += 0.5
        for d in [*net.ids, cut]:
            net.send(net.reps[d].tick(net.now))
        net.flush()
    assert len(net.maps[cut].found) == 0
    net.ids.append(cut)
    for _ in range(16):  # 8 s: digest rounds every 2 s, grace 2 s
        net.step()
    assert net.converged()
    assert sum(r.counters.accepted for r in net.reps.values()) > 0
    assert len(net.maps[cut].found) == 6


def test_late_joiner_catches_up_through_digest_and_repairs():
    net = Net(4, seed=2)
    late = net.ids[-1]
    net.ids.remove(late)
    for d in net.ids:
        net.maps[d].set_agent(d, (0, 0))
        for c in range(6):
            net.maps[d].add_point((c, int(d[1])), 0.8, d)
    for _ in range(3):
        net.step()
    net.ids.append(late)
    net.maps[late].set_agent(late, (5, 5))
    net.send(net.reps[late].resync(net.now))
    net.flush()
    repairs_before = sum(r.counters.accepted for r in net.reps.values())
    for _ in range(3):
        net.step(0.3)
    assert net.maps[late].content()[1:] == net.maps["d0"].content()[1:]
    assert sum(r.counters.accepted for r in net.reps.values()) > repairs_before


def test_repairs_are_suppressed_when_someone_else_answered():
    net = Net(6, seed=3, repair_jitter_s=1.0)
    for d in net.ids:
        net.maps[d].set_agent(d, (0, 0))
    net.maps["d0"].add_point((3, 3), 0.9, "d0")
    for _ in range(2):
        net.step()
    newbie = SharedMap(12, 12, owner="d7", clock=HybridClock(wall=lambda: net.now))
    rep = Replicator(net.cfg, "d7", newbie)
    newbie.set_agent("d7", (1, 1))
    net.ids.append("d7")
    net.maps["d7"], net.reps["d7"] = newbie, rep
    net.send(rep.resync(net.now))
    net.flush()
    sent = []
    for _ in range(12):  # step time without ticks, collecting repairs
        net.now += 0.1
        for d in net.ids:
            outs = net.reps[d].poll(net.now)
            sent += [o for o in outs if o.kind == Kind.REPAIR]
            net.send(outs)
        net.flush(reorder=False)
    assert (3, 3) in newbie.found
    assert 1 <= len(sent) < 6  # not every one of the six peers answered


def test_naive_scheme_also_converges():
    net = Net(3, scheme="naive", seed=4)
    for i, d in enumerate(net.ids):
        net.maps[d].set_agent(d, (i, 0))
        net.maps[d].add_point((i, 5), 0.7, d)
    net.step()
    assert net.converged() and all(len(m.agents) == 3 for m in net.maps.values())


def _frames(net):
    rep = net.reps["d0"]
    sealer = Sealer("d1", KEYS, net.cfg.prefix, net.maps["d1"].clock)
    good = sealer.seal(Kind.EVENTS, Records([((2, 2), PointInfo(0.5, "d1", 1.0))], []))
    topic = f"{net.cfg.prefix}/drones/d1/events"
    return rep, sealer, good, topic


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda s, g: g[: len(g) // 2], "truncated"),
        (lambda s, g: bytes([1]) + g[1:], "bad_version"),  # a version-1 frame
        (lambda s, g: g[:-1] + bytes([g[-1] ^ 0xFF]), "unauthenticated"),
        (
            lambda s, g: (
                encode(Kind.EVENTS, "d1", 10**15, Records([((2, 2), PointInfo(0.5, "d1", 1.0))]))
                + b"\0" * MAC_LEN
            ),
            "unauthenticated",
        ),
        (lambda s, g: b"\x01" * 80_000, "oversized"),
        (
            lambda s, g: s.seal(Kind.EVENTS, Records([((99, 2), PointInfo(0.5, "d1", 1.0))])),
            "out_of_range",
        ),
        (lambda s, g: s.seal(Kind.STATE, State((1, 1))), "wrong_topic"),
        (lambda s, g: g + b"x", "unauthenticated"),  # trailing garbage shifts the MAC
    ],
)
def test_hostile_payloads_are_counted_and_never_merged(mutate, reason):
    net = Net(2)
    rep, sealer, good, topic = _frames(net)
    before = net.maps["d0"].content()
    assert rep.receive(topic, mutate(sealer, good), False, net.now) is None
    assert rep.counters.rejected[reason] == 1
    assert net.maps["d0"].content() == before
    assert rep.counters.accepted == 0


def test_replayed_frame_is_dropped():
    net = Net(2)
    rep, _, good, topic = _frames(net)
    assert rep.receive(topic, good, False, net.now) is not None
    assert rep.receive(topic, good, False, net.now) is None
    assert rep.counters.rejected["replayed"] == 1 and rep.counters.accepted == 1


def test_operator_topic_only_carries_operator_commands():
    net = Net(2)
    rep, sealer, good, _ = _frames(net)
    assert rep.receive(f"{net.cfg.prefix}/ops/command", good, False, net.now) is None
    assert rep.counters.rejected["wrong_topic"] == 1
    assert rep.receive("elsewhere/drones/d1/events", good, False, net.now) is None
    assert rep.counters.rejected["wrong_topic"] == 2


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_FUZZ = Net(2)
_LEAVES = ["state", "events", "digest", "repair", "presence", "snapshot", "status", "track", "x"]


@settings(max_examples=300, deadline=None)
@given(
    st.sampled_from(_LEAVES),
    st.sampled_from(["d1", "d0", "operator", "zz"]),
    st.binary(max_size=200),
    st.booleans(),
)
def test_receive_never_raises_and_never_merges_garbage(leaf, sender, payload, retained):
    rep = _FUZZ.reps["d0"]
    before = _FUZZ.maps["d0"].content()
    topic = (
        f"{_FUZZ.cfg.prefix}/ops/command"
        if sender == "operator" and leaf == "x"
        else f"{_FUZZ.cfg.prefix}/drones/{sender}/{leaf}"
    )
    assert rep.receive(topic, payload, retained, _FUZZ.now) is None
    assert _FUZZ.maps["d0"].content() == before


def test_swapping_in_the_mission_map_recovers_what_the_placeholder_dropped():
    """The service starts with a 1 x 1 placeholder map and swaps in the mission's grid."""
    net = Net(3, seed=6)
    for d in net.ids:
        net.maps[d].set_agent(d, (0, 0))
    small = SharedMap(1, 1, owner="d2", clock=HybridClock(wall=lambda: net.now))
    net.reps["d2"].smap = small
    net.maps["d2"] = small
    net.maps["d0"].add_point((5, 5), 0.8, "d0")
    net.step()
    assert net.reps["d2"].counters.rejected["out_of_range"] >= 1  # did not fit the placeholder
    big = SharedMap(12, 12, clock=HybridClock(wall=lambda: net.now))
    net.reps["d2"].smap = big
    net.maps["d2"] = big
    assert big.owner == "d2" and big.clock is small.clock  # the stamps keep increasing
    big.set_agent("d2", (1, 1))
    for _ in range(3):
        net.step(0.3)
    assert (5, 5) in big.found


_BODIES = st.one_of(
    st.builds(
        Track,
        st.lists(st.tuples(st.integers(0, 0xFFFE), st.integers(0, 0xFFFE)), max_size=6).map(tuple),
    ),
    st.builds(
        Records,
        st.just([]),
        st.lists(
            st.tuples(
                st.tuples(st.integers(0, 0xFFFE), st.integers(0, 0xFFFE)),
                st.builds(
                    VisitInfo,
                    st.from_regex(r"[A-Za-z0-9_-]{1,32}", fullmatch=True),
                    st.integers(0, 2**62).map(lambda us: us / 1e6),
                ),
            ),
            max_size=6,
        ),
    ),
    st.builds(
        Command,
        st.sampled_from(["start", "abort"]),
        st.text(max_size=30),
        st.just(""),
        st.just(""),
        st.integers(0, 2**64 - 1),
    ).map(
        lambda c: Command(
            c.action,
            c.mission if c.action == "start" else "",
            "rtl" if c.action == "abort" else "",
            "",
            c.not_after_us,
        )
    ),
)


@settings(max_examples=200, deadline=None)
@given(
    _BODIES,
    st.sampled_from(["track", "events", "repair", "state", "command"]),
    st.integers(0, 2**64 - 1),
    st.data(),
)
def test_authentic_hostile_frames_are_counted_never_raise(body, leaf, stamp, data):
    """A compromised peer (or the operator key) sends well-signed nonsense: any stamp, cells
    outside the grid, a track or a command where it does not belong, mutated bytes."""
    net = Net(2)
    rep = net.reps["d0"]
    sender = "operator" if isinstance(body, Command) else "d1"
    kind = {Track: Kind.TRACK, Records: Kind.EVENTS, Command: Kind.COMMAND}[type(body)]
    frame = bytearray(
        Sealer(sender, KEYS, net.cfg.prefix, HybridClock()).seal(kind, body, stamp_us=stamp)
    )
    if data.draw(st.booleans()):
        i = data.draw(st.integers(0, len(frame) - 1))
        frame[i] ^= data.draw(st.integers(1, 255))
    topic = (
        f"{net.cfg.prefix}/ops/command"
        if leaf == "command"
        else f"{net.cfg.prefix}/drones/{sender}/{leaf}"
    )
    before = net.maps["d0"].content()
    m = rep.receive(topic, bytes(frame), data.draw(st.booleans()), net.now)
    counted = rep.counters.accepted + rep.counters.dropped
    assert counted >= 1
    if m is None or isinstance(body, Command):
        assert net.maps["d0"].content() == before


def test_unchanged_state_is_not_resent_each_tick_but_kept_alive_by_the_heartbeat():
    """Scheme delta: a tick whose cell and target did not change sends no STATE; the
    heartbeat does, every stale_timeout_s / 2.5; a drone back from its goodbye does at once."""
    net = Net(1, stale_timeout_s=5.0)
    rep, sm = net.reps["d0"], net.maps["d0"]
    sm.set_agent("d0", (1, 1), (2, 2))

    def states(outs):
        return [o for o in outs if o.kind == Kind.STATE]

    assert len(states(rep.tick(net.now))) == 1
    net.now += 1.0
    assert states(rep.tick(net.now, state=False)) == []
    net.now += 1.0  # 2 s = 5 / 2.5 since the last STATE: the heartbeat is due
    assert len(states(rep.tick(net.now, state=False))) == 1
    rep.goodbye()
    net.now += 0.1
    back = rep.tick(net.now, state=False)
    assert [o.kind for o in back][:2] == [Kind.BIRTH, Kind.STATE]
    naive = Net(1, scheme="naive")
    naive.maps["d0"].set_agent("d0", (1, 1))
    assert [o.kind for o in naive.reps["d0"].tick(naive.now, state=False)] == [Kind.SNAPSHOT]
