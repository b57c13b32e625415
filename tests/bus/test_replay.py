"""Operator commands that cannot be replayed (issue 14 item 4): a start expires on the
receiver's hybrid logical clock, and what must survive a restart is kept in a state file,
so a captured start replayed to a restarted companion is refused in every case. An abort
is obeyed whatever its age, and copies of it are dropped."""

from __future__ import annotations

import asyncio
import json
import logging
import time

import pytest

from companion.bus import BusConfig, HybridClock, Keyring, PeerBus, SharedMap
from companion.bus.codec import Command, Kind
from companion.bus.security import OPERATOR, Rejected, Sealer, Verifier
from companion.bus.state import MemoryStore, StateStore
from companion.bus.sync import command_topic
from companion.errors import ConfigError

KEYS = Keyring.generate(["d1", "d2"])
CTX = "swarm/m1"
US = 1_000_000
MISSION = 'name = "quake"\n'


class Clock:
    """Simulated time: `t` runs for everybody; a wall clock may be offset from it."""

    def __init__(self, t: float = 1.75e9) -> None:
        self.t = t

    def hlc(self, offset: float = 0.0) -> HybridClock:
        return HybridClock(wall=lambda: self.t + offset, mono=lambda: self.t)


def operator(clock: HybridClock) -> Sealer:
    return Sealer(OPERATOR, KEYS, CTX, clock)


def receiver(clock: HybridClock, store=None, **kw) -> Verifier:
    return Verifier(KEYS, CTX, clock, store=store, **kw)


def start_frame(op: Sealer, stamp_us: int | None = None, ttl_s: float | None = None) -> bytes:
    stamp = op.clock.now_us() if stamp_us is None else stamp_us
    not_after = 0 if ttl_s is None else stamp + int(ttl_s * US)
    return op.seal(Kind.COMMAND, Command("start", MISSION, not_after_us=not_after), stamp_us=stamp)


def abort_frame(op: Sealer, stamp_us: int | None = None) -> bytes:
    return op.seal(Kind.COMMAND, Command("abort", abort_action="rtl"), stamp_us=stamp_us)


def verdict(v: Verifier, frame: bytes, retained: bool = False) -> str:
    try:
        v.open(frame, OPERATOR, (Kind.COMMAND,), retained)
    except Rejected as exc:
        assert v.counters.rejected[exc.reason] >= 1
        return exc.reason
    return "accepted"


def test_a_start_expires_on_the_receivers_hlc():
    sim = Clock()
    op, v = operator(sim.hlc()), receiver(sim.hlc(), max_command_age_s=30.0)
    sim.t += 1.0
    old = start_frame(op, stamp_us=int((sim.t - 31.0) * US))  # older than max_command_age_s
    assert verdict(v, old) == "stale_command"
    short = start_frame(op, ttl_s=2.0)  # the operator's own, shorter expiry
    sim.t += 3.0
    assert verdict(v, short) == "stale_command"
    fresh = start_frame(op, ttl_s=30.0)
    sim.t += 0.5
    assert verdict(v, fresh) == "accepted"
    assert verdict(v, fresh) == "replayed"  # the copy
    assert v.counters.rejected["stale_command"] == 2


def test_age_is_measured_on_the_hlc_not_the_wall_clock():
    """A receiver whose wall clock stepped back 120 s still knows how old a start is: its
    HLC has heard the swarm's time (and its physical clock ignores the step)."""
    sim = Clock()
    op = operator(sim.hlc())
    step = [0.0]
    clock = HybridClock(wall=lambda: sim.t + step[0], mono=lambda: sim.t)
    v = receiver(clock)
    sim.t += 1.0
    clock.update(op.clock.now_us())  # it heard somebody
    step[0] = -120.0
    sim.t += 1.0
    stale = start_frame(op, stamp_us=int((sim.t - 40.0) * US))
    fresh = start_frame(op)
    sim.t += 0.1
    assert verdict(v, stale) == "stale_command"  # 40 s old; on its wall clock it was "80 s ahead"
    assert verdict(v, fresh) == "accepted"  # and a fresh one is not "120 s ahead"
    assert clock.steps == 1 and v.counters.rejected["clock_skew"] == 0


