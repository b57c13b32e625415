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
not care about order). Kinds are tracked separately. Stamps more than ``max_skew_s`` ahead
of the receiver's own physical clock are refused (a broken clock would otherwise lock out
a sender's later messages); see clock.py for why that is not the wall clock.

Operator commands are checked harder, once their MAC holds (docs/bus.md, "Commands"):

* a START is refused as ``stale_command`` when it is older than ``max_command_age_s`` on
  the receiver's HLC or past its own ``not_after``; as ``replayed`` when it is not newer
  than the highest start accepted before (kept in a state file across restarts, see
  state.py), when it was stamped before this receiver started, or when the broker hands
  it over as a retained message (the operator never retains commands);
* an ABORT is never refused for its age or for clock skew: it is obeyed whatever the
  clocks say; copies of one (the same stamp) are dropped as ``replayed``.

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
import logging
import os
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from companion.bus.clock import HybridClock, to_us
from companion.bus.codec import (
    Body,
    Command,
    DecodeError,
    Header,
    Kind,
    decode_body,
    decode_header,
    encode,
    valid_id,
)
from companion.errors import ConfigError

log = logging.getLogger("companion.bus")

MAC_LEN = 16
ABORT_MEMORY = 256  # abort stamps remembered (and persisted) to drop copies
CLOCK_SAVE_S = 10.0  # the own clock is written to the state file at least this often while it runs
RESTORE_AHEAD_S = 600.0  # a saved clock further ahead of ours than max_skew_s + this is garbage
OPERATOR = "operator"
_DERIVE = b"swarm-companion/bus/v1/key/"


class Keyring:
    """Per-sender HMAC keys: explicit ones, else derived from a mission secret."""

    def __init__(
        self, keys: Mapping[str, bytes] | None = None, secret: bytes | None = None
    ) -> None:
        self._keys = dict(keys or {})
        self._secret = secret
        for ident, key in self._keys.items():
            if not valid_id(ident) or len(key) < 16:
                raise ConfigError(
                    f"keyring: bad entry for {ident!r} (ids [A-Za-z0-9_-], keys >= 16 bytes)"
                )
        if secret is not None and len(secret) < 16:
            raise ConfigError("keyring: the mission secret must be at least 16 bytes")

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
            raise ConfigError(f"cannot read keyring {path}: {exc}") from exc
        if not keys and secret is None:
            raise ConfigError(f"keyring {path} has neither [keys] nor secret")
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
            raise ConfigError(f"no key for {sender!r} in the keyring")
        if not valid_id(sender):
            raise ConfigError(f"invalid id {sender!r}: use 1-32 of [A-Za-z0-9_-]")
        self.sender, self._key, self._context, self.clock = sender, key, context.encode(), clock

    def seal(self, kind: Kind, body: Body, stamp_us: int | None = None) -> bytes:
        """Frame + tag; stamped now on the sender's clock unless `stamp_us` is given."""
        frame = encode(
            kind, self.sender, self.clock.now_us() if stamp_us is None else stamp_us, body
        )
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
            mac(self._key, self._context, payload[:end]), payload[end:]
        ):
            return None
        return head.stamp_us


REJECT_REASONS = (
    "oversized",
    "truncated",
    "malformed",
    "bad_version",
    "wrong_topic",
    "unauthenticated",
    "clock_skew",
    "replayed",
    "duplicates",
    "out_of_range",
    "stale_command",
    "implausible_visit",
)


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
        return {
            "received": self.received,
            "accepted": self.accepted,
            "own": self.own,
            **self.rejected,
        }


