"""ArduCopter flight modes: the HEARTBEAT custom_mode numbers and what each mode allows."""

from __future__ import annotations

# ArduCopter custom modes (the HEARTBEAT custom_mode field)
COPTER_MODES: dict[str, int] = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "CIRCLE": 7,
    "LAND": 9,
    "DRIFT": 11,
    "SPORT": 13,
    "FLIP": 14,
    "AUTOTUNE": 15,
    "POSHOLD": 16,
    "BRAKE": 17,
    "THROW": 18,
    "AVOID_ADSB": 19,
    "GUIDED_NOGPS": 20,
    "SMART_RTL": 21,
}
MODE_NAMES: dict[int, str] = {v: k for k, v in COPTER_MODES.items()}
STABILIZE, ALT_HOLD, AUTO, GUIDED, LOITER, RTL, LAND, POSHOLD, BRAKE = (
    COPTER_MODES[m]
    for m in (
        "STABILIZE",
        "ALT_HOLD",
        "AUTO",
        "GUIDED",
        "LOITER",
        "RTL",
        "LAND",
        "POSHOLD",
        "BRAKE",
    )
)
FLOWN_MODES = {
    STABILIZE,
    ALT_HOLD,
    AUTO,
    GUIDED,
    LOITER,
    RTL,
    LAND,
    POSHOLD,
    BRAKE,
}  # others: set-mode FAILED
POSITION_MODES = {AUTO, GUIDED, LOITER, RTL, POSHOLD, BRAKE}  # need a position estimate (GPS)
ARMABLE_MODES = {
    STABILIZE,
    ALT_HOLD,
    GUIDED,
    LOITER,
    POSHOLD,
}  # ArduCopter: not AUTO, RTL, LAND, BRAKE
GUIDED_FLAG_MODES = {AUTO, GUIDED, LOITER, RTL, POSHOLD, BRAKE}
