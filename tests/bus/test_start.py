"""Coordinated start, operator side: a start carries a start time (the bus HLC), a re-sent
start carries the same one, and the operator sees who confirmed and who is ready."""

from __future__ import annotations

import math

import pytest

from companion.bus import OperatorClient, PeerBus, SharedMap, StatusReport
from companion.bus.clock import to_s, to_us
from companion.bus.codec import Status
from companion.bus.operator import is_ready, start_progress
from companion.errors import ConfigError

pytestmark = pytest.mark.timeout(60)
MISSION = 'name = "m"\n'


async def test_start_carries_its_start_time_and_a_resend_the_same(make_cfg):
    cfg = make_cfg()
    bus = PeerBus(cfg, "d1", SharedMap(8, 8, owner="d1"))
    async with bus:
        assert await bus.wait_connected(5)
        commands = aiter(bus.commands())
        async with OperatorClient(cfg) as op:
            sent = await op.start(MISSION, start_in=12.5, ttl_s=20.0)
            cmd = await anext(commands)
            assert sent.start_at_us - sent.stamp_us == to_us(12.5)
            assert cmd.start_at_us == sent.start_at_us
            assert cmd.not_after_us == sent.stamp_us + to_us(20.0)
            again = await op.start(MISSION, drones="d1", start_at_us=sent.start_at_us)
            cmd2 = await anext(commands)
            assert again.stamp_us > sent.stamp_us and cmd2.start_at_us == sent.start_at_us
            plain = await op.start(MISSION)
            assert plain.start_at_us == 0 and (await anext(commands)).start_at_us == 0


@pytest.mark.parametrize(
    "kw,needle",
    [
        ({"start_in": -1.0}, "lead time must be in"),
        ({"start_in": math.nan}, "lead time must be in"),
        ({"start_in": 5.0, "start_at_us": 10**15}, "not both"),
    ],
)
async def test_bad_start_time_is_refused_before_anything_is_sent(make_cfg, kw, needle):
    op = OperatorClient(make_cfg())
    with pytest.raises(ConfigError, match=needle):
        await op.start(MISSION, **kw)
    assert op._task is None  # nothing connected, nothing sent


def report(drone: str, stamp_s: float, state: str) -> StatusReport:
    return StatusReport(drone, stamp_s, Status(state, "GUIDED", None, 90.0, 0.1, 0, 0))


def test_start_progress_names_who_confirmed_and_who_is_ready():
    since = to_us(1000.0)
    latest = {
        "d1": report("d1", 1001.0, "ready"),
        "d2": report("d2", 1001.0, "cover:survey"),
        "d3": report("d3", 1001.0, "takeoff"),
        "d4": report("d4", 1002.0, "preflight: waiting for GPS"),
        "d5": report("d5", 999.0, "ready"),  # before the start: an older mission's
        "d6": report("d6", 1001.0, "idle"),
    }
    drones = ["d1", "d2", "d3", "d4", "d5", "d6", "d7"]
    confirmed, ready, waiting = start_progress(latest, drones, since)
    assert confirmed == ["d1", "d2", "d3", "d4"]
    assert ready == ["d1", "d2"]
    assert waiting == {
        "d3": "takeoff",
        "d4": "preflight: waiting for GPS",
        "d5": "ready (no report since the start)",
        "d6": "idle",
        "d7": "never heard",
    }
    assert is_ready("ready") and is_ready("cover:cover") and not is_ready("returning")
    assert to_s(since) == 1000.0
