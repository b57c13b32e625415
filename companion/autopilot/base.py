"""Types shared by every backend: the Telemetry snapshot, command results, mission items,
the errors, and the Autopilot protocol the service codes against.

Units: metres, seconds, degrees for lat/lon, radians for attitude (MAVLink ATTITUDE
convention: yaw clockwise from north, in [-pi, pi]). Velocities are NED, metres per second.
"""

from __future__ import annotations

import math
from collections.abc import AsyncIterator, Callable, Iterable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

# Bounds for goto / mission targets: anything outside is refused before it is sent. One
# place (geo.limits), so that mission files are checked against the same numbers.
from geo.limits import ALT_REL_MAX_M, ALT_REL_MIN_M

NAN = math.nan

# --------------------------------------------------------------------------- errors


class AutopilotError(Exception):
    """Base class of every error the autopilot link raises."""


class NotConnected(AutopilotError):
    """The link is not open: connect() failed (no heartbeat) or close() was called."""


class LinkLost(AutopilotError):
    """The vehicle's heartbeat is older than the link timeout (before or during a command)."""


class CommandTimeout(AutopilotError):
    """No acknowledgement (or confirmation) arrived after every retry."""

    def __init__(self, what: str, attempts: int, timeout_s: float):
        super().__init__(
            f"{what}: no acknowledgement after {attempts} attempt(s) of {timeout_s:g} s"
        )
        self.what = what
        self.attempts = attempts


class CommandRejected(AutopilotError):
    """The vehicle acknowledged with a result other than MAV_RESULT_ACCEPTED.

    ``result`` is the MAV_RESULT number, ``result_name`` its name (e.g. ``MAV_RESULT_DENIED``).
    """

    def __init__(self, what: str, result: int, result_name: str):
        super().__init__(f"{what}: {result_name}")
        self.what = what
        self.result = result
        self.result_name = result_name


class WrongMode(AutopilotError):
    """The request needs a flight mode the vehicle is not in (e.g. goto outside GUIDED)."""


class MissionUploadError(AutopilotError):
    """The vehicle ended a mission upload with a MISSION_ACK other than MAV_MISSION_ACCEPTED."""

    def __init__(self, result: int, result_name: str):
        super().__init__(f"mission upload refused: {result_name}")
        self.result = result
        self.result_name = result_name


# ---------------------------------------------------------------------------- values


@dataclass(frozen=True, slots=True)
class Telemetry:
    """An immutable snapshot of the vehicle state; the link replaces it on every update.

    ``stamp`` is the time.monotonic() of the last update of any field, ``position_stamp``
    that of the last position (GLOBAL_POSITION_INT). Fields never received are NaN
    (floats), "UNKNOWN" (mode), False (armed), 0 (gps_fix: MAV_GPS_FIX_TYPE) or None (home).
    ``home`` is (lat, lon, alt_amsl).

    For supervision: ``time_boot_ms`` (the autopilot's boot clock, from any message that
    carries it; 0 before the first), ``reboots`` (how often it went backwards: the
    autopilot rebooted), ``ekf_flags`` (EKF_STATUS_REPORT flags, None before the first),
    ``prearm_ok`` (SYS_STATUS MAV_SYS_STATUS_PREARM_CHECK health; None when not reported).
    """

    stamp: float = 0.0
    lat: float = NAN
    lon: float = NAN
    alt_rel: float = NAN
    alt_amsl: float = NAN
    roll: float = NAN
    pitch: float = NAN
    yaw: float = NAN
    vn: float = NAN
    ve: float = NAN
    vd: float = NAN
    mode: str = "UNKNOWN"
    armed: bool = False
    battery_pct: float = NAN
    battery_v: float = NAN
    gps_fix: int = 0
    home: tuple[float, float, float] | None = None
    position_stamp: float = 0.0
    system_status: int = 0
    landed_state: int = 0
    time_boot_ms: int = 0
    reboots: int = 0
    ekf_flags: int | None = None
    prearm_ok: bool | None = None

    @property
    def has_position(self) -> bool:
        """True once a position has been received."""
        return math.isfinite(self.lat) and math.isfinite(self.lon)


@dataclass(frozen=True, slots=True)
class StatusText:
    """One STATUSTEXT of the vehicle: ``seq`` counts them from the link's start."""

    seq: int
    stamp: float  # time.monotonic() of receipt
    severity: int  # MAV_SEVERITY (0 emergency ... 7 debug)
    text: str


@dataclass(frozen=True, slots=True)
class CommandResult:
    """The acknowledgement of a command: ``result`` is MAV_RESULT_ACCEPTED (0) here, since
    anything else raises CommandRejected. ``rtt_s`` runs from the last (re)send to the ack."""

    command: int
    name: str
    result: int
    result_name: str
    attempts: int
    rtt_s: float


