"""Wall-clock steps of +-120 s (issue 14 item 5): a drone whose wall clock steps neither
locks itself out nor gets locked out, an operator abort is obeyed whatever the clocks
say, and a stale start is still refused. Injected wall clocks step mid-stream; the frames
go through the real codec, Verifier and Replicator (PeerBus over Mosquitto at the end)."""

from __future__ import annotations

import asyncio
import time

import pytest

from companion.bus import BusConfig, HybridClock, Keyring, PeerBus, Replicator, SharedMap
from companion.bus.codec import Command, Kind
from companion.bus.security import OPERATOR, Sealer
from companion.bus.sync import command_topic

IDS = ["d0", "d1", "d2"]
KEYS = Keyring.generate(IDS)
US = 1_000_000


class Swarm:
    """Three drones and an operator on one simulated time line `t`; each wall clock is
    `t + offset[who]` (a step changes the offset), each monotonic clock is `t`."""

    def __init__(self) -> None:
        self.t = 1.75e9
        self.offset = dict.fromkeys([*IDS, OPERATOR], 0.0)
        self.cfg = BusConfig(keyring=KEYS, mission="steps", persist_state=False)
        self.clocks = {d: self._clock(d) for d in [*IDS, OPERATOR]}
        self.maps = {d: SharedMap(10, 10, owner=d, clock=self.clocks[d]) for d in IDS}
        self.reps = {d: Replicator(self.cfg, d, self.maps[d]) for d in IDS}
        self.op = Sealer(OPERATOR, KEYS, self.cfg.prefix, self.clocks[OPERATOR])
        self.commands: dict[str, list[Command]] = {d: [] for d in IDS}
        for i, d in enumerate(IDS):
            self.maps[d].set_agent(d, (i, 0))

    def _clock(self, who: str) -> HybridClock:
        return HybridClock(wall=lambda: self.t + self.offset[who], mono=lambda: self.t)

    def deliver(self, outs, to=IDS) -> None:
        for o in outs:
            for d in to:
                rep = self.reps[d]
                m = rep.receive(o.topic, o.payload, False, rep.smap.clock.physical())
                if m is not None and isinstance(m.body, Command):
                    self.commands[d].append(m.body)

    def tick(self, dt: float = 1.0) -> None:
        self.t += dt
        outs = [o for d in IDS for o in self.reps[d].tick(self.reps[d].smap.clock.physical())]
        self.deliver(outs)

    def command(self, cmd: Command, stamp_us: int | None = None) -> None:
        from companion.bus.sync import Outgoing

        frame = self.op.seal(Kind.COMMAND, cmd, stamp_us=stamp_us)
        self.deliver([Outgoing(command_topic(self.cfg.prefix), frame, 1, False, Kind.COMMAND)])

    def skew_refusals(self) -> int:
        return sum(r.counters.rejected["clock_skew"] for r in self.reps.values())

    def stamp_at(self, observer: str, about: str) -> float:
        return self.maps[observer].agents[about].stamp


