"""Multi-vehicle ArduCopter-like mock autopilot speaking real MAVLink 2 (pymavlink).

One module per capability: ``kinematics`` (point-mass flight), ``battery``, ``params``,
``mission`` (mission protocol), ``telemetry`` (messages and streams), ``link`` (UDP/TCP
endpoint, signing, counters, tlog), ``faults`` (fault injection), ``modes`` (ArduCopter
mode numbers and rules), ``warmup`` (what happens in the first seconds after boot),
``commands`` (COMMAND_LONG/INT handlers), ``vehicle`` (flight logic, GUIDED/AUTO/RTL/LAND,
pre-arm checks, failsafes, reboot) and ``swarm`` (the thread that runs them all).
"""

from sitl_harness.autopilot.faults import Faults
from sitl_harness.autopilot.link import Counters
from sitl_harness.autopilot.modes import COPTER_MODES, MODE_NAMES
from sitl_harness.autopilot.swarm import MockSwarm
from sitl_harness.autopilot.vehicle import MockVehicle, VehicleState
from sitl_harness.autopilot.warmup import Warmup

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
