"""BusConfig: every option of the peer bus, with defaults that work for the harness."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Any

from companion.bus.codec import valid_id
from companion.bus.security import Keyring
from companion.errors import UsageError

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
    keepalive_s: int = 5
    connect_timeout_s: float = 5.0
    flush_timeout_s: float = 5.0  # close(), commands: wait this long at most for the broker to confirm them
    reconnect_min_s: float = 0.1
    reconnect_max_s: float = 5.0

    def __post_init__(self) -> None:
        if not valid_id(self.mission):
            raise UsageError(f"bus: mission {self.mission!r} must be 1-32 of [A-Za-z0-9_-]")
        if self.scheme not in ("delta", "naive"):
            raise UsageError(f"bus: scheme must be 'delta' or 'naive', not {self.scheme!r}")
        if not 1 <= self.summary_k <= 64:
            raise UsageError("bus: summary_k must be 1..64")
        if not 0 < self.port < 65536:
            raise UsageError(f"bus: port {self.port} out of range")
        for name in ("digest_period_s", "digest_idle_s", "stale_timeout_s", "reconnect_min_s", "reconnect_max_s",
                     "connect_timeout_s", "max_skew_s", "replay_window_s"):
            if not getattr(self, name) > 0:
                raise UsageError(f"bus: {name} must be > 0")
        if not self.flush_timeout_s >= 0:
            raise UsageError("bus: flush_timeout_s must be >= 0")
        if self.max_payload < 1024:
            raise UsageError("bus: max_payload must be >= 1024")

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> BusConfig:
        """From a TOML table (e.g. the service's [bus]); unknown keys are a UsageError."""
        names = {f.name for f in dataclasses.fields(cls)} - {"keyring"}
        unknown = set(doc) - names
        if unknown:
            raise UsageError(f"bus: unknown option(s) {', '.join(sorted(unknown))}")
        try:
            return cls(**doc)
        except TypeError as exc:
            raise UsageError(f"bus: {exc}") from exc

    @property
    def prefix(self) -> str:
        """Topic prefix of the mission."""
        return f"swarm/{self.mission}"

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
