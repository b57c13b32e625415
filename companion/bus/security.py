"""Payload authentication and replay protection for the peer bus.

Every frame ends in a 16-byte HMAC-SHA256 tag (truncated, RFC 2104 / NIST SP 800-107)
computed with the *sender's* key over ``mission prefix | frame``, so a message forged
without the key, altered in flight, or replayed into another mission is rejected even on
an open broker. Keys are per drone (plus one operator key, id ``operator``); a
:class:`Keyring` holds them, either listed explicitly (real use: a TOML file per mission)
or derived from one mission secret (single-machine simulations).

Replay protection: stamps come from each sender's hybrid logical clock, so they strictly
increase per sender and identify a frame. Per (sender, kind) the receiver keeps the
highest accepted stamp and the stamps accepted within ``window_s`` below it: a frame is
dropped if its stamp was seen or is older than the window. Frames reordered by less than
the window are still accepted (MQTT keeps order only per topic and QoS; the merge does
not care about order). Kinds are tracked separately. Stamps more than ``max_skew_s`` ahead of the receiver's clock are refused
(a broken clock would otherwise lock out a sender's later messages).

Why HMAC and not Ed25519: 16 bytes per frame instead of 64 (state frames are ~40 bytes,
so this matters for the bandwidth target) and no dependency beyond the standard library.
The cost: a receiver holds the keys it verifies with, so a drone that is taken over could
sign as a peer. The broker's per-drone ACL (deploy/mosquitto/) closes that hole: a drone
can only publish under its own topics, and receivers check that the sender in the frame
matches the topic it arrived on.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from companion.bus.clock import HybridClock
from companion.bus.codec import (
    Body,
    DecodeError,
    Header,
    Kind,
    decode_body,
    decode_header,
    encode,
    valid_id,
)
from companion.errors import UsageError

MAC_LEN = 16
OPERATOR = "operator"
_DERIVE = b"swarm-companion/bus/v1/key/"


class Keyring:
    """Per-sender HMAC keys: explicit ones, else derived from a mission secret."""

    def __init__(self, keys: Mapping[str, bytes] | None = None, secret: bytes | None = None) -> None:
        self._keys = dict(keys or {})
        self._secret = secret
        for ident, key in self._keys.items():
            if not valid_id(ident) or len(key) < 16:
                raise UsageError(f"keyring: bad entry for {ident!r} (ids [A-Za-z0-9_-], keys >= 16 bytes)")
        if secret is not None and len(secret) < 16:
            raise UsageError("keyring: the mission secret must be at least 16 bytes")

    @classmethod
    def from_secret(cls, secret: bytes | str) -> Keyring:
        """Every id's key is HMAC(secret, id): for simulations where one secret is enough."""
        return cls(secret=secret.encode() if isinstance(secret, str) else secret)

    @classmethod
    def generate(cls, ids: Iterable[str]) -> Keyring:
        """Fresh random 32-byte keys for `ids` (and the operator)."""
        return cls({i: os.urandom(32) for i in [*ids, OPERATOR]})

    @classmethod
    def from_toml(cls, path: str | Path) -> Keyring:
        """Load ``[keys] id = "hex"`` and/or ``secret = "hex"`` from a TOML file."""
        try:
            doc = tomllib.loads(Path(path).read_text())
            keys = {k: bytes.fromhex(v) for k, v in doc.get("keys", {}).items()}
            secret = bytes.fromhex(doc["secret"]) if "secret" in doc else None
        except (OSError, tomllib.TOMLDecodeError, ValueError, TypeError, AttributeError) as exc:
            raise UsageError(f"cannot read keyring {path}: {exc}") from exc
        if not keys and secret is None:
            raise UsageError(f"keyring {path} has neither [keys] nor secret")
        return cls(keys, secret)

    def to_toml(self) -> str:
        """The explicit keys as TOML (secrets are not written)."""
        return "[keys]\n" + "".join(f'{k} = "{v.hex()}"\n' for k, v in sorted(self._keys.items()))

    def key(self, ident: str) -> bytes | None:
        """The key of `ident`, or None when it is unknown."""
        if ident in self._keys:
            return self._keys[ident]
        if self._secret is not None and valid_id(ident):
            return hmac.new(self._secret, _DERIVE + ident.encode(), hashlib.sha256).digest()
        return None


def mac(key: bytes, context: bytes, frame: bytes) -> bytes:
    """The 16-byte tag of `frame` in `context` (the mission's topic prefix)."""
    return hmac.new(key, context + b"\0" + frame, hashlib.sha256).digest()[:MAC_LEN]


