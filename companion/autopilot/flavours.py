"""How each autopilot family encodes modes and expresses the link's commands.

ArduPilot (ArduCopter): HEARTBEAT.custom_mode is the mode number (GUIDED 4, ...); modes
are set with MAV_CMD_DO_SET_MODE(param1=MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2=number).
goto is SET_POSITION_TARGET_GLOBAL_INT in GUIDED; hold is LOITER; takeoff altitude is
relative to home; the mission's seq 0 is home (ArduPilot overwrites it).

PX4: custom_mode packs main mode in bits 16-23 and sub mode in bits 24-31; DO_SET_MODE
takes them as param2 / param3. There is no GUIDED: the link's "GUIDED" is Hold
(AUTO.LOITER) and a goto is MAV_CMD_DO_REPOSITION (COMMAND_INT, AMSL altitude), which PX4
acknowledges. Takeoff altitude is AMSL. No home item in the mission.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MAV_MODE_FLAG_SAFETY_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED

COPTER_MODES: dict[int, str] = {
    0: "STABILIZE",
    1: "ACRO",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    7: "CIRCLE",
    9: "LAND",
    11: "DRIFT",
    13: "SPORT",
    14: "FLIP",
    15: "AUTOTUNE",
    16: "POSHOLD",
    17: "BRAKE",
    18: "THROW",
    19: "AVOID_ADSB",
    20: "GUIDED_NOGPS",
    21: "SMART_RTL",
    22: "FLOWHOLD",
    23: "FOLLOW",
    24: "ZIGZAG",
    25: "SYSTEMID",
    26: "AUTOROTATE",
    27: "AUTO_RTL",
}

PX4_MAIN = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
    8: "RATTITUDE",
}
PX4_AUTO_SUB = {
    1: "READY",
    2: "TAKEOFF",
    3: "LOITER",
    4: "MISSION",
    5: "RTL",
    6: "LAND",
    7: "RTGS",
    8: "FOLLOW_TARGET",
    9: "PRECLAND",
    10: "VTOL_TAKEOFF",
}


@dataclass(frozen=True)
class Flavour:
    """Mode table and command conventions of one autopilot family."""

    name: str
    modes: dict[str, int]  # mode name -> custom_mode
    aliases: dict[str, str] = field(default_factory=dict)
    guided: str = "GUIDED"  # the mode gotos are flown in
    hold_mode: str = "LOITER"
    rtl_mode: str = "RTL"
    land_mode: str = "LAND"
    auto_mode: str = "AUTO"
    goto_by_reposition: bool = False  # PX4: DO_REPOSITION (acknowledged)
    takeoff_amsl: bool = False  # PX4: NAV_TAKEOFF param7 is AMSL
    mission_home_item: bool = True  # ArduPilot: seq 0 is home

    def mode_name(self, custom_mode: int) -> str:
        """Name of a HEARTBEAT custom_mode (``MODE(<n>)`` when unknown)."""
        for name, number in self.modes.items():
            if number == custom_mode:
                return name
        return f"MODE({custom_mode})"

    def resolve(self, mode: str) -> str:
        """Canonical name of ``mode`` (case-insensitive, aliases allowed); ValueError if unknown."""
        key = str(mode).strip().upper()
        key = self.aliases.get(key, key)
        if key not in self.modes:
            raise ValueError(f"unknown {self.name} mode {mode!r}; known: {', '.join(self.modes)}")
        return key

    def set_mode_params(self, mode: str) -> tuple[float, float, float]:
        """param1..3 of MAV_CMD_DO_SET_MODE for ``mode``."""
        custom = self.modes[self.resolve(mode)]
        if self.name == "px4":
            return (
                float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                float((custom >> 16) & 0xFF),
                float((custom >> 24) & 0xFF),
            )
        return (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(custom), 0.0)


def _px4_modes() -> dict[str, int]:
    modes = {name: main << 16 for main, name in PX4_MAIN.items() if name != "AUTO"}
    modes.update(
        {f"AUTO.{sub}": (4 << 16) | (number << 24) for number, sub in PX4_AUTO_SUB.items()}
    )
    return modes


ARDUPILOT = Flavour(
    name="ardupilot",
    modes={name: number for number, name in COPTER_MODES.items()},
    aliases={"HOLD": "LOITER", "MISSION": "AUTO", "RETURN": "RTL", "POSITION": "LOITER"},
)

PX4 = Flavour(
    name="px4",
    modes=_px4_modes(),
    aliases={
        "GUIDED": "AUTO.LOITER",
        "HOLD": "AUTO.LOITER",
        "LOITER": "AUTO.LOITER",
        "RTL": "AUTO.RTL",
        "RETURN": "AUTO.RTL",
        "LAND": "AUTO.LAND",
        "AUTO": "AUTO.MISSION",
        "MISSION": "AUTO.MISSION",
        "TAKEOFF": "AUTO.TAKEOFF",
        "POSITION": "POSCTL",
        "ALTITUDE": "ALTCTL",
    },
    guided="AUTO.LOITER",
    hold_mode="AUTO.LOITER",
    rtl_mode="AUTO.RTL",
    land_mode="AUTO.LAND",
    auto_mode="AUTO.MISSION",
    goto_by_reposition=True,
    takeoff_amsl=True,
    mission_home_item=False,
)

FLAVOURS = {"ardupilot": ARDUPILOT, "px4": PX4}


def get(name: str) -> Flavour:
    """The flavour called ``name`` (ardupilot or px4); ValueError otherwise."""
    try:
        return FLAVOURS[str(name).strip().lower()]
    except KeyError:
        raise ValueError(f"unknown autopilot flavour {name!r}; use ardupilot or px4") from None
