"""The operator's status report on change, at most 2 Hz, with a 5 s heartbeat (issue 16):
Companion._status_due against a stub autopilot and bus (no network, no clock: the times
are given relative to the last report's)."""

import asyncio
import dataclasses
import math
from types import SimpleNamespace

from companion.autopilot.base import Telemetry
from companion.config import ServiceConfig
from companion.mission import State
from companion.service import STATUS_HEARTBEAT_S, STATUS_MIN_S, Companion

LAT, LON = 47.0, 8.0
M_PER_DEG = 111_320.0


class StubBus:
    def __init__(self) -> None:
        self.sent: list[dict] = []

    async def publish_status(self, **fields) -> int:
        self.sent.append(fields)
        return 1


def companion() -> Companion:
    comp = Companion(ServiceConfig())
    tel = Telemetry(lat=LAT, lon=LON, yaw=0.0, mode="GUIDED", battery_pct=80.4)
    comp.ap = SimpleNamespace(telemetry=tel, heartbeat_age=0.1)
    comp.bus = StubBus()
    return comp


def report(comp: Companion) -> float:
    """Send one report; returns its time (the reference for the next _status_due)."""
    asyncio.run(comp._publish_status())
    return comp._status_sent[0]


def change(comp: Companion, **fields) -> None:
    comp.ap.telemetry = dataclasses.replace(comp.ap.telemetry, **fields)


def test_first_report_is_due_then_only_heartbeats_while_nothing_changes():
    comp = companion()
    assert comp._status_due(0.0)
    at = report(comp)
    assert comp.bus.sent[0]["state"] == "idle"
    assert not comp._status_due(at + STATUS_MIN_S)
    assert not comp._status_due(at + STATUS_HEARTBEAT_S - 0.01)
    assert comp._status_due(at + STATUS_HEARTBEAT_S)


def test_a_discrete_change_is_due_but_at_most_every_half_second():
    comp = companion()
    at = report(comp)
    comp.sm.state = State.PREFLIGHT
    assert not comp._status_due(at + STATUS_MIN_S / 2)  # 2 Hz at most
    assert comp._status_due(at + STATUS_MIN_S)
    at = report(comp)
    change(comp, battery_pct=80.1)  # the same whole percent
    assert not comp._status_due(at + STATUS_MIN_S)
    change(comp, battery_pct=79.9)
    assert comp._status_due(at + STATUS_MIN_S)
    at = report(comp)
    comp.target = (3, 4)
    assert comp._status_due(at + STATUS_MIN_S)


def test_moving_a_quarter_cell_or_turning_ten_degrees_is_due():
    comp = companion()  # no grid: a 20 m cell, a quarter is 5 m
    at = report(comp)
    change(comp, lat=LAT + 4.0 / M_PER_DEG)
    assert not comp._status_due(at + STATUS_MIN_S)
    change(comp, lat=LAT + 5.5 / M_PER_DEG)
    assert comp._status_due(at + STATUS_MIN_S)
    at = report(comp)
    change(comp, yaw=math.radians(9.0))
    assert not comp._status_due(at + STATUS_MIN_S)
    change(comp, yaw=math.radians(-11.0))  # across north: 11 degrees, not 349
    assert comp._status_due(at + STATUS_MIN_S)
