"""The companion's link to its autopilot (MAVLink), one module per capability.

    from companion.autopilot import connect
    ap = await connect("udpout:127.0.0.1:14550", flavour="ardupilot")
    await ap.set_mode("GUIDED"); await ap.arm(); await ap.takeoff(20)
    res = await ap.goto(lat, lon, 20)        # GotoResult: see its docstring
    await ap.wait_reached(lat, lon, 20, radius_m=2)
    await ap.rtl(); await ap.close()

Modules: connection (connection strings), link (reader thread, heartbeat, link loss,
hostile-input counters), telemetry (Telemetry snapshots, stream requests), commands
(COMMAND_LONG/INT with ack, timeout, retry), mission (upload protocol), flavours
(ArduPilot / PX4 modes and conventions), signing (MAVLink 2 signing), pymavlink_backend
and mavsdk_backend (the same Autopilot interface over two MAVLink implementations).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from companion.autopilot.base import (
    Autopilot,
    AutopilotError,
    CommandRejected,
    CommandResult,
    CommandTimeout,
    GotoResult,
    LinkLost,
    LinkStats,
    MissionItem,
    MissionUploadError,
    NotConnected,
    Telemetry,
    WrongMode,
    check_target,
    distance_m,
)
from companion.autopilot.flavours import get as get_flavour
from geo.limits import SYSID_MAX, SYSID_MIN
from geo.schema import Where, setting, validate

BACKENDS = ("pymavlink", "mavsdk")


async def connect(
    url: str,
    flavour: str = "ardupilot",
    backend: str = "pymavlink",
    signing_key: bytes | str | None = None,
    *,
    accept_unsigned: bool = False,
    target_system: int | None = None,
    source_system: int | None = None,
    heartbeat_timeout: float = 3.0,
    connect_timeout: float = 10.0,
    command_timeout: float = 1.0,
    command_retries: int = 3,
    tlog: str | None = None,
) -> Autopilot:
    """Open ``url`` (see companion.autopilot.connection), wait for the vehicle's heartbeat,
    request the telemetry streams, and return the Autopilot.

    ``signing_key``: 32 bytes or 64 hex digits: sign what we send, check what we receive.
    ``target_system``: the vehicle's system id (default: the first autopilot heard).
    ``source_system``: our system id (default: the vehicle's, as a companion on board).
    ``tlog``: record the link (both directions) to this .tlog file (pymavlink backend).
    Raises ValueError for a bad argument, NotConnected when nothing answers in
    ``connect_timeout`` seconds or the link cannot be opened.
    """
    fl = get_flavour(flavour)
    if backend == "pymavlink":
        from companion.autopilot.pymavlink_backend import PymavlinkAutopilot

        return await PymavlinkAutopilot.open(
            url,
            fl,
            signing_key=signing_key,
            accept_unsigned=accept_unsigned,
            target_system=target_system,
            source_system=source_system,
            heartbeat_timeout=heartbeat_timeout,
            connect_timeout=connect_timeout,
            command_timeout=command_timeout,
            command_retries=command_retries,
            tlog=tlog,
        )
    if backend == "mavsdk":
        from companion.autopilot.mavsdk_backend import MavsdkAutopilot

        return await MavsdkAutopilot.open(
            url,
            fl,
            signing_key=signing_key,
            target_system=target_system,
            heartbeat_timeout=heartbeat_timeout,
            connect_timeout=connect_timeout,
            tlog=tlog,
        )
    raise ValueError(f"unknown autopilot backend {backend!r}; use {' or '.join(BACKENDS)}")


@dataclass(frozen=True)
class LinkConfig:
    """The ``[autopilot]`` table of the companion's TOML configuration.

    Every key is optional; the defaults suit the mock harness::

        [autopilot]
        url = "udpout:127.0.0.1:14550"
        flavour = "ardupilot"          # or "px4"
        backend = "pymavlink"          # or "mavsdk"
        signing_key = ""               # 64 hex digits to sign the link
        accept_unsigned = false
        heartbeat_timeout = 3.0
        command_timeout = 1.0
        command_retries = 3
        tlog = ""                      # record the link to this .tlog
    """

    url: str = setting("udpout:127.0.0.1:14550", nonempty=True)
    flavour: str = "ardupilot"
    backend: str = setting("pymavlink", choices=BACKENDS)
    signing_key: str = ""
    accept_unsigned: bool = False  # a boolean: the string "false" is refused, not read as true
    target_system: int | None = setting(None, ge=SYSID_MIN, le=SYSID_MAX)
    heartbeat_timeout: float = setting(3.0, gt=0.0)
    connect_timeout: float = setting(10.0, gt=0.0)
    command_timeout: float = setting(1.0, gt=0.0)
    command_retries: int = setting(3, ge=0, le=100)
    tlog: str = ""

    def __post_init__(self) -> None:
        """Every field checked by its declaration (geo.schema), then what only the link
        knows: the connection string, the flavour, the signing key. ConfigError, one line."""
        from companion.autopilot import signing
        from companion.autopilot.connection import parse
        from companion.errors import ConfigError

        validate(self, path="autopilot", where=Where(error=ConfigError))
        for name, check in (
            ("url", parse),
            ("flavour", get_flavour),
            ("signing_key", lambda k: k and signing.parse_key(k)),
        ):
            try:
                check(getattr(self, name))
            except ValueError as exc:
                raise ConfigError(f"autopilot.{name}: {exc}") from None

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any], where: Where | None = None) -> LinkConfig:
        """Validate a parsed TOML table; companion.errors.ConfigError (one line) if bad."""
        from companion.errors import ConfigError
        from geo.schema import build

        return build(cls, table, path="autopilot", where=where or Where(error=ConfigError))

    async def connect(self) -> Autopilot:
        """connect() with these settings."""
        return await connect(
            self.url,
            self.flavour,
            self.backend,
            self.signing_key or None,
            accept_unsigned=self.accept_unsigned,
            target_system=self.target_system,
            heartbeat_timeout=self.heartbeat_timeout,
            connect_timeout=self.connect_timeout,
            command_timeout=self.command_timeout,
            command_retries=self.command_retries,
            tlog=self.tlog or None,
        )


__all__ = [
    "Autopilot",
    "AutopilotError",
    "CommandRejected",
    "CommandResult",
    "CommandTimeout",
    "GotoResult",
    "LinkConfig",
    "LinkLost",
    "LinkStats",
    "MissionItem",
    "MissionUploadError",
    "NotConnected",
    "Telemetry",
    "WrongMode",
    "check_target",
    "connect",
    "distance_m",
]
