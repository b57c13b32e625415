"""A 3S LiPo: coulomb counting plus a linear voltage curve with load sag."""

from __future__ import annotations

from dataclasses import dataclass

FULL_V = 12.6
EMPTY_V = 10.2
SAG_V_PER_A = 0.01
IDLE_A = 0.3  # disarmed electronics
ARMED_A = 2.0  # motors at spin-when-armed
HOVER_A = 15.0
A_PER_M_S = 1.0  # extra current per m/s of speed


@dataclass
class Battery:
    capacity_mah: float = 5000.0
    consumed_mah: float = 0.0
    current: float = IDLE_A  # amperes
    nominal_v: float = 11.1

    @property
    def remaining(self) -> float:
        """State of charge in [0, 1]."""
        return max(0.0, 1.0 - self.consumed_mah / self.capacity_mah)

    @property
    def voltage(self) -> float:
        return EMPTY_V + (FULL_V - EMPTY_V) * self.remaining - SAG_V_PER_A * self.current

    def drain(self, dt: float, armed: bool, flying: bool, speed: float) -> None:
        """Draw current for dt seconds in the given flight state."""
        if not armed:
            self.current = IDLE_A
        elif not flying:
            self.current = ARMED_A
        else:
            self.current = HOVER_A + A_PER_M_S * speed
        self.consumed_mah += self.current * dt / 3.6