class Sealer:
    """Builds authenticated frames for one sender."""

    def __init__(self, sender: str, keyring: Keyring, context: str, clock: HybridClock) -> None:
        key = keyring.key(sender)
        if key is None:
            raise UsageError(f"no key for {sender!r} in the keyring")
        if not valid_id(sender):
            raise UsageError(f"invalid id {sender!r}: use 1-32 of [A-Za-z0-9_-]")
        self.sender, self._key, self._context, self.clock = sender, key, context.encode(), clock

    def seal(self, kind: Kind, body: Body, stamp_us: int | None = None) -> bytes:
        """Frame + tag; stamped now on the sender's clock unless `stamp_us` is given."""
        frame = encode(kind, self.sender, self.clock.now_us() if stamp_us is None else stamp_us, body)
        return frame + mac(self._key, self._context, frame)

    def own_stamp(self, payload: bytes) -> int | None:
        """The stamp (us) of `payload` if it is an authentic frame of this sender, else None.

        Used on the frames the broker echoes back to their sender, to measure its lag.
        """
        end = len(payload) - MAC_LEN
        if end < 2:
            return None
        try:
            head = decode_header(payload, end)
        except DecodeError:
            return None
        if head.sender != self.sender or not hmac.compare_digest(
                mac(self._key, self._context, payload[:end]), payload[end:]):
            return None
        return head.stamp_us


REJECT_REASONS = ("oversized", "truncated", "malformed", "bad_version", "wrong_topic",
                  "unauthenticated", "clock_skew", "replayed", "duplicates", "out_of_range")


@dataclass
class Counters:
    """What happened to incoming payloads. Every reject reason has its own counter."""

    received: int = 0
    accepted: int = 0
    own: int = 0
    rejected: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REJECT_REASONS, 0))

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    @property
    def dropped(self) -> int:
        return sum(self.rejected.values())

    def as_dict(self) -> dict[str, int]:
        return {"received": self.received, "accepted": self.accepted, "own": self.own, **self.rejected}


class Rejected(Exception):
    """A payload was dropped (already counted)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class Verifier:
    """Checks incoming frames in a safe order and counts every drop.

    size -> header -> kind and sender match the topic -> key -> MAC -> clock skew ->
    replay -> body. Nothing of an unauthenticated frame is parsed beyond its header.
    """

    def __init__(self, keyring: Keyring, context: str, clock: HybridClock,
                 max_payload: int = 70_000, counters: Counters | None = None,
                 window_s: float = 5.0) -> None:
        self.keyring, self._context, self.clock = keyring, context.encode(), clock
        self.max_payload = max_payload
        self.counters = counters or Counters()
        self.window_us = int(window_s * 1e6)
        self._last: dict[tuple[str, Kind], int] = {}
        self._seen: dict[tuple[str, Kind], set[int]] = {}

    def open(self, payload: bytes, sender: str | None, kinds: Iterable[Kind],
             retained: bool = False) -> tuple[Header, Body]:
        """Verify and decode; raises Rejected (counted) for anything to drop."""
        self.counters.received += 1
        try:
            head, body = self._open(bytes(payload), sender, tuple(kinds), retained)
        except DecodeError as exc:
            self.counters.reject(exc.reason)
            raise Rejected(exc.reason) from exc
        except Rejected as exc:
            self.counters.reject(exc.reason)
            raise
        return head, body

    def _open(self, payload: bytes, sender: str | None, kinds: tuple[Kind, ...],
              retained: bool) -> tuple[Header, Body]:
        if len(payload) > self.max_payload:
            raise Rejected("oversized")
        if len(payload) < MAC_LEN + 2:
            raise Rejected("truncated")
        end = len(payload) - MAC_LEN
        head = decode_header(payload, end)
        if head.kind not in kinds or (sender is not None and head.sender != sender):
            raise Rejected("wrong_topic")
        key = self.keyring.key(head.sender)
        if key is None or not hmac.compare_digest(mac(key, self._context, payload[:end]),
                                                  payload[end:]):
            raise Rejected("unauthenticated")
        if not self.clock.acceptable(head.stamp_us):
            raise Rejected("clock_skew")
        slot = (head.sender, head.kind)
        last = self._last.get(slot, -1)
        seen = self._seen.setdefault(slot, set())
        if head.stamp_us <= last - self.window_us or head.stamp_us in seen:
            raise Rejected("duplicates" if retained else "replayed")
        seen.add(head.stamp_us)
        if head.stamp_us > last:
            self._last[slot] = last = head.stamp_us
            seen.difference_update([s for s in seen if s <= last - self.window_us])
        self.clock.update(head.stamp_us)
        return head, decode_body(head.kind, payload, head.size, end)

    def accept(self) -> None:
        """Count a frame that passed every check, range checks included."""
        self.counters.accepted += 1
