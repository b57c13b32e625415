"""Hybrid logical clock (HLC) for the peer bus.

Every stamp on the bus (map entries and message envelopes) comes from one of these
clocks. A stamp is an integer number of microseconds, shown to users as float seconds
since the Unix epoch. Why an HLC rather than the bare wall clock:

* Stamps of one writer strictly increase even when its wall clock steps back (NTP or
  GPS time corrections), so last-writer-wins and replay protection stay correct.
* After hearing a peer's stamp the clock never issues a smaller one, so a drone's
  "visited" stamp is always later than the "found" stamp it reacted to (causality).
* It stays within microseconds of the wall clock when clocks agree, so `stale(now, ...)`
  can compare stamps with `time.time()`.

This is Kulkarni et al.'s HLC with the logical counter folded into the microsecond
field: when the physical clock has not advanced, the stamp is bumped by one microsecond.
Remote stamps further than `max_skew_s` ahead are refused (`update` returns False) so a
peer with a broken clock cannot drag everybody's clock into the future.
"""

from __future__ import annotations

import time
from collections.abc import Callable

US = 1_000_000


def to_us(stamp: float) -> int:
    """Float seconds -> integer microseconds (exact for HLC stamps)."""
    return int(round(stamp * US))


def to_s(stamp_us: int) -> float:
    """Integer microseconds -> float seconds."""
    return stamp_us / US


class HybridClock:
    """Monotonic hybrid logical clock; `now()` and `update()` are all there is."""

    def __init__(self, wall: Callable[[], float] = time.time, max_skew_s: float = 60.0) -> None:
        self._wall = wall
        self.max_skew_us = to_us(max_skew_s)
        self.last_us = 0

    def now_us(self) -> int:
        """A fresh stamp in microseconds, strictly greater than every earlier one."""
        self.last_us = max(to_us(self._wall()), self.last_us + 1)
        return self.last_us

    def now(self) -> float:
        """A fresh stamp in float seconds."""
        return to_s(self.now_us())

    def acceptable(self, remote_us: int) -> bool:
        """False when `remote_us` is more than max_skew_s ahead of our wall clock."""
        return remote_us <= to_us(self._wall()) + self.max_skew_us

    def update(self, remote_us: int) -> bool:
        """Merge a remote stamp (HLC receive rule). Returns False (and ignores it) if too far ahead."""
        if not self.acceptable(remote_us):
            return False
        self.last_us = max(self.last_us, remote_us)
        return True
