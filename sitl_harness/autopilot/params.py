"""The handful of ArduCopter parameters the mock uses, with ArduPilot's names and units.

Values travel as floats in PARAM_VALUE / PARAM_SET (ArduPilot's C-cast encoding,
MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT); integer parameters are rounded on set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT8 = mavlink.MAV_PARAM_TYPE_INT8
INT16 = mavlink.MAV_PARAM_TYPE_INT16
INT32 = mavlink.MAV_PARAM_TYPE_INT32


@dataclass(frozen=True)
class ParamSpec:
    default: float
    type: int
    low: float
    high: float
    doc: str


# name -> spec. Units as ArduPilot: WPNAV_* and RTL_ALT in centimetres (per second).
SPECS: dict[str, ParamSpec] = {
    "SYSID_THISMAV": ParamSpec(1, INT16, 1, 255, "MAVLink system id (takes effect on reboot)"),
    "WPNAV_SPEED": ParamSpec(
        1000, REAL32, 20, 2000, "horizontal speed in GUIDED/AUTO, cm/s (ArduCopter 4.7: 1000)"
    ),
    "WPNAV_SPEED_UP": ParamSpec(250, REAL32, 10, 1000, "climb speed, cm/s"),
    "WPNAV_SPEED_DN": ParamSpec(150, REAL32, 10, 500, "descent speed, cm/s"),
    "WPNAV_ACCEL": ParamSpec(250, REAL32, 50, 500, "horizontal acceleration, cm/s/s"),
    "WPNAV_RADIUS": ParamSpec(200, REAL32, 5, 1000, "waypoint radius, cm"),
    "PILOT_ACCEL_Z": ParamSpec(250, INT16, 50, 500, "vertical acceleration, cm/s/s"),
    "RTL_ALT": ParamSpec(1500, INT32, 200, 300000, "RTL return altitude above home, cm"),
    "RTL_LOIT_TIME": ParamSpec(
        5000, INT32, 0, 60000, "RTL: loiter above home before descending, ms"
    ),
    "LAND_SPEED": ParamSpec(50, INT16, 30, 200, "final descent speed below 10 m, cm/s"),
    "DISARM_DELAY": ParamSpec(
        10, INT8, 0, 127, "auto-disarm after landed for this long, s (0: never)"
    ),
    "FS_GCS_ENABLE": ParamSpec(0, INT8, 0, 7, "GCS failsafe: 0 off, 1/2/3/6 RTL, 4/5/7 land"),
    "FS_GCS_TIMEOUT": ParamSpec(
        5, REAL32, 2, 120, "GCS failsafe after this long without the GCS, s"
    ),
    "SYSID_MYGCS": ParamSpec(255, INT16, 1, 255, "system id of the GCS the GCS failsafe watches"),
    "BATT_CAPACITY": ParamSpec(5000, INT32, 100, 100000, "battery capacity, mAh"),
    "BATT_LOW_VOLT": ParamSpec(10.5, REAL32, 0, 100, "low-battery failsafe voltage, V"),
    "BATT_LOW_TIMER": ParamSpec(10, INT8, 0, 120, "voltage must stay low this long, s"),
    "BATT_FS_LOW_ACT": ParamSpec(
        2, INT8, 0, 5, "low-battery action: 0 warn, 1 land, 2 RTL (mock default; ArduPilot ships 0)"
    ),
}


class Params:
    """Parameter store: ordered, typed, range-checked."""

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        self._values: dict[str, float] = {k: float(s.default) for k, s in SPECS.items()}
        for name, value in (overrides or {}).items():
            if not self.set(name, value):
                raise ValueError(f"bad parameter override {name}={value!r}")

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __len__(self) -> int:
        return len(self._values)

    def names(self) -> list[str]:
        return list(self._values)

    def index(self, name: str) -> int:
        return list(self._values).index(name)

    def type_of(self, name: str) -> int:
        return SPECS[name].type

    def set(self, name: str, value: float) -> bool:
        """Set a parameter; False (and no change) for unknown names or bad values."""
        spec = SPECS.get(name)
        if spec is None or not isinstance(value, (int, float)) or not math.isfinite(value):
            return False
        if not spec.low <= value <= spec.high:
            return False
        self._values[name] = float(value) if spec.type == REAL32 else float(round(value))
        return True
