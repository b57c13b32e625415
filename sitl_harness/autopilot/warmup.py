"""What an autopilot does in its first seconds after boot, before it can fly.

A real ArduCopter is not ready at power-on: its IMUs settle, the GPS gets a fix, the
EKF sets its origin and home, and only once the position estimate has converged does
arming succeed. ``Warmup`` gives those instants in simulated seconds after boot; the
default (all zero) is a vehicle ready at once, as the mock always was.

``Warmup.arducopter()`` is the profile measured on ArduCopter 4.7 SITL (issue 14, "what
was measured", item 1): 3D fix ~10 s after boot, HOME_POSITION ~18 s, arming accepted
~40 s. Until then arming is refused with "Arm: Gyros inconsistent", then "Arm: AHRS:
waiting for home", then "Arm: Need Position Estimate". When "Gyros inconsistent" stops
was not measured (it was seen at the first arming attempts, after the fix): 12 s is
assumed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields


@dataclass(frozen=True)
class Warmup:
    """Seconds after boot (simulated) at which each part of the autopilot is ready."""

    gyros_s: float = 0.0  # before: pre-arm "Gyros inconsistent"
    fix_s: float = 0.0  # first 3D GPS fix
    home_s: float = 0.0  # EKF origin and home set (HOME_POSITION announced); needs the fix
    ready_s: float = 0.0  # position estimate converged: armable, EKF_STATUS_REPORT good

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(
                    f"warm-up {f.name} must be a finite number of seconds >= 0, got {value!r}"
                )
        if not self.fix_s <= self.home_s <= self.ready_s:
            raise ValueError("warm-up times must satisfy fix_s <= home_s <= ready_s")

    @classmethod
    def arducopter(cls) -> Warmup:
        """The ArduCopter 4.7 SITL profile measured for issue 14."""
        return cls(gyros_s=12.0, fix_s=10.0, home_s=18.0, ready_s=40.0)

    @classmethod
    def gps_lock(cls, seconds: float) -> Warmup:
        """No fix for `seconds`; home and a good estimate come with the first fix."""
        return cls(fix_s=seconds, home_s=seconds, ready_s=seconds)

    @classmethod
    def of(cls, warmup: Warmup | bool | None, gps_lock_s: float = 0.0) -> Warmup:
        """The warm-up an option asks for: a Warmup, True (ArduCopter's), False/None (none,
        or ``gps_lock`` when `gps_lock_s` > 0)."""
        if isinstance(warmup, Warmup):
            if gps_lock_s > 0:
                raise ValueError("give either warmup or gps_lock_s, not both")
            return warmup
        if warmup is True:
            if gps_lock_s > 0:
                raise ValueError("give either warmup or gps_lock_s, not both")
            return cls.arducopter()
        if warmup not in (None, False):
            raise ValueError(f"warmup must be a Warmup, True or False, got {warmup!r}")
        return cls.gps_lock(gps_lock_s) if gps_lock_s > 0 else cls()