@dataclass(frozen=True, slots=True)
class GotoResult:
    """What goto() established.

    ``confirmed`` is True when the vehicle acknowledged the new target: by a COMMAND_ACK
    (PX4: DO_REPOSITION) or, for ArduPilot's SET_POSITION_TARGET_GLOBAL_INT which has no ACK,
    by a POSITION_TARGET_GLOBAL_INT echo matching the target. ``how`` says which:
    "command_ack", "position_target_echo", or "sent" (the vehicle does not stream
    POSITION_TARGET_GLOBAL_INT, so the target was sent once and nothing confirms it).
    ``rtt_s`` is the time from the last send to the confirmation (None when "sent").
    Reaching the target is a separate question: see Autopilot.wait_reached().
    """

    lat: float
    lon: float
    alt_rel: float
    confirmed: bool
    how: str
    attempts: int
    rtt_s: float | None


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One mission item (MISSION_ITEM_INT), by default a MAV_CMD_NAV_WAYPOINT (16) at a
    relative altitude (frame MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = 6)."""

    lat: float
    lon: float
    alt_rel: float
    command: int = 16
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    frame: int = 6
    autocontinue: bool = True


@dataclass(slots=True)
class LinkStats:
    """Counters of what the link received, sent and dropped."""

    received: int = 0
    sent: int = 0
    bad_data: int = 0
    bad_signature: int = 0
    parse_errors: int = 0
    foreign: int = 0
    link_losses: int = 0
    by_type: dict[str, int] = field(default_factory=dict)


# --------------------------------------------------------------------------- checks


def check_target(lat: float, lon: float, alt_rel: float) -> None:
    """Raise ValueError unless (lat, lon, alt_rel) is a finite, plausible target."""
    for name, value in (("lat", lat), ("lon", lon), ("alt_rel", alt_rel)):
        if (
            not isinstance(value, (int, float))
            or isinstance(value, bool)
            or not math.isfinite(value)
        ):
            raise ValueError(f"target {name} must be a finite number, got {value!r}")
    if abs(lat) > 90.0:
        raise ValueError(f"target latitude {lat} is outside [-90, 90] degrees")
    if abs(lon) > 180.0:
        raise ValueError(f"target longitude {lon} is outside [-180, 180] degrees")
    if not ALT_REL_MIN_M <= alt_rel <= ALT_REL_MAX_M:
        raise ValueError(
            f"target altitude {alt_rel} m is outside [{ALT_REL_MIN_M:g}, {ALT_REL_MAX_M:g}] m above home"
        )


def distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle (haversine) distance in metres on a spherical Earth."""
    r = 6371008.8
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * r * math.asin(min(1.0, math.sqrt(a)))


# -------------------------------------------------------------------------- protocol


@runtime_checkable
class Autopilot(Protocol):
    """One vehicle, whatever the backend. Every command raises NotConnected, LinkLost,
    CommandTimeout or CommandRejected when it cannot be carried out."""

    @property
    def telemetry(self) -> Telemetry: ...
    @property
    def link_ok(self) -> bool: ...
    @property
    def heartbeat_age(self) -> float: ...
    @property
    def sysid(self) -> int: ...

    def telemetry_updates(self) -> AsyncIterator[Telemetry]: ...
    async def wait_for(
        self, predicate: Callable[[Telemetry], bool], timeout: float
    ) -> Telemetry: ...
    async def wait_reached(
        self,
        lat: float,
        lon: float,
        alt_rel: float,
        *,
        radius_m: float = 1.0,
        timeout: float = 60.0,
    ) -> Telemetry: ...
    async def arm(self) -> CommandResult: ...
    async def disarm(self) -> CommandResult: ...
    async def set_mode(self, mode: str) -> CommandResult: ...
    async def takeoff(self, alt_rel: float) -> CommandResult: ...
    async def goto(self, lat: float, lon: float, alt_rel: float) -> GotoResult: ...
    async def hold(self) -> CommandResult: ...
    async def rtl(self) -> CommandResult: ...
    async def land(self) -> CommandResult: ...
    async def upload_mission(
        self, items: Iterable[MissionItem | tuple[float, float, float]]
    ) -> int: ...
    async def start_mission(self) -> CommandResult: ...
    async def command_long(self, command: int, *params: float) -> CommandResult: ...
    async def close(self) -> None: ...


def as_mission_items(
    items: Iterable[MissionItem | tuple[float, float, float]],
) -> list[MissionItem]:
    """Normalise (lat, lon, alt_rel) tuples to MissionItem and validate every target."""
    out: list[MissionItem] = []
    for i, it in enumerate(items):
        try:
            if isinstance(it, MissionItem):
                item = it
            else:
                lat, lon, alt_rel = it
                item = MissionItem(float(lat), float(lon), float(alt_rel))
            check_target(item.lat, item.lon, item.alt_rel)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"mission item {i}: expected (lat, lon, alt_rel) or MissionItem: {exc}"
            ) from None
        out.append(item)
    if not out:
        raise ValueError("a mission needs at least one item")
    return out
