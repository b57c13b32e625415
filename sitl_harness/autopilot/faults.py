"""Fault injection for one mock vehicle, scriptable from tests and scenarios.

Durations are *simulated* seconds (the vehicle's clock: wall time x speedup); at
speedup 1 they are wall seconds. Calls are thread-safe (they take the swarm's lock).

Besides link and sensor faults there are the events that happen to a real vehicle
outside the companion's control: a reboot of the autopilot, and commands from someone
else (a pilot's mode switch, another ground station's LAND or disarm).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from sitl_harness.autopilot.modes import COPTER_MODES, LAND

if TYPE_CHECKING:
    from sitl_harness.autopilot.vehicle import MockVehicle


@dataclass
class FaultState:
    """What is injected right now; read by the link and the vehicle on every step."""

    link_down_until: float = -math.inf
    gps_lost_until: float = -math.inf
    frozen_until: float = -math.inf
    battery_failsafe: bool = False
    loss_rate: float = 0.0
    latency_s: float = 0.0
    reboot_until: float = -math.inf  # silent (rebooting) until then
    reboot_pending: bool = False  # the vehicle has not powered off for the reboot yet


def _duration(seconds: float) -> float:
    if not isinstance(seconds, (int, float)) or not math.isfinite(seconds) or seconds < 0:
        raise ValueError(f"fault duration must be a finite number of seconds >= 0, got {seconds!r}")
    return float(seconds)


class Faults:
    """The fault API of one vehicle: ``swarm.faults(i).link_drop(5.0)``."""

    def __init__(
        self, clock: Callable[[], float], lock: threading.RLock, vehicle: MockVehicle | None = None
    ) -> None:
        self._clock = clock
        self._lock = lock
        self._vehicle = vehicle  # for the external commands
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

    def reboot(self, seconds: float) -> None:
        """The autopilot reboots: silent both ways for `seconds`, then a freshly booted
        ArduCopter (time_boot_ms and sequence numbers from 0, no streams but HEARTBEAT,
        disarmed on the ground in STABILIZE, home unset until the warm-up sets it again).
        A vehicle in the air is put on the ground where it was (a real one would crash)."""
        with self._lock:
            self.state.reboot_until = self._clock() + _duration(seconds)
            self.state.reboot_pending = True

    def external_mode(self, name: str) -> bool:
        """A mode change from outside (a pilot's mode switch, another ground station),
        under ArduCopter's rules; True when the autopilot took it (never while it reboots).
        ValueError for a name that is no ArduCopter mode."""
        if name not in COPTER_MODES:
            raise ValueError(f"no ArduCopter mode {name!r}")
        with self._lock:
            v = self._target()
            return v.powered and v.set_mode(COPTER_MODES[name])

    def external_land(self) -> bool:
        """MAV_CMD_NAV_LAND from another ground station: mode LAND; True when taken."""
        with self._lock:
            v = self._target()
            return v.powered and v.set_mode(LAND)

    def external_disarm(self, force: bool = False) -> bool:
        """A disarm from another ground station: refused in the air unless `force`
        (ArduPilot's 21196: the vehicle then falls); True when it disarmed."""
        with self._lock:
            v = self._target()
            return v.powered and v.disarm_command(force)

    def clear(self) -> None:
        """Remove every injected fault (a battery failsafe already taken is not undone;
        a reboot under way completes)."""
        with self._lock:
            self.state = FaultState(
                reboot_until=self.state.reboot_until, reboot_pending=self.state.reboot_pending
            )

    def _target(self) -> MockVehicle:
        if self._vehicle is None:
            raise RuntimeError("these faults are not attached to a vehicle")
        return self._vehicle

    # queries used by the link and the vehicle
    def link_down(self, now: float) -> bool:
        return now < self.state.link_down_until

    def gps_lost(self, now: float) -> bool:
        return now < self.state.gps_lost_until

    def frozen(self, now: float) -> bool:
        return now < self.state.frozen_until

    def rebooting(self, now: float) -> bool:
        return now < self.state.reboot_until

    def silent(self, now: float) -> bool:
        """Nothing is sent or read: the autopilot hangs or reboots."""
        return self.frozen(now) or self.rebooting(now)
