"""BusConfig: every option of the peer bus, with defaults that work for the harness."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.bus.codec import valid_id
from companion.bus.security import Keyring
from companion.bus.state import default_state_dir
from companion.errors import ConfigError

log = logging.getLogger("companion.bus")

SIM_SECRET = "swarm-companion-simulation-only"


@dataclass
class BusConfig:
    """Broker address, credentials, keys and protocol knobs.

    ``keyring`` (or ``keyring_file``) holds the payload keys; without either, keys are
    derived from ``secret``, whose default is public and fit for simulations only.
    """

    host: str = "127.0.0.1"
    port: int = 1883
    mission: str = "default"  # topics live under swarm/<mission>/
    username: str | None = None
    password: str | None = None
    tls_ca: str | None = None  # CA file: enables TLS
    tls_cert: str | None = None  # client certificate (optional)
    tls_key: str | None = None
    tls_insecure: bool = False  # skip the server hostname check (self-signed test setups)
    secret: str = SIM_SECRET
    keyring_file: str | None = None
    keyring: Keyring | None = field(default=None, repr=False)
    scheme: str = "delta"  # "delta" (ours) or "naive" (full map every tick; for comparison)
    summary_k: int = 4  # block size of the downsampled digest
    digest_period_s: float = 5.0  # at most this often, when the points changed
    digest_idle_s: float = 30.0  # at least this often
    stale_timeout_s: float = 5.0
    repair_jitter_s: float = 0.2
    repair_grace_s: float = 2.0  # periodic digests: do not repair entries this young
    max_payload: int = 70_000
    max_skew_s: float = 60.0
    replay_window_s: float = 5.0  # frames reordered by less than this are still accepted
    max_command_age_s: float = 30.0  # an operator start older than this (receiver's HLC) is refused
    state_dir: str = ""  # replay state + clock across restarts; "" = state.default_state_dir()
    persist_state: bool = True  # False: nothing survives a restart (tests, throwaway runs)
    keepalive_s: int = 5
    connect_timeout_s: float = 5.0
    flush_timeout_s: float = 5.0  # close(), commands: wait this long at most for the broker to confirm them
    reconnect_min_s: float = 0.1
    reconnect_max_s: float = 5.0

    def __post_init__(self) -> None:
        if not isinstance(self.state_dir, str):
            raise ConfigError(f"bus: state_dir must be a path string, not {self.state_dir!r}")
        if not isinstance(self.persist_state, bool):  # "false" as a string is truthy
            raise ConfigError(f"bus: persist_state must be true or false, not {self.persist_state!r}")
        for name in ("max_skew_s", "replay_window_s", "max_command_age_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ConfigError(f"bus: {name} must be a number of seconds, not {v!r}")
        if not valid_id(self.mission):
            raise ConfigError(f"bus: mission {self.mission!r} must be 1-32 of [A-Za-z0-9_-]")
        if self.scheme not in ("delta", "naive"):
            raise ConfigError(f"bus: scheme must be 'delta' or 'naive', not {self.scheme!r}")
        if not 1 <= self.summary_k <= 64:
            raise ConfigError("bus: summary_k must be 1..64")
        if not 0 < self.port < 65536:
            raise ConfigError(f"bus: port {self.port} out of range")
        for name in ("digest_period_s", "digest_idle_s", "stale_timeout_s", "reconnect_min_s", "reconnect_max_s",
                     "connect_timeout_s", "max_skew_s", "replay_window_s", "max_command_age_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"bus: {name} must be > 0")
        if not self.flush_timeout_s >= 0:
            raise ConfigError("bus: flush_timeout_s must be >= 0")
        if self.max_payload < 1024:
            raise ConfigError("bus: max_payload must be >= 1024")

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> BusConfig:
        """From a TOML table (e.g. the service's [bus]); unknown keys are a ConfigError."""
        names = {f.name for f in dataclasses.fields(cls)} - {"keyring"}
        unknown = set(doc) - names
        if unknown:
            raise ConfigError(f"bus: unknown option(s) {', '.join(sorted(unknown))}")
        try:
            return cls(**doc)
        except TypeError as exc:
            raise ConfigError(f"bus: {exc}") from exc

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
                log.warning("bus payload keys derived from the public simulation secret",
                            extra={"mission": self.mission})
            self.keyring = Keyring.from_secret(self.secret)
        return self.keyring
