"""Fault injection for one mock vehicle, scriptable from tests and scenarios.

Durations are *simulated* seconds (the vehicle's clock: wall time x speedup); at
speedup 1 they are wall seconds. Calls are thread-safe (they take the swarm's lock).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class FaultState:
    """What is injected right now; read by the link and the vehicle on every step."""

    link_down_until: float = -math.inf
    gps_lost_until: float = -math.inf
    frozen_until: float = -math.inf
    battery_failsafe: bool = False
    loss_rate: float = 0.0
    latency_s: float = 0.0


def _duration(seconds: float) -> float:
    if not isinstance(seconds, (int, float)) or not math.isfinite(seconds) or seconds < 0:
        raise ValueError(f"fault duration must be a finite number of seconds >= 0, got {seconds!r}")
    return float(seconds)


class Faults:
    """The fault API of one vehicle: ``swarm.faults(i).link_drop(5.0)``."""

    def __init__(self, clock: Callable[[], float], lock: threading.RLock) -> None:
        self._clock = clock
        self._lock = lock
        self.state = FaultState()

    def link_drop(self, seconds: float) -> None:
        """Drop every packet in both directions for `seconds` (TCP connections stay open)."""
        with self._lock:
            self.state.link_down_until = self._clock() + _duration(seconds)

    def gps_loss(self, seconds: float) -> None:
        """No GPS fix for `seconds`: arming is refused; flying in a position mode lands (EKF failsafe)."""
        with self._lock:
            self.state.gps_lost_until = self._clock() + _duration(seconds)

    def battery_failsafe(self) -> None:
        """Battery voltage drops below BATT_LOW_VOLT now; BATT_FS_LOW_ACT is taken once."""
        with self._lock:
            self.state.battery_failsafe = True

    def freeze(self, seconds: float) -> None:
        """The autopilot hangs for `seconds`: it sends nothing, reads nothing, and does not move."""
        with self._lock:
            self.state.frozen_until = self._clock() + _duration(seconds)

    def message_loss(self, rate: float) -> None:
        """Lose each packet (both directions) with probability `rate` in [0, 1]."""
        if not isinstance(rate, (int, float)) or not 0.0 <= rate <= 1.0:
            raise ValueError(f"message loss rate must be in [0, 1], got {rate!r}")
        with self._lock:
            self.state.loss_rate = float(rate)

    def latency(self, seconds: float) -> None:
        """Delay every packet (both directions) by `seconds`."""
        with self._lock:
            self.state.latency_s = _duration(seconds)

    def clear(self) -> None:
        """Remove every injected fault (a battery failsafe already taken is not undone)."""
        with self._lock:
            self.state = FaultState()

    # queries used by the link and the vehicle
    def link_down(self, now: float) -> bool:
        return now < self.state.link_down_until

    def gps_lost(self, now: float) -> bool:
        return now < self.state.gps_lost_until

    def frozen(self, now: float) -> bool:
        return now < self.state.frozen_until
