"""The service's TOML configuration (`swarm-companion run --config drone.toml`).

Every option has a default that works with the simulation harness; see
docs/service.md for the reference and examples/drone.toml for an example. Errors name
the file and the field: ``drone.toml: safety.abort_action: must be one of rtl, land, hold``.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.autopilot import LinkConfig
from companion.bus.config import BusConfig
from companion.errors import ConfigError


@dataclass(frozen=True)
class DroneSection:
    id: str = "d1"
    mission: str = ""  # mission file; empty: wait for `mission start` over the bus


@dataclass(frozen=True)
class CameraSection:
    source: str = ""  # OpenCV VideoCapture source: device index, file, rtsp://, http://...mjpg; empty: none
    width: int = 640
    height: int = 480
    hfov_deg: float = 70.0
    min_confidence: float = 0.0  # extra filter on top of the detector's calibrated threshold and track confirmation


@dataclass(frozen=True)
class PlannerSection:
    policy: str = "bottleneck"  # a shipped DDQN ("ddqn:10x10") or a baseline name
    tick_s: float = 0.2
    survey: bool = True  # fly a survey of the drone's band while no point is known


@dataclass(frozen=True)
class SafetySection:
    abort_action: str = "rtl"  # rtl | land | hold
    bus_lost_action: str = "continue"  # continue (fly on the last map) | rtl
    bus_timeout_s: float = 20.0
    autopilot_timeout_s: float = 5.0
    peer_stale_s: float = 10.0
    low_battery_pct: float = 25.0


@dataclass(frozen=True)
class ServiceConfig:
    drone: DroneSection = field(default_factory=DroneSection)
    autopilot: LinkConfig = field(default_factory=LinkConfig)  # the [autopilot] table: see companion.autopilot
    bus: BusConfig = field(default_factory=BusConfig)  # the [bus] table: see companion.bus.config
    camera: CameraSection = field(default_factory=CameraSection)
    planner: PlannerSection = field(default_factory=PlannerSection)
    safety: SafetySection = field(default_factory=SafetySection)
    base_dir: str = "."

    def path(self, value: str) -> Path:
        """A path from the file, relative to the file's own folder."""
        p = Path(value).expanduser()
        return p if p.is_absolute() else Path(self.base_dir) / p


CHOICES = {
    ("safety", "abort_action"): ("rtl", "land", "hold"),
    ("safety", "bus_lost_action"): ("continue", "rtl"),
}
POSITIVE = {"tick_s", "bus_timeout_s", "autopilot_timeout_s",
            "peer_stale_s", "width", "height", "hfov_deg"}


def _coerce(where: str, value: Any, typ: Any) -> Any:
    origin = typing.get_origin(typ)
    if origin is dict:
        if not isinstance(value, dict) or not all(isinstance(v, str) for v in value.values()):
            raise ConfigError(f"{where}: must be a table of strings")
        return dict(value)
    if typ is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if typ in (int, float) and isinstance(value, bool) or not isinstance(value, typ):
        raise ConfigError(f"{where}: must be {typ.__name__}, got {type(value).__name__} {value!r}")
    return value


def _section(name: str, cls: type, table: Any, label: str) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"{label}: [{name}] must be a table")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in table.items():
        where = f"{label}: {name}.{key}"
        if key not in known:
            raise ConfigError(f"{where}: unknown option (known: {', '.join(sorted(known))})")
        value = _coerce(where, value, hints[key])
        if (name, key) in CHOICES and value not in CHOICES[(name, key)]:
            raise ConfigError(f"{where}: must be one of {', '.join(CHOICES[(name, key)])}, got {value!r}")
        if key in POSITIVE and value <= 0:
            raise ConfigError(f"{where}: must be > 0, got {value!r}")
        kwargs[key] = value
    return cls(**kwargs)


def parse_config(text: str, label: str = "config", base_dir: str = ".") -> ServiceConfig:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{label}: not valid TOML: {exc}") from None
    sections = {f.name: f.type for f in dataclasses.fields(ServiceConfig) if f.name != "base_dir"}
    hints = typing.get_type_hints(ServiceConfig)
    kwargs: dict[str, Any] = {}
    for name, table in doc.items():
        if name not in sections:
            raise ConfigError(f"{label}: unknown section [{name}] (known: {', '.join(sections)})")
        if name in ("bus", "autopilot"):  # validated by their own packages: one set of rules
            if not isinstance(table, dict):
                raise ConfigError(f"{label}: [{name}] must be a table")
            try:
                kwargs[name] = BusConfig.from_dict(table) if name == "bus" else LinkConfig.from_mapping(table)
            except ConfigError as exc:
                raise ConfigError(f"{label}: {exc}") from None
            continue
        kwargs[name] = _section(name, hints[name], table, label)
    cfg = ServiceConfig(**kwargs, base_dir=base_dir)
    if not 0 <= cfg.safety.low_battery_pct < 100:
        raise ConfigError(f"{label}: safety.low_battery_pct: must be in [0, 100)")
    return cfg


def load_config(path: str | Path) -> ServiceConfig:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config: {exc.strerror}") from None
    return parse_config(text, label=p.name, base_dir=str(p.parent))


def dumps_config(cfg: ServiceConfig) -> str:
    """``cfg`` as drone.toml text that ``parse_config`` reads back to the same config.

    Only options that differ from their defaults are written (``base_dir`` never: it is
    where the file lives). A bus ``keyring`` object cannot be written: use ``keyring_file``.
    """
    from geo.mission import dumps_toml

    doc: dict[str, dict[str, Any]] = {}
    for f in dataclasses.fields(ServiceConfig):
        if f.name == "base_dir":
            continue
        section = getattr(cfg, f.name)
        default = type(section)()
        table = {}
        for opt in dataclasses.fields(section):
            value = getattr(section, opt.name)
            if value is None or value == getattr(default, opt.name):
                continue
            if opt.name == "keyring":
                raise ConfigError("bus.keyring cannot be written to TOML; give keyring_file instead")
            table[opt.name] = dict(value) if isinstance(value, dict) else value
        if table:
            doc[f.name] = table
    return dumps_toml(doc)
