"""Hybrid logical clock (HLC) for the peer bus.

Every stamp on the bus (map entries and message envelopes) comes from one of these
clocks. A stamp is an integer number of microseconds, shown to users as float seconds
since the Unix epoch. Why an HLC rather than the bare wall clock:

* Stamps of one writer strictly increase even when its wall clock steps back (NTP or
  GPS time corrections), so last-writer-wins and replay protection stay correct.
* After hearing a peer's stamp the clock never issues a smaller one, so a drone's
  "visited" stamp is always later than the "found" stamp it reacted to (causality).
* It stays within microseconds of the wall clock when clocks agree, so stamps can
  still be compared with the wall clock in logs and by the operator.

This is Kulkarni et al.'s HLC with the logical counter folded into the microsecond
field: when the physical clock has not advanced, the stamp is bumped by one microsecond.

The physical part is the wall clock *disciplined by a monotonic clock* (CLOCK_BOOTTIME
where there is one): it follows the wall clock while the two agree within ``step_s``
(1 s; NTP slews and drift are followed), and when the wall clock *steps* (an NTP or GPS
correction, an operator's `date -s`, +-120 s say) it keeps running on the monotonic
clock from where it was, so a drone's stamps, its timers and its idea of "now" neither
jump nor stop. ``steps`` counts the steps absorbed. (Which reading was right cannot be
told locally; the swarm's stamps pull a lagging clock forward through the HLC receive
rule, and a restart adopts the wall clock as it is then. See docs/bus.md.)

Acceptance of remote stamps (``acceptable``): a stamp more than ``max_skew_s`` ahead of
the *latest of our own physical readings* (the disciplined clock and the raw wall clock)
is refused, so a peer with a broken clock cannot drag everybody's clock into the
future. It is deliberately not compared with the HLC value itself, which remote stamps
advance: then one peer could ratchet every clock forward by ``max_skew_s`` per frame.

Tests inject ``wall`` (and ``mono``); with an injected ``wall`` and no ``mono`` the wall
clock is taken as it comes (no step damping), as simulated time has no monotonic twin.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

US = 1_000_000
STEP_S = 1.0  # a wall-clock jump larger than this against the monotonic clock is a step

log = logging.getLogger("companion.bus")


def to_us(stamp: float) -> int:
    """Float seconds -> integer microseconds (exact for HLC stamps)."""
    return int(round(stamp * US))


def to_s(stamp_us: int) -> float:
    """Integer microseconds -> float seconds."""
    return stamp_us / US


def _boottime() -> float:
    return time.clock_gettime(time.CLOCK_BOOTTIME)


_MONO: Callable[[], float] = _boottime if hasattr(time, "CLOCK_BOOTTIME") else time.monotonic
_DEFAULT = object()


class HybridClock:
    """Monotonic hybrid logical clock: `now_us()` issues stamps, `update()` merges remote ones."""

    def __init__(
        self,
        wall: Callable[[], float] = time.time,
        max_skew_s: float = 60.0,
        mono: Callable[[], float] | None | object = _DEFAULT,
        step_s: float = STEP_S,
    ) -> None:
        self._wall = wall
        if mono is _DEFAULT:
            mono = _MONO if wall is time.time else None
        self._mono: Callable[[], float] | None = mono  # type: ignore[assignment]
        self.max_skew_us = to_us(max_skew_s)
        self.step_us = to_us(step_s)
        self.last_us = 0
        self.steps = 0  # wall-clock steps absorbed so far
        self._anchor: tuple[int, int] | None = (
            None  # (physical us, monotonic us) of the last reading
        )
        self._wall_offset_us = 0  # wall clock minus physical clock at the last reading

    # ---- physical time --------------------------------------------------------------
    def _read(self) -> tuple[int, int]:
        """(disciplined physical time, raw wall clock), both in us."""
        w = to_us(self._wall())
        if self._mono is None:
            return w, w
        m = to_us(self._mono())
        if self._anchor is None:
            p = w
        else:
            p0, m0 = self._anchor
            predicted = p0 + (m - m0)
            if abs(w - predicted) <= self.step_us:
                p = w
            else:
                p = predicted
            if abs((w - p) - self._wall_offset_us) > self.step_us:  # the wall clock jumped again
                self.steps += 1
                log.warning(
                    "wall clock stepped; the bus clock keeps running on the monotonic clock"
                    if w != p
                    else "wall clock back on the bus clock",
                    extra={
                        "step_s": round(to_s(w - p - self._wall_offset_us), 3),
                        "wall_minus_bus_s": round(to_s(w - p), 3),
                    },
                )
            self._wall_offset_us = w - p
        self._anchor = (p, m)
        return p, w

    def physical_us(self) -> int:
        """The disciplined physical clock (us): the wall clock, minus the steps it made."""
        return self._read()[0]

    def physical(self) -> float:
        """The disciplined physical clock in float seconds: the bus's "now" for timers
        and receipt times (a wall-clock step does not make every peer look stale)."""
        return to_s(self.physical_us())

    # ---- stamps -----------------------------------------------------------------------
    def now_us(self) -> int:
        """A fresh stamp in microseconds, strictly greater than every earlier one."""
        self.last_us = max(self.physical_us(), self.last_us + 1)
        return self.last_us

    def now(self) -> float:
        """A fresh stamp in float seconds."""
        return to_s(self.now_us())

    def peek_us(self) -> int:
        """The HLC's current value without issuing a stamp: max(physical, latest stamp seen).
        Ages (of operator commands) are measured against this."""
        return max(self.physical_us(), self.last_us)

    def ahead_limit_us(self) -> int:
        """Remote stamps above this are refused: max_skew_s past our latest own physical reading."""
        p, w = self._read()
        return max(p, w) + self.max_skew_us

    def acceptable(self, remote_us: int) -> bool:
        """False when `remote_us` is more than max_skew_s ahead of our own physical time."""
        return remote_us <= self.ahead_limit_us()

    def update(self, remote_us: int) -> bool:
        """Merge a remote stamp (HLC receive rule). Returns False (and ignores it) if too far ahead."""
        if not self.acceptable(remote_us):
            return False
        self.last_us = max(self.last_us, remote_us)
        return True

    def advance_to(self, stamp_us: int) -> None:
        """Restore a known lower bound of the time (our own clock before a restart): the HLC
        and, if it lags, the physical clock continue from there."""
        self.last_us = max(self.last_us, stamp_us)
        if self._mono is not None:
            p, _ = self._read()
            if stamp_us > p:
                self._anchor = (stamp_us, to_us(self._mono()))