def test_a_stepped_wall_clock_is_absorbed_by_the_hlc():
    t, step = [1000.0], [0.0]
    clock = HybridClock(wall=lambda: t[0] + step[0], mono=lambda: t[0])
    a = clock.now_us()
    for offset in (-120.0, 0.0, +120.0):
        step[0] = offset
        t[0] += 1.0
        b = clock.now_us()
        assert b > a and abs(b - (a + US)) < 10  # one second later, whatever the wall clock says
        a = b
    assert clock.steps == 3  # back; forward onto the true time again (followed); forward past it
    t[0] += 0.25
    step[0] = 120.3  # drift and slews of the stepped wall clock are not followed...
    assert abs(clock.now_us() - (a + US // 4)) < 10
    step[0] = 0.4  # ...but once it agrees again (within 1 s) it is followed again
    t[0] += 1.0
    assert clock.now_us() == int((t[0] + 0.4) * US)


@pytest.mark.parametrize("step", [-120.0, +120.0])
def test_a_drone_whose_clock_steps_keeps_hearing_and_being_heard(step):
    sw = Swarm()
    for _ in range(3):
        sw.tick()
    sw.offset["d1"] = step  # d1's wall clock steps mid-mission
    before = {d: sw.stamp_at(d, "d1") for d in ("d0", "d2")}
    heard = sw.stamp_at("d1", "d0")
    for _ in range(3):
        sw.tick()
    assert sw.skew_refusals() == 0
    assert all(sw.stamp_at(d, "d1") > before[d] for d in ("d0", "d2"))  # peers take d1's news
    assert sw.stamp_at("d1", "d0") > heard  # d1 takes its peers' news
    assert sw.clocks["d1"].steps == 1
    # d1's stamps stayed on the swarm's time line (within the simulated second of a tick)
    assert abs(sw.stamp_at("d0", "d1") - sw.t) < 1.0
    # a peer that falls silent still goes stale at d1, on d1's physical clock
    sw.reps["d1"].smap.stale(sw.clocks["d1"].physical(), 5.0)
    assert not sw.maps["d1"].stale_ids
    sw.t += 6.0
    assert sw.maps["d1"].stale(sw.clocks["d1"].physical(), 5.0) == {"d0", "d2"}


@pytest.mark.parametrize("step", [-120.0, +120.0])
def test_abort_and_fresh_start_obeyed_stale_start_refused_after_a_step(step):
    sw = Swarm()
    sw.tick()
    sw.offset["d1"] = step
    sw.tick()
    sw.command(Command("abort", abort_action="rtl"))
    assert [c.action for c in sw.commands["d1"]] == ["abort"]
    sw.t += 0.5
    sw.command(Command("start", 'name = "m"\n'))
    assert [c.action for c in sw.commands["d1"]] == ["abort", "start"]
    sw.t += 0.5
    sw.command(Command("start", 'name = "m"\n'), stamp_us=int((sw.t - 40.0) * US))  # 40 s old
    assert [c.action for c in sw.commands["d1"]] == ["abort", "start"]
    assert sw.reps["d1"].counters.rejected["stale_command"] == 1
    assert sw.skew_refusals() == 0


@pytest.mark.parametrize("op_step", [-3600.0, -120.0, +120.0, +3600.0])
def test_an_abort_is_obeyed_whatever_the_operators_clock_says(op_step):
    sw = Swarm()
    sw.tick()
    sw.offset[OPERATOR] = op_step
    sw.clocks[OPERATOR] = sw._clock(
        OPERATOR
    )  # the CLI is a new process: its clock reads the stepped wall
    sw.op = Sealer(OPERATOR, KEYS, sw.cfg.prefix, sw.clocks[OPERATOR])
    sw.command(Command("abort", abort_action="land"))
    assert all([c.abort_action for c in sw.commands[d]] == ["land"] for d in IDS)
    sw.command(Command("start", 'name = "m"\n'))
    # a start from that clock is refused: too far ahead (clock_skew) or too old (stale)
    assert all(len(sw.commands[d]) == 1 for d in IDS)
    reason = "clock_skew" if op_step > 60 else "stale_command"
    assert all(sw.reps[d].counters.rejected[reason] == 1 for d in IDS)


def test_receivers_still_refuse_a_broken_clock_far_ahead():
    sw = Swarm()
    sw.tick()
    sw.offset["d2"] = 3600.0
    sw.clocks["d2"].__init__(
        wall=lambda: sw.t + sw.offset["d2"], mono=None
    )  # restarted: adopts its wall
    sw.tick()
    assert sw.reps["d0"].counters.rejected["clock_skew"] >= 1
    assert sw.clocks["d0"].peek_us() < int((sw.t + 61) * US)  # it did not drag d0 into the future


# ---- through a real Mosquitto ---------------------------------------------------------
async def test_clock_steps_through_a_real_broker(make_cfg, until):
    """d1's wall clock steps back 120 s, then forward 120 s past the truth, while d1 and d2
    exchange states over Mosquitto and the operator aborts and starts."""
    from companion.bus import OperatorClient

    cfg = make_cfg()
    offset = [0.0]
    clock = HybridClock(wall=lambda: time.time() + offset[0], mono=time.monotonic)
    maps = {"d1": SharedMap(8, 8, owner="d1", clock=clock), "d2": SharedMap(8, 8, owner="d2")}
    buses = {d: PeerBus(cfg, d, maps[d]) for d in maps}
    got: list[Command] = []

    async def collect():
        async for c in buses["d1"].commands():
            got.append(c)

    for b in buses.values():
        await b.__aenter__()
    task = asyncio.create_task(collect())
    try:
        assert all([await b.wait_connected(5) for b in buses.values()])
        async with OperatorClient(cfg) as op:
            for n, step in enumerate((-120.0, +120.0)):
                offset[0] = step
                for cell in ((1, n), (2, n)):
                    await buses["d1"].publish_state(cell)
                    await buses["d2"].publish_state((cell[1], cell[0]))
                await until(
                    lambda n=n: (
                        maps["d2"].agents.get("d1") is not None
                        and maps["d2"].agents["d1"].cell == (2, n)
                        and maps["d1"].agents.get("d2") is not None
                        and maps["d1"].agents["d2"].cell == (n, 2)
                    ),
                    5,
                    "states both ways",
                )
                await op.abort("rtl")
                await op.start('name = "m"\n')
                await until(lambda n=n: len(got) == 2 * (n + 1), 5, "abort and start at d1")
        assert [c.action for c in got] == ["abort", "start", "abort", "start"]
        assert clock.steps == 2  # back 120 s, then forward 240 s
        for b in buses.values():
            assert b.counters.rejected["clock_skew"] == 0
            assert b.counters.rejected["stale_command"] == 0
    finally:
        task.cancel()
        for b in buses.values():
            await b.close()
