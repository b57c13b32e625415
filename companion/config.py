"""The service's TOML configuration (`swarm-companion run --config drone.toml`).

Every option has a default that works with the simulation harness; see
docs/service.md for the reference and examples/drone.toml for an example.

Each section is a dataclass checked by geo.schema from its declaration: a field's type
says what a value must be (a ``float`` is a finite number, a ``bool`` true or false, an
``int`` an integer) and ``setting(default, gt=..., choices=...)`` adds constraints, so a
field added here is validated without touching the parser. Errors name the file and the
field: ``drone.toml: safety.abort_action: must be one of rtl, land, hold, got 'explode'``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from companion.autopilot import LinkConfig
from companion.bus.config import BusConfig
from companion.errors import ConfigError
from companion.mission import AbortAction
from geo import schema
from geo.limits import BUS_ID_PATTERN, MAX_TEXT_FILE_BYTES, RESERVED_IDS
from geo.schema import setting


class _Section:
    """Sections check their fields by declaration when constructed too (not only parsed)."""

    section: ClassVar[str] = ""

    def __post_init__(self) -> None:
        schema.validate(self, path=self.section, where=_where())


@dataclass(frozen=True)
class DroneSection(_Section):
    section: ClassVar[str] = "drone"
    id: str = setting(
        "d1", pattern=BUS_ID_PATTERN, reserved=RESERVED_IDS
    )  # a bus id (MQTT topic level)
    mission: str = ""  # mission file; empty: wait for `mission start` over the bus


@dataclass(frozen=True)
class CameraSection(_Section):
    section: ClassVar[str] = "camera"
    source: str = (
        ""  # OpenCV VideoCapture source: device index, file, rtsp://, http://...mjpg; empty: none
    )
    width: int = setting(640, ge=1)
    height: int = setting(480, ge=1)
    hfov_deg: float = setting(70.0, gt=0.0, lt=180.0)
    min_confidence: float = setting(
        0.0, ge=0.0, le=1.0
    )  # extra filter on top of the detector's calibrated threshold and track confirmation
    delay_s: float = setting(
        0.0, ge=0.0, le=2.0
    )  # latency from exposure to the frame's arrival (the start value when estimate_delay)
    estimate_delay: bool = True  # refine delay_s online from the static buildings in view


WEIGHTS_MAX_BYTES = 1 << 30  # a weights file named in [perception] is at most this big


@dataclass(frozen=True)
class PerceptionSection(_Section):
    """The detector and DAN weights and settings (companion.perception.pipeline_for): loaded
    and checked at start-up, before takeoff (docs/perception.md, "Deploy your own weights")."""

    section: ClassVar[str] = "perception"
    detector: str | None = setting(
        None, file=True, max_bytes=WEIGHTS_MAX_BYTES
    )  # detector weights (.pt, its .json beside it); unset: the shipped ones
    dan: str | None = setting(
        None, file=True, max_bytes=WEIGHTS_MAX_BYTES
    )  # DAN weights trained on that detector's backbone; unset: the shipped ones
    threshold: float | None = setting(
        None, gt=0.0, lt=1.0
    )  # detection threshold; unset: the one stored with the detector
    max_detections: int = setting(1000, ge=1)  # per camera frame
    # a point this close (m) to a found point's cell is that point's building (0: off)
    merge_m: float = setting(5.0, ge=0.0)


@dataclass(frozen=True)
class PlannerSection(_Section):
    section: ClassVar[str] = "planner"
    policy: str = setting(
        "bottleneck", nonempty=True
    )  # a shipped DDQN ("ddqn:10x10") or a baseline name
    tick_s: float = setting(0.2, gt=0.0)
    survey: bool = True  # fly a survey of the drone's band while no point is known
    # spare drones (companion.planner.Planner.active) once there are this many drones per
    # unvisited point; 0: every drone plans (the default: see docs/service.md)
    spare_factor: float = setting(0.0, ge=0.0)


@dataclass(frozen=True)
class SafetySection(_Section):
    section: ClassVar[str] = "safety"
    abort_action: str = setting("rtl", choices=tuple(AbortAction))
    bus_lost_action: str = setting(
        "continue", choices=("continue", "rtl")
    )  # continue: fly on the last map
    bus_timeout_s: float = setting(20.0, gt=0.0)
    autopilot_timeout_s: float = setting(5.0, gt=0.0)
    peer_stale_s: float = setting(10.0, gt=0.0)
    low_battery_pct: float = setting(25.0, ge=0.0, lt=100.0)
    # supervision (companion/supervisor.py, docs/safety.md "Fault matrix")
    preflight_timeout_s: float = (
        120.0  # wait for home, a position estimate and arming this long, then fail
    )
    telemetry_stale_s: float = 1.0  # a position older than this (heartbeat still there) is stale
    command_failures: int = (
        5  # a goto failing this many times in a row (with backoff): the abort action
    )
    # the autopilot's own guard for a dead companion: ArduPilot's GCS failsafe watching our heartbeats
    gcs_failsafe: str = setting(
        "set", choices=("set", "require", "warn", "off")
    )  # set (FS_GCS_ENABLE, SYSID_MYGCS if needed) | require (refuse to fly) | warn | off
    gcs_failsafe_action: int = 1  # FS_GCS_ENABLE value "set" writes when it is 0: 1 RTL, 5 LAND ...
    gcs_failsafe_timeout_s: float = (
        10.0  # FS_GCS_TIMEOUT "set" writes when it is lower (ArduPilot default 5)
    )


@dataclass(frozen=True)
class ServiceConfig:
    drone: DroneSection = field(default_factory=DroneSection)
    autopilot: LinkConfig = field(
        default_factory=LinkConfig
    )  # the [autopilot] table: see companion.autopilot
    bus: BusConfig = field(default_factory=BusConfig)  # the [bus] table: see companion.bus.config
    camera: CameraSection = field(default_factory=CameraSection)
    perception: PerceptionSection = field(default_factory=PerceptionSection)
    planner: PlannerSection = field(default_factory=PlannerSection)
    safety: SafetySection = field(default_factory=SafetySection)
    base_dir: str = "."

    def path(self, value: str) -> Path:
        """A path from the file, relative to the file's own folder."""
        p = Path(value).expanduser()
        return p if p.is_absolute() else Path(self.base_dir) / p


