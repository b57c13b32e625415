"""MAVLink 2 message signing: the key from configuration, and setting it up on a link.

The key is 32 bytes, written in TOML as 64 hex digits::

    [autopilot]
    signing_key = "8f1e...64 hex digits..."
    accept_unsigned = false    # drop unsigned frames from the vehicle (RADIO_STATUS excepted)

With a key, every frame the link sends is signed (SHA-256 over the key, the frame and a
48-bit timestamp in 10 us units since 2015-01-01, as the MAVLink 2 signing spec says).
Incoming frames with a bad signature are dropped (and counted as bad_signature);
unsigned ones too unless ``accept_unsigned``.
"""

from __future__ import annotations

import hashlib
import string
from collections.abc import Mapping
from typing import Any

KEY_LEN = 32
# Radios inject unsigned RADIO_STATUS frames; ArduPilot accepts those on a signed link too.
_ALWAYS_ACCEPT_UNSIGNED = {109}  # RADIO_STATUS


def parse_key(key: bytes | bytearray | str) -> bytes:
    """A 32-byte key from bytes or 64 hex digits; ValueError with a clear line otherwise."""
    if isinstance(key, (bytes, bytearray)):
        if len(key) != KEY_LEN:
            raise ValueError(f"signing key must be {KEY_LEN} bytes, got {len(key)}")
        return bytes(key)
    if isinstance(key, str):
        text = key.strip().removeprefix("0x")
        if len(text) != 2 * KEY_LEN or any(c not in string.hexdigits for c in text):
            raise ValueError(f"signing key must be {2 * KEY_LEN} hex digits ({KEY_LEN} bytes)")
        return bytes.fromhex(text)
    raise ValueError(f"signing key must be bytes or a hex string, got {type(key).__name__}")


def key_from_passphrase(passphrase: str) -> bytes:
    """SHA-256 of a passphrase, the way MAVProxy's `signing setup` and QGC derive a key."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def key_from_config(config: Mapping[str, Any]) -> bytes | None:
    """The key in an ``[autopilot]`` TOML table (or None when signing is off)."""
    raw = config.get("signing_key")
    if raw in (None, ""):
        return None
    return parse_key(raw)


def setup(conn: Any, key: bytes, *, accept_unsigned: bool = False, link_id: int = 0) -> None:
    """Sign everything ``conn`` (a pymavlink mavfile) sends; check what it receives."""

    def allow_unsigned(_mav: Any, msg_id: int) -> bool:
        return accept_unsigned or msg_id in _ALWAYS_ACCEPT_UNSIGNED

    conn.setup_signing(
        parse_key(key), sign_outgoing=True, allow_unsigned_callback=allow_unsigned, link_id=link_id
    )
