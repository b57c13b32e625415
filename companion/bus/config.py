"""BusConfig: every option of the peer bus, with defaults that work for the harness.

Each option is checked by geo.schema from its declaration (type + ``setting`` rule), so an
option added here is validated without more code; the limits shared with mission files
(ids, summary_k) come from geo.limits."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.bus.security import Keyring
from companion.bus.state import default_state_dir
from companion.errors import ConfigError
from geo.limits import BUS_ID_PATTERN, DEFAULT_SUMMARY_K, MAX_SUMMARY_K
from geo.schema import Where, build, internal, setting, validate

log = logging.getLogger("companion.bus")

SIM_SECRET = "swarm-companion-simulation-only"


@dataclass
class BusConfig:
    """Broker address, credentials, keys and protocol knobs.

    ``keyring`` (or ``keyring_file``) holds the payload keys; without either, keys are
    derived from ``secret``, whose default is public and fit for simulations only.
    """

    host: str = setting("127.0.0.1", nonempty=True)
    port: int = setting(1883, ge=1, le=65535)
    mission: str = setting("default", pattern=BUS_ID_PATTERN)  # topics live under swarm/<mission>/
    username: str | None = None
    password: str | None = None
    tls_ca: str | None = setting(None, file=True)  # CA file: enables TLS
    tls_cert: str | None = setting(None, file=True)  # client certificate (optional)
    tls_key: str | None = setting(None, file=True)
    tls_insecure: bool = False  # skip the server hostname check (self-signed test setups)
    secret: str = setting(SIM_SECRET, nonempty=True)
    keyring_file: str | None = setting(None, file=True)
    keyring: Keyring | None = internal(None)  # a live object, never read from a file
    scheme: str = setting(
        "delta", choices=("delta", "naive")
    )  # naive: full map every tick, for comparison
    summary_k: int = setting(
        DEFAULT_SUMMARY_K, ge=1, le=MAX_SUMMARY_K
    )  # block size of the downsampled digest
    digest_period_s: float = setting(5.0, gt=0.0)  # at most this often, when the points changed
    digest_idle_s: float = setting(30.0, gt=0.0)  # at least this often
    stale_timeout_s: float = setting(5.0, gt=0.0)
    repair_jitter_s: float = setting(0.2, ge=0.0)
    repair_grace_s: float = setting(
        2.0, ge=0.0
    )  # periodic digests: do not repair entries this young
    max_payload: int = setting(70_000, ge=1024, le=268_435_455)  # MQTT's largest packet
    max_skew_s: float = setting(60.0, gt=0.0)
    replay_window_s: float = setting(
        5.0, gt=0.0
    )  # frames reordered by less than this are still accepted
    max_command_age_s: float = setting(
        30.0, gt=0.0
    )  # an operator start older than this (receiver's HLC) is refused
    state_dir: str = ""  # replay state + clock across restarts; "" = state.default_state_dir()
    persist_state: bool = True  # False: nothing survives a restart (tests, throwaway runs)
    keepalive_s: int = setting(5, ge=1, le=65535)
    connect_timeout_s: float = setting(5.0, gt=0.0)
    flush_timeout_s: float = setting(
        5.0, ge=0.0
    )  # close(), commands: wait this long at most for the broker to confirm them
    liveness_s: float = setting(
        10.0, gt=0.0
    )  # own frames not back from the broker this long (or 3 x its lag): reconnect
    reconnect_min_s: float = setting(0.1, gt=0.0)
    reconnect_max_s: float = setting(5.0, gt=0.0)

    def __post_init__(self) -> None:
        """Every field checked by its declaration (geo.schema: types, ranges, NaN/inf, files
        that must be regular files); ConfigError ``bus.FIELD: problem``."""
        validate(self, path="bus", where=Where(error=ConfigError))

    @classmethod
    def from_dict(cls, doc: dict[str, Any], where: Where | None = None) -> BusConfig:
        """From a TOML table (e.g. the service's [bus]); unknown keys are a ConfigError."""
        return build(cls, doc, path="bus", where=where or Where(error=ConfigError))

    @property
    def prefix(self) -> str:
        """Topic prefix of the mission."""
        return f"swarm/{self.mission}"

    def state_path(self, drone_id: str) -> Path | None:
        """The state file of `drone_id` in this mission (None when persist_state is off)."""
        if not self.persist_state:
            return None
        base = Path(self.state_dir).expanduser() if self.state_dir else default_state_dir()
        return base / f"bus-{self.mission}-{drone_id}.json"

    def keys(self) -> Keyring:
        """The keyring to sign and verify with."""
        if self.keyring is not None:
            return self.keyring
        if self.keyring_file:
            self.keyring = Keyring.from_toml(self.keyring_file)
        else:
            if self.secret == SIM_SECRET:
                log.warning(
                    "bus payload keys derived from the public simulation secret",
                    extra={"mission": self.mission},
                )
            self.keyring = Keyring.from_secret(self.secret)
        return self.keyring