@pytest.mark.parametrize("store_kind", ["memory", "file"])
def test_a_start_replayed_after_a_restart_is_refused(tmp_path, store_kind):
    sim = Clock()
    store = MemoryStore() if store_kind == "memory" else StateStore(tmp_path / "d1.json")
    op = operator(sim.hlc())
    v = receiver(sim.hlc(), store)
    sim.t += 1.0
    captured = start_frame(op, ttl_s=30.0)
    assert verdict(v, captured) == "accepted"
    # systemd restarts the companion 3 s later: new clock, new Verifier, same state file
    sim.t += 3.0
    again = receiver(sim.hlc(), store)
    assert verdict(again, captured) == "replayed"
    assert again.counters.rejected["replayed"] == 1
    sim.t += 1.0
    assert verdict(again, start_frame(op, ttl_s=30.0)) == "accepted"  # a new start is fine
    if store_kind == "file":
        doc = json.loads((tmp_path / "d1.json").read_text())
        assert doc["format"] == 1 and doc["start_us"] > 0 and doc["clock_us"] >= doc["start_us"]
        assert [p.name for p in tmp_path.iterdir()] == ["d1.json"]  # no temporary left behind


def test_without_a_state_file_old_starts_are_refused_by_age_and_early_ones_by_the_boot():
    sim = Clock()
    op = operator(sim.hlc())
    old = start_frame(op)  # captured 104 s before the restart
    sim.t += 99.0
    early = start_frame(op)  # 5 s before the restart: never reached this companion
    sim.t += 5.0
    v = receiver(sim.hlc())  # no state at all
    assert verdict(v, old) == "stale_command"
    assert verdict(v, early) == "replayed"  # stamped before this receiver started
    sim.t += 0.2
    assert verdict(v, start_frame(op)) == "accepted"


def test_a_corrupt_state_file_is_one_log_line_never_a_crash(tmp_path, caplog):
    sim = Clock()
    path = tmp_path / "d1.json"
    op = operator(sim.hlc())
    early = start_frame(op)
    for garbage in (
        b"\x00\xff not json",
        b'{"format": 1, "start_us": "soon"}',
        b"[1, 2]",
        b'{"format": 1, "start_us": 1e300}',
        b'{"format": 1, "clock_us": 99999999999999999999}',
    ):
        path.write_bytes(garbage)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="companion.bus"):
            v = receiver(sim.hlc(), StateStore(path))
        assert len([r for r in caplog.records if "state file" in r.getMessage()]) == 1, garbage
        sim.t += 1.0
        assert verdict(v, early) in (
            "replayed",
            "stale_command",
        )  # older than the receiver: refused
        assert verdict(v, start_frame(op)) == "accepted"
        assert json.loads(path.read_text())["format"] == 1  # rewritten whole
        early = start_frame(op)
        sim.t += 0.1


def test_a_state_file_that_cannot_be_written_does_not_block_commands(tmp_path, caplog):
    sim = Clock()
    (tmp_path / "file").write_text("")
    store = StateStore(tmp_path / "file" / "d1.json")  # its directory is a file
    op, v = operator(sim.hlc()), receiver(sim.hlc(), store)
    sim.t += 1.0
    with caplog.at_level(logging.ERROR, logger="companion.bus"):
        assert verdict(v, start_frame(op)) == "accepted"
        assert verdict(v, abort_frame(op)) == "accepted"
    assert (
        len([r for r in caplog.records if "not written" in r.getMessage()]) == 1
    )  # once per streak


def test_the_receivers_clock_survives_a_restart():
    """A companion restarted after its wall clock stepped back never stamps below what it
    sent before (its peers would drop its frames as replays)."""
    sim = Clock()
    store = MemoryStore()
    clock = sim.hlc()
    v = receiver(clock, store)
    sent = clock.now_us()
    sim.t += 20.0
    clock.now_us()
    v.maybe_save(every_s=10.0)
    assert store.saves == 1
    # restart, with the wall clock 120 s back
    restarted = sim.hlc(offset=-120.0)
    receiver(restarted, store)
    assert restarted.now_us() > sent + 19 * US


def test_abort_is_obeyed_whatever_its_age_and_copies_are_dropped():
    sim = Clock()
    store = MemoryStore()
    op, v = operator(sim.hlc()), receiver(sim.hlc(), store)
    sim.t += 1.0
    ancient = abort_frame(op, stamp_us=int((sim.t - 3600) * US))
    future = abort_frame(op, stamp_us=int((sim.t + 3600) * US))
    assert verdict(v, ancient) == "accepted"
    assert verdict(v, future) == "accepted"  # an operator clock an hour ahead
    assert v.clock.peek_us() < int((sim.t + 61) * US)  # ...which did not drag our clock along
    assert verdict(v, ancient) == "replayed"
    assert verdict(v, future, retained=True) == "duplicates"
    sim.t += 2.0
    after_restart = receiver(sim.hlc(), store)
    assert verdict(after_restart, ancient) == "replayed"  # remembered across the restart
    assert verdict(after_restart, abort_frame(op)) == "accepted"
    assert (
        verdict(after_restart, start_frame(op, stamp_us=int((sim.t + 3600) * US))) == "clock_skew"
    )


