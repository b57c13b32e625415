"""The mock autopilot harness: ``from sitl_harness.mock_autopilot import MockSwarm``.

See sitl_harness/autopilot/ for the parts and docs/mock-autopilot.md for the behaviour.
"""

from sitl_harness.autopilot import (
    COPTER_MODES,
    MODE_NAMES,
    Counters,
    Faults,
    MockSwarm,
    MockVehicle,
    VehicleState,
    Warmup,
)

__all__ = [
    "COPTER_MODES",
    "MODE_NAMES",
    "Counters",
    "Faults",
    "MockSwarm",
    "MockVehicle",
    "VehicleState",
    "Warmup",
]
