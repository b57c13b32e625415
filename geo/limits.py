"""Limits that the whole stack shares, each written once, here, in the lowest layer.

A mission file is validated in geo, but what it may ask for is decided by the layers
above: the autopilot link (altitudes, speeds, system ids), the peer bus (grid sizes its
codec and digest can carry, ids that are MQTT topic levels, the size of a mission
document). Those layers import these constants, so ``mission-file check``, ``mission
start`` and ``run`` accept exactly the same missions, and a mission that passes the check
is one the link and the bus can carry.
"""

from __future__ import annotations

# -- the autopilot link (companion.autopilot) -------------------------------------------

#: Target altitudes, metres above home, that the link sends (check_target refuses others).
ALT_REL_MIN_M = 0.0
ALT_REL_MAX_M = 5000.0
#: Horizontal speeds, m/s, that the link commands: ArduCopter's WPNAV_SPEED range
#: (20..2000 cm/s), inside PX4's MPC_XY_VEL_MAX.
SPEED_MIN_MS = 0.2
SPEED_MAX_MS = 20.0
#: MAVLink system ids (a u8; 0 is broadcast).
SYSID_MIN = 1
SYSID_MAX = 255

# -- the peer bus (companion.bus) -------------------------------------------------------

#: Drone ids and bus mission names: one MQTT topic level, a u8-length string in frames.
BUS_ID_PATTERN = r"[A-Za-z0-9_-]{1,32}"
#: Ids the bus keeps for itself (the operator's key id and topic level).
RESERVED_IDS = ("operator",)
#: A cell is (u16 row, u16 col) on the bus and 0xFFFF means "none": rows, cols <= 0xFFFE.
MAX_GRID_SIDE = 0xFFFE
#: A DIGEST numbers its summary_k x summary_k blocks with a u16.
MAX_DIGEST_BLOCKS = 0xFFFF
#: The digest's block size (BusConfig.summary_k) and its range.
DEFAULT_SUMMARY_K = 4
MAX_SUMMARY_K = 64
#: Largest grid a mission may have (the planner, the survey routes and the shared map hold
#: per-cell arrays; the bus's digest at the default summary_k holds about this many).
MAX_GRID_CELLS = 1_000_000
#: Largest mission document (the self-contained TOML) a START command carries.
MAX_MISSION_BYTES = 64 * 1024

# -- files ------------------------------------------------------------------------------

#: Largest mission or configuration file read from disk.
MAX_TEXT_FILE_BYTES = 1024 * 1024
#: Largest area file (GeoJSON, KML, QGC .plan) read from disk.
MAX_AREA_FILE_BYTES = 16 * 1024 * 1024
#: Deepest nesting of arrays/tables accepted in TOML and JSON documents.
MAX_NESTING = 64


def digest_blocks(rows: int, cols: int, k: int) -> int:
    """Number of k x k digest blocks of a rows x cols grid."""
    return -(-rows // k) * -(-cols // k)


def grid_problem(rows: int, cols: int, summary_k: int = DEFAULT_SUMMARY_K) -> str | None:
    """Why a rows x cols grid cannot be flown (None when it can): the one grid-size rule."""
    if rows < 1 or cols < 1:
        return f"{rows} x {cols} cells is empty"
    if rows > MAX_GRID_SIDE or cols > MAX_GRID_SIDE:
        return (
            f"{rows} x {cols} cells: at most {MAX_GRID_SIDE} cells a side "
            "(the bus carries a cell as two u16); use larger cells"
        )
    if rows * cols > MAX_GRID_CELLS:
        return (
            f"{rows} x {cols} = {rows * cols} cells is more than {MAX_GRID_CELLS}; use larger cells"
        )
    n = digest_blocks(rows, cols, summary_k)
    if n > MAX_DIGEST_BLOCKS:
        return (
            f"{rows} x {cols} cells make {n} digest blocks of {summary_k} x {summary_k} "
            f"(bus.summary_k); the bus carries at most {MAX_DIGEST_BLOCKS}: use larger cells "
            "or a larger summary_k"
        )
    return None
