"""Issue 16, the drone side of the swarm's coordination: the coordinated start (``ready``,
held until the bus clock reaches the start time), an abort from ``ready``, and the state
machine's transitions for it. One companion in-process on a mock ArduCopter over real
MAVLink and a real Mosquitto broker (tests/service/fault_rig.py)."""

import math

import pytest

from companion.mission import MissionStateMachine, State, TransitionError
from tests.brokers import needs_mosquitto
from tests.service.fault_rig import HOME, FaultRig, offset

pytestmark = [needs_mosquitto, pytest.mark.timeout(240)]


def states_of(comp) -> list[State]:
    return [s for _, s, _ in comp.sm.history]


def test_ready_transitions():
    sm = MissionStateMachine("d1")
    for ev in ("start", "ready", "climbed"):
        sm.fire(ev)
    assert sm.state == State.READY and sm.airborne
    with pytest.raises(TransitionError):
        sm.fire("complete")  # not covering yet
    assert sm.fire("go") == State.COVER
    for ev, to in (("low_battery", State.RETURNING), ("fail", State.FAILED)):
        sm = MissionStateMachine("d1", state=State.READY)
        assert sm.fire(ev) == to
    sm = MissionStateMachine("d1", state=State.READY)
    assert sm.fire("abort:rtl") == State.RETURNING


async def test_coordinated_start_holds_ready_until_the_bus_clock_reaches_it(tmp_path):
    async with FaultRig(tmp_path) as rig:
        sent = await rig.op.start(rig.mission, start_in=600.0)
        assert sent.start_at_us > 0
        await rig.until(lambda: rig.comp.sm.state == State.READY, 90, "ready")
        alt = rig.comp.altitude
        assert rig.comp.ap.telemetry.alt_rel >= 0.9 * alt
        # holding: a few hundred telemetry snapshots later, still ready, no waypoint sent
        n = 0
        async for _ in rig.comp.ap.telemetry_updates():
            n += 1
            if n >= 200:
                break
        assert rig.comp.sm.state == State.READY and rig.comp.target is None
        # the start time is reached (moved to now: advancing the drone's clock instead would
        # persist in its bus state file and make later starts look stale)
        rig.comp._start_at_us = rig.comp.smap.clock.peek_us()
        await rig.until(
            lambda: rig.comp.sm.state == State.COVER and rig.comp.target is not None, 30, "cover"
        )
        await rig.until(lambda: rig.comp.sm.state == State.LANDED, 120, "landed")
        assert states_of(rig.comp)[:5] == [
            State.PREFLIGHT,
            State.TAKEOFF,
            State.READY,
            State.COVER,
            State.RETURNING,
        ]
    assert not rig.final.armed


async def test_a_drone_ready_after_the_start_time_enters_at_once(tmp_path):
    async with FaultRig(tmp_path) as rig:
        sent = await rig.op.start(rig.mission, start_in=0.0)  # passed before it is airborne
        assert sent.start_at_us > 0
        await rig.until(
            lambda: rig.comp.sm.state == State.COVER and rig.comp.target is not None, 90, "cover"
        )
        assert State.READY in states_of(rig.comp)


async def test_abort_while_ready_brings_it_home(tmp_path):
    async with FaultRig(tmp_path) as rig:
        await rig.op.start(rig.mission, start_in=600.0)
        await rig.until(lambda: rig.comp.sm.state == State.READY, 90, "ready")
        await rig.op.abort("rtl")
        await rig.until(lambda: rig.comp.sm.state == State.RETURNING, 20, "returning")
        await rig.until(lambda: rig.comp.sm.state == State.LANDED, 120, "landed")
        assert State.COVER not in states_of(rig.comp)
    assert not rig.final.armed and rig.final.landed
    east, north = _offset_m(rig.final.lat, rig.final.lon)
    assert math.hypot(east, north) < 5.0  # home, not somewhere over the area


def _offset_m(lat: float, lon: float) -> tuple[float, float]:
    """(east, north) metres of (lat, lon) from HOME."""
    lat1, lon1 = offset(1.0, 1.0)
    return (lon - HOME[1]) / (lon1 - HOME[1]), (lat - HOME[0]) / (lat1 - HOME[0])