class Rejected(Exception):
    """A payload was dropped (already counted)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class Verifier:
    """Checks incoming frames in a safe order and counts every drop.

    size -> header -> kind and sender match the topic -> key -> MAC -> clock skew ->
    replay -> body. Nothing of an unauthenticated frame is parsed beyond its header.
    Operator commands: MAC -> body -> the command rules of the module docstring.

    ``store`` (state.StateStore or MemoryStore; None: nothing survives a restart) keeps
    the command replay state and the own clock; it is read here and written after every
    accepted command (before the command is handed on) and by `maybe_save`.
    """

    def __init__(
        self,
        keyring: Keyring,
        context: str,
        clock: HybridClock,
        max_payload: int = 70_000,
        counters: Counters | None = None,
        window_s: float = 5.0,
        max_command_age_s: float = 30.0,
        store: object | None = None,
    ) -> None:
        self.keyring, self._context, self.clock = keyring, context.encode(), clock
        self.max_payload = max_payload
        self.counters = counters or Counters()
        self.window_us = int(window_s * 1e6)
        self.max_command_age_us = to_us(max_command_age_s)
        self.store = store
        self._last: dict[tuple[str, Kind], int] = {}
        self._seen: dict[tuple[str, Kind], set[int]] = {}
        self._aborts: dict[int, None] = {}  # recent abort stamps, oldest first
        self.start_us = 0  # highest start stamp accepted (here or before a restart)
        self._restore()
        # Every start stamped before this receiver started is refused: it cannot be told
        # from a replay (whatever the state file says, or when there is none).
        self.start_floor_us = max(self.start_us, self.clock.peek_us())
        self._saved_clock_us = self.clock.last_us

    # ---- persistence --------------------------------------------------------------------
    def _restore(self) -> None:
        doc = self.store.load() if self.store is not None else None  # type: ignore[attr-defined]
        if doc is None:
            return
        try:
            clock_us = int(doc.get("clock_us", 0))
            start_us = int(doc.get("start_us", 0))
            aborts = [int(x) for x in doc.get("aborts_us", [])][-ABORT_MEMORY:]
        except (TypeError, ValueError, AttributeError):
            log.warning(
                "bus state file has bad values: ignored",
                extra={"path": str(getattr(self.store, "path", ""))},
            )
            return
        # Ahead of our clock: legitimate when the wall clock stepped back before the restart
        # (we continue from the saved clock, or our peers would take our frames for
        # replays); beyond RESTORE_AHEAD_S it is taken for garbage.
        limit = self.clock.ahead_limit_us() + to_us(RESTORE_AHEAD_S)
        if clock_us > limit or start_us > limit:
            log.warning(
                "bus state file is far ahead of this clock: ignored (refusing every start stamped before now)",
                extra={"path": str(getattr(self.store, "path", ""))},
            )
            return
        if clock_us > 0:
            self.clock.advance_to(
                clock_us
            )  # never issue a stamp below the ones sent before the restart
        self.start_us = max(0, start_us)
        self._aborts = dict.fromkeys(aborts)

    def persistent(self) -> dict[str, object]:
        """What the state file holds."""
        return {
            "clock_us": self.clock.last_us,
            "start_us": self.start_us,
            "aborts_us": list(self._aborts),
        }

    def save(self) -> bool:
        """Write the state file now (True: written, or nothing to write to)."""
        if self.store is None:
            return True
        self._saved_clock_us = self.clock.last_us
        return bool(self.store.save(self.persistent()))  # type: ignore[attr-defined]

    def maybe_save(self, every_s: float = CLOCK_SAVE_S) -> None:
        """Write the state file if the clock ran `every_s` past its last save."""
        if self.store is not None and self.clock.last_us - self._saved_clock_us >= to_us(every_s):
            self.save()

    # ---- checks -------------------------------------------------------------------------
    def open(
        self, payload: bytes, sender: str | None, kinds: Iterable[Kind], retained: bool = False
    ) -> tuple[Header, Body]:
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

    def _open(
        self, payload: bytes, sender: str | None, kinds: tuple[Kind, ...], retained: bool
    ) -> tuple[Header, Body]:
        if len(payload) > self.max_payload:
            raise Rejected("oversized")
        if len(payload) < MAC_LEN + 2:
            raise Rejected("truncated")
        end = len(payload) - MAC_LEN
        head = decode_header(payload, end)
        if head.kind not in kinds or (sender is not None and head.sender != sender):
            raise Rejected("wrong_topic")
        key = self.keyring.key(head.sender)
        if key is None or not hmac.compare_digest(
            mac(key, self._context, payload[:end]), payload[end:]
        ):
            raise Rejected("unauthenticated")
        if head.kind == Kind.COMMAND:
            body = decode_body(head.kind, payload, head.size, end)  # authentic: safe to parse
            assert isinstance(body, Command)
            self._check_command(head, body, retained)
            return head, body
        if not self.clock.acceptable(head.stamp_us):
            raise Rejected("clock_skew")
        self._check_replay((head.sender, head.kind), head.stamp_us, retained)
        self.clock.update(head.stamp_us)
        return head, decode_body(head.kind, payload, head.size, end)

    def _check_replay(self, slot: tuple[str, Kind], stamp: int, retained: bool) -> None:
        last = self._last.get(slot, -1)
        seen = self._seen.setdefault(slot, set())
        if stamp <= last - self.window_us or stamp in seen:
            raise Rejected("duplicates" if retained else "replayed")
        seen.add(stamp)
        if stamp > last:
            self._last[slot] = last = stamp
            seen.difference_update([s for s in seen if s <= last - self.window_us])

    def _check_command(self, head: Header, cmd: Command, retained: bool) -> None:
        stamp = head.stamp_us
        if cmd.action == "abort":
            # obeyed whatever the clocks say: no skew, age or window check, only copies dropped
            if stamp in self._aborts:
                raise Rejected("duplicates" if retained else "replayed")
            self._aborts[stamp] = None
            while len(self._aborts) > ABORT_MEMORY:
                del self._aborts[next(iter(self._aborts))]
            self.clock.update(stamp)  # ignored if far ahead
            self.save()
            return
        if retained:  # the operator never retains commands: this is the broker replaying one
            raise Rejected("replayed")
        if not self.clock.acceptable(stamp):
            raise Rejected("clock_skew")
        now = self.clock.peek_us()
        if now - stamp > self.max_command_age_us or (cmd.not_after_us and now > cmd.not_after_us):
            raise Rejected("stale_command")
        if stamp <= self.start_floor_us:
            raise Rejected("replayed")
        self._check_replay((head.sender, Kind.COMMAND), stamp, retained)
        self.start_us = max(self.start_us, stamp)
        self.clock.update(stamp)
        self.save()  # before the start is acted on: a crash after it must not let it be replayed

    def accept(self) -> None:
        """Count a frame that passed every check, range checks included."""
        self.counters.accepted += 1