def test_a_retained_start_is_a_replay():
    sim = Clock()
    op, v = operator(sim.hlc()), receiver(sim.hlc())
    sim.t += 1.0
    assert verdict(v, start_frame(op), retained=True) == "replayed"


def test_state_options_are_checked():
    assert BusConfig(state_dir="/var/lib/x", mission="m").state_path("d1").name == "bus-m-d1.json"
    assert BusConfig(persist_state=False).state_path("d1") is None
    for bad in (
        {"persist_state": "false"},
        {"max_command_age_s": "30"},
        {"max_command_age_s": 0},
        {"state_dir": 3},
        {"max_skew_s": True},
    ):
        with pytest.raises(ConfigError):
            BusConfig.from_dict(bad)


# ---- through a real Mosquitto ---------------------------------------------------------
async def _sniff(cfg: BusConfig, got: list[bytes], ready: asyncio.Event) -> None:
    """An eavesdropper with broker read access: records every command frame off the wire."""
    import aiomqtt

    async with aiomqtt.Client(cfg.host, cfg.port, identifier=f"sniffer-{time.time_ns()}") as c:
        await c.subscribe(command_topic(cfg.prefix), qos=1)
        ready.set()
        async for msg in c.messages:
            got.append(bytes(msg.payload))


async def _inject(cfg: BusConfig, frame: bytes, retain: bool = False) -> None:
    import aiomqtt

    async with aiomqtt.Client(cfg.host, cfg.port, identifier=f"attacker-{time.time_ns()}") as c:
        await c.publish(command_topic(cfg.prefix), frame, qos=1, retain=retain)


async def test_captured_start_replayed_to_a_restarted_companion_is_refused(
    make_cfg, until, tmp_path, caplog
):
    from companion.bus import OperatorClient

    caplog.set_level(logging.WARNING, logger="companion.bus")
    cfg = make_cfg(state_dir=str(tmp_path / "state"))
    got: list[bytes] = []
    ready = asyncio.Event()
    sniffer = asyncio.create_task(_sniff(cfg, got, ready))
    try:
        await asyncio.wait_for(ready.wait(), 5)
        commands: list[Command] = []

        async def collect(bus):
            async for c in bus.commands():
                commands.append(c)

        bus = PeerBus(cfg, "d1", SharedMap(8, 8, owner="d1"))
        async with bus:
            assert await bus.wait_connected(5)
            task = asyncio.create_task(collect(bus))
            async with OperatorClient(cfg) as op:
                await op.start(MISSION)
            await until(lambda: len(commands) == 1 and len(got) == 1, 5, "the start")
            task.cancel()
        assert commands[0].not_after_us > 0
        captured = got[0]

        # restarted, same state directory: the captured start is refused
        commands.clear()
        bus = PeerBus(cfg, "d1", SharedMap(8, 8, owner="d1"))
        async with bus:
            assert await bus.wait_connected(5)
            task = asyncio.create_task(collect(bus))
            await _inject(cfg, captured)
            await _inject(cfg, captured, retain=True)  # left on the broker for the next boot
            await until(lambda: bus.counters.rejected["replayed"] == 2, 5, "both replays refused")
            await _inject(cfg, b"", retain=True)  # clear the retained copy
            task.cancel()
        assert commands == []

        # 104 s later, on a companion with no state file at all: refused by age
        late = make_cfg(state_dir=str(tmp_path / "empty"))
        clock = HybridClock(wall=lambda: time.time() + 104.0)
        bus = PeerBus(late, "d1", SharedMap(8, 8, owner="d1", clock=clock))
        async with bus:
            assert await bus.wait_connected(5)
            task = asyncio.create_task(collect(bus))
            await _inject(late, captured)
            await until(lambda: bus.counters.rejected["stale_command"] == 1, 5, "refused as stale")
            task.cancel()
        assert any(
            r.getMessage() == "operator command refused" and r.reason == "stale_command"
            for r in caplog.records
        )
        assert commands == []
        assert not (tmp_path / "empty").exists() or all(
            json.loads(p.read_text())["start_us"] == 0 for p in (tmp_path / "empty").iterdir()
        )
    finally:
        sniffer.cancel()