def _where(label: str = "", base_dir: str | Path | None = None) -> schema.Where:
    return schema.Where(label, None if base_dir is None else Path(base_dir), ConfigError)


def parse_config(text: str, label: str = "config", base_dir: str = ".") -> ServiceConfig:
    """The config in TOML ``text``: every section built and checked by geo.schema from its
    dataclass (``[autopilot]``: LinkConfig, ``[bus]``: BusConfig); unknown sections and keys,
    wrong types, NaN/inf, out-of-range values are one ConfigError ``label: field: problem``.
    Files the config names (``bus.tls_ca`` ...) resolve against ``base_dir``."""
    where = _where(label, base_dir)
    doc = schema.loads_toml(text, where=where)
    cfg = schema.build(ServiceConfig, doc, where=where, skip=("base_dir",))
    return dataclasses.replace(cfg, base_dir=base_dir)


def load_config(path: str | Path) -> ServiceConfig:
    """parse_config of a file: a regular UTF-8 file of bounded size, read once."""
    p = Path(path)
    text = schema.read_text(p, where=_where(str(p)), max_bytes=MAX_TEXT_FILE_BYTES)
    return parse_config(text, label=p.name, base_dir=str(p.parent))


def load_mission_for(
    cfg: ServiceConfig,
    path: str | Path | None = None,
    text: str | None = None,
    *,
    source: str = "mission",
    files: bool = True,
):
    """The mission a drone with config ``cfg`` would fly, checked as ``run`` checks it: the
    file (``path``) or self-contained text (``text``, e.g. from the bus: ``files=False``
    refuses any local file reference), with the grid fitting this bus's digest
    (``bus.summary_k``), this drone's id among the mission's drones and its
    ``planner.policy`` serving the mission's grid. The one check ``mission-file check
    --config``, ``mission start --config`` and ``run`` share."""
    from geo.mission import load_mission, loads_mission

    k = cfg.bus.summary_k
    try:
        m = (
            load_mission(path, summary_k=k)
            if text is None
            else loads_mission(text, source=source, files=files, summary_k=k)
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if cfg.drone.id not in m.drone_ids:
        raise ConfigError(
            f"{m.source}: drones: this drone ({cfg.drone.id!r}, drone.id) is not among "
            f"them ({', '.join(m.drone_ids)})"
        )
    from models.registry import parse_policy

    grid = m.grid()
    try:
        parse_policy(cfg.planner.policy).for_grid(grid.rows, grid.cols)
    except ValueError as exc:
        raise ConfigError(f"planner.policy: {exc}") from None
    return m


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
                raise ConfigError(
                    "bus.keyring cannot be written to TOML; give keyring_file instead"
                )
            table[opt.name] = dict(value) if isinstance(value, dict) else value
        if table:
            doc[f.name] = table
    return dumps_toml(doc)
