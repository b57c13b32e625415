"""Versioned binary codec of the peer bus: an explicit schema, no pickle, every read checked.

A frame is ``header | body | mac``; this module encodes and decodes header and body, the
MAC is security.py's business. All integers little-endian.

Header (version 2)::

    u8 version (=2) | u8 kind | u8 n | n bytes sender id ([A-Za-z0-9_-]{1,32}) | u64 stamp (us, HLC)

Bodies, by kind (a cell is u16 row, u16 col; 0xFFFF, 0xFFFF means "none")::

    STATE    cell, target cell                                   own position, each tick
    EVENTS   u16 n, n x point, u16 m, m x visit                  deltas: new local entries
    REPAIR   same as EVENTS                                      answer to a digest
    SNAPSHOT u16 a, a x agent, then as EVENTS                    the whole map (naive scheme)
    DIGEST   u8 k, u8 flags, u16 n, n x (u16 block, u16 found, u16 visited, u32 hash)
    BIRTH    (empty)                                             retained presence: online
    WILL     (empty)                                             last will: offline
    COMMAND  str target ("" = all), u8 action, u8 abort action, u64 not after (us, HLC; 0 = none),
             u64 start at (us, HLC; 0 = at once), u32 n, n bytes mission TOML
    TRACK    u16 n, n x cell                                     cells the sender stood on when it
                                                                 marked its visits (retained)
    STATUS   str state, str mode, cell, f32 battery %, f32 link age s, u16 found, u16 visited,
             target cell, i32 lat * 1e7, i32 lon * 1e7 (INT32_MIN: unknown), f32 alt_rel m,
             f32 heading deg (NaN: unknown)

    point = cell, u16 confidence * 65535, u64 stamp, str finder
    visit = cell, u64 stamp, str by
    agent = str id, cell, target cell, u64 stamp
    str   = u8 n, n bytes UTF-8

Decoding raises DecodeError whose ``reason`` names the counter it belongs to
(``truncated``, ``malformed``, ``bad_version``).
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass, field
from enum import IntEnum

from companion.bus.clock import to_s, to_us
from companion.bus.shared_map import CONF_SCALE, AgentState, Cell, PointInfo, VisitInfo
from companion.mission import AbortAction
from geo.limits import BUS_ID_PATTERN, MAX_MISSION_BYTES  # shared with mission files: one rule

VERSION = 2  # 2: COMMAND carries not_after, TRACK added
NONE16 = 0xFFFF
MAX_TRACK = 8192  # cells per TRACK frame (32 KiB)
_ID_RE = re.compile(BUS_ID_PATTERN)  # geo.limits: mission files check drone ids with the same rule


class Kind(IntEnum):
    """Message kinds (the second byte of every frame)."""

    STATE = 1
    EVENTS = 2
    DIGEST = 3
    REPAIR = 4
    SNAPSHOT = 5
    BIRTH = 6
    WILL = 7
    COMMAND = 8
    STATUS = 9
    TRACK = 10


class DecodeError(ValueError):
    """A payload that must be dropped; `reason` is the name of the counter to bump."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def valid_id(name: str) -> bool:
    """True for ids usable as a drone id (and as an MQTT topic level)."""
    return isinstance(name, str) and _ID_RE.fullmatch(name) is not None


# ---- message bodies ------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class State:
    """A drone's own cell and claimed target."""

    cell: Cell
    target: Cell | None = None


@dataclass(frozen=True, slots=True)
class Records:
    """Found and visited entries (EVENTS and REPAIR bodies)."""

    found: list[tuple[Cell, PointInfo]] = field(default_factory=list)
    visited: list[tuple[Cell, VisitInfo]] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class Snapshot:
    """The whole map: agents plus records (the naive scheme)."""

    agents: list[tuple[str, AgentState]] = field(default_factory=list)
    records: Records = field(default_factory=Records)


@dataclass(frozen=True, slots=True)
class Digest:
    """k x k block summary: block -> (found, visited, hash). request: please answer with yours."""

    k: int
    blocks: dict[int, tuple[int, int, int]]
    request: bool = False


@dataclass(frozen=True, slots=True)
class Empty:
    """BIRTH and WILL carry no body."""


ABORT_ACTIONS = tuple(AbortAction)


@dataclass(frozen=True, slots=True)
class Command:
    """Operator command: action "start" (with the mission TOML) or "abort" (rtl/land/hold).

    ``not_after_us``: the HLC stamp after which a start must not be obeyed (0: only the
    receiver's own ``max_command_age_s`` bounds it). Aborts ignore it: they never expire.
    ``start_at_us``: the HLC stamp at which the swarm enters coverage together (a start
    only; 0: each drone as soon as it is ready).
    """

    action: str
    mission: str = ""
    abort_action: str = ""
    target: str = ""  # "" = every drone
    not_after_us: int = 0
    start_at_us: int = 0


@dataclass(frozen=True, slots=True)
class Track:
    """Cells the sender reported standing on when it marked its own visits (the evidence
    peers need before they count those visits; see SharedMap.offer_visit)."""

    cells: tuple[Cell, ...] = ()


@dataclass(frozen=True, slots=True)
class Status:
    """A drone's status report for the operator."""

    state: str
    mode: str = ""
    cell: Cell | None = None
    battery_pct: float = math.nan
    link_age_s: float = math.nan
    found: int = 0
    visited: int = 0
    target: Cell | None = None  # the cell the drone is flying to (its committed target)
    lat: float = math.nan  # degrees, WGS84; NaN while unknown
    lon: float = math.nan
    alt_rel: float = math.nan  # metres above home
    heading_deg: float = math.nan  # clockwise from north, [0, 360)


Body = State | Records | Snapshot | Digest | Empty | Command | Status | Track


@dataclass(frozen=True, slots=True)
class Header:
    """What every frame starts with."""

    version: int
    kind: Kind
    sender: str
    stamp_us: int
    size: int  # bytes of the header


# ---- writer ------------------------------------------------------------------------------
def _cell(c: Cell | None) -> bytes:
    if c is None:
        return struct.pack("<HH", NONE16, NONE16)
    r, k = int(c[0]), int(c[1])
    if not (0 <= r < NONE16 and 0 <= k < NONE16):
        raise ValueError(f"cell {c} out of codec range")
    return struct.pack("<HH", r, k)


_NO_DEG7 = -(2**31)  # INT32_MIN: an unknown latitude / longitude


def _deg7(deg: float, limit: float) -> int:
    """Degrees as int32 1e-7 degrees (MAVLink's convention); NaN -> INT32_MIN."""
    if not math.isfinite(deg):
        return _NO_DEG7
    if abs(deg) > limit:
        raise ValueError(f"{deg} degrees is out of range")
    return round(deg * 1e7)


def _from_deg7(v: int) -> float:
    return math.nan if v == _NO_DEG7 else v / 1e7


def _str(s: str) -> bytes:
    b = s.encode()
    if len(b) > 255:
        raise ValueError("string longer than 255 bytes")
    return bytes([len(b)]) + b


def _records(rec: Records) -> bytes:
    if len(rec.found) > 0xFFFF or len(rec.visited) > 0xFFFF:
        raise ValueError("too many records for one frame")
    out = [struct.pack("<H", len(rec.found))]
    for c, p in rec.found:
        out += [
            _cell(c),
            struct.pack("<HQ", round(p.confidence * CONF_SCALE), to_us(p.stamp)),
            _str(p.finder),
        ]
    out.append(struct.pack("<H", len(rec.visited)))
    for c, v in rec.visited:
        out += [_cell(c), struct.pack("<Q", to_us(v.stamp)), _str(v.by)]
    return b"".join(out)


_ACTIONS = {"start": 1, "abort": 2}
_ABORTS = {"": 0, AbortAction.RTL: 1, AbortAction.LAND: 2, AbortAction.HOLD: 3}


def encode_body(body: Body) -> tuple[Kind | None, bytes]:
    """Bytes of a body; the kind is implied except for Records/Empty (None: caller says)."""
    match body:
        case State(cell, target):
            if cell is None:
                raise ValueError("state needs a cell")
            return Kind.STATE, _cell(cell) + _cell(target)
        case Records():
            return None, _records(body)
        case Snapshot(agents, records):
            out = [struct.pack("<H", len(agents))]
            for d, s in agents:
                out += [_str(d), _cell(s.cell), _cell(s.target), struct.pack("<Q", to_us(s.stamp))]
            return Kind.SNAPSHOT, b"".join(out) + _records(records)
        case Digest(k, blocks, request):
            out = [struct.pack("<BBH", k, 1 if request else 0, len(blocks))]
            out += [struct.pack("<HHHI", b, f, v, h) for b, (f, v, h) in sorted(blocks.items())]
            return Kind.DIGEST, b"".join(out)
        case Empty():
            return None, b""
        case Command(action, mission, abort_action, target, not_after_us, start_at_us):
            text = mission.encode()
            if len(text) > MAX_MISSION_BYTES:
                raise ValueError(
                    f"mission text is {len(text)} bytes, the limit is {MAX_MISSION_BYTES}"
                )
            return Kind.COMMAND, (
                _str(target)
                + struct.pack(
                    "<BBQQI",
                    _ACTIONS[action],
                    _ABORTS[abort_action],
                    not_after_us,
                    start_at_us,
                    len(text),
                )
                + text
            )
        case Track(cells):
            if len(cells) > MAX_TRACK:
                raise ValueError(f"a track frame holds at most {MAX_TRACK} cells")
            return Kind.TRACK, struct.pack("<H", len(cells)) + b"".join(_cell(c) for c in cells)
        case Status():
            return Kind.STATUS, (
                _str(body.state)
                + _str(body.mode)
                + _cell(body.cell)
                + struct.pack(
                    "<ffHH",
                    body.battery_pct,
                    body.link_age_s,
                    min(body.found, 0xFFFF),
                    min(body.visited, 0xFFFF),
                )
                + _cell(body.target)
                + struct.pack(
                    "<iiff",
                    _deg7(body.lat, 90.0),
                    _deg7(body.lon, 180.0),
                    body.alt_rel,
                    body.heading_deg,
                )
            )
    raise TypeError(f"cannot encode {type(body).__name__}")


def encode(kind: Kind, sender: str, stamp_us: int, body: Body) -> bytes:
    """A whole frame without its MAC."""
    if not valid_id(sender):
        raise ValueError(f"invalid sender id {sender!r}")
    implied, data = encode_body(body)
    if implied is not None and implied != kind:
        raise ValueError(f"{type(body).__name__} body cannot be sent as {kind.name}")
    return struct.pack("<BB", VERSION, kind) + _str(sender) + struct.pack("<Q", stamp_us) + data


# ---- reader ------------------------------------------------------------------------------
class _Reader:
    def __init__(self, buf: bytes, pos: int, end: int) -> None:
        self.buf, self.pos, self.end = buf, pos, end

    def take(self, n: int) -> bytes:
        if self.pos + n > self.end:
            raise DecodeError(
                "truncated", f"need {n} bytes at {self.pos}, frame ends at {self.end}"
            )
        b = self.buf[self.pos : self.pos + n]
        self.pos += n
        return b

    def unpack(self, fmt: str) -> tuple:
        return struct.unpack(fmt, self.take(struct.calcsize(fmt)))

    def u8(self) -> int:
        return self.take(1)[0]

    def str(self) -> str:
        try:
            return self.take(self.u8()).decode()
        except UnicodeDecodeError as exc:
            raise DecodeError("malformed", "bad UTF-8") from exc

    def ident(self) -> str:
        s = self.str()
        if not valid_id(s):
            raise DecodeError("malformed", f"bad id {s!r}")
        return s

    def cell(self, optional: bool = False) -> Cell | None:
        r, c = self.unpack("<HH")
        if r == NONE16 and c == NONE16:
            if optional:
                return None
            raise DecodeError("malformed", "missing cell")
        if r == NONE16 or c == NONE16:
            raise DecodeError("malformed", "half-empty cell")
        return (r, c)

    def records(self) -> Records:
        found = []
        for _ in range(self.unpack("<H")[0]):
            cell = self.cell()
            conf, stamp = self.unpack("<HQ")
            found.append((cell, PointInfo(conf / CONF_SCALE, self.ident(), to_s(stamp))))
        visited = []
        for _ in range(self.unpack("<H")[0]):
            cell = self.cell()
            (stamp,) = self.unpack("<Q")
            visited.append((cell, VisitInfo(self.ident(), to_s(stamp))))
        return Records(found, visited)


def decode_header(frame: bytes, end: int | None = None) -> Header:
    """Parse the header of a frame (`end`: where the body ends, i.e. before the MAC)."""
    end = len(frame) if end is None else end
    rd = _Reader(frame, 0, end)
    version, kind = rd.unpack("<BB")
    if version != VERSION:
        raise DecodeError("bad_version", f"version {version}")
    try:
        k = Kind(kind)
    except ValueError as exc:
        raise DecodeError("malformed", f"unknown kind {kind}") from exc
    sender = rd.ident()
    (stamp,) = rd.unpack("<Q")
    return Header(version, k, sender, stamp, rd.pos)


_INV_ACTIONS = {v: k for k, v in _ACTIONS.items()}
_INV_ABORTS = {v: k for k, v in _ABORTS.items()}


def decode_body(kind: Kind, frame: bytes, start: int, end: int | None = None) -> Body:
    """Parse the body of `kind` in frame[start:end]; trailing bytes are malformed."""
    rd = _Reader(frame, start, len(frame) if end is None else end)
    body: Body
    match kind:
        case Kind.STATE:
            body = State(rd.cell(), rd.cell(optional=True))
        case Kind.EVENTS | Kind.REPAIR:
            body = rd.records()
        case Kind.SNAPSHOT:
            agents = []
            for _ in range(rd.unpack("<H")[0]):
                d = rd.ident()
                cell, target = rd.cell(), rd.cell(optional=True)
                agents.append((d, AgentState(cell, target, to_s(rd.unpack("<Q")[0]))))
            body = Snapshot(agents, rd.records())
        case Kind.DIGEST:
            k, flags, n = rd.unpack("<BBH")
            if k < 1 or flags > 1:
                raise DecodeError("malformed", "bad digest header")
            blocks = {}
            for _ in range(n):
                b, f, v, h = rd.unpack("<HHHI")
                if b in blocks:
                    raise DecodeError("malformed", "duplicate block")
                blocks[b] = (f, v, h)
            body = Digest(k, blocks, bool(flags))
        case Kind.BIRTH | Kind.WILL:
            body = Empty()
        case Kind.COMMAND:
            target = rd.str()
            if target and not valid_id(target):
                raise DecodeError("malformed", "bad command target")
            action, abort, not_after, start_at, n = rd.unpack("<BBQQI")
            if action not in _INV_ACTIONS or abort not in _INV_ABORTS or n > MAX_MISSION_BYTES:
                raise DecodeError("malformed", "bad command")
            if (action == 2) != (abort != 0):
                raise DecodeError("malformed", "abort action must go with abort")
            try:
                text = rd.take(n).decode()
            except UnicodeDecodeError as exc:
                raise DecodeError("malformed", "mission is not UTF-8") from exc
            body = Command(
                _INV_ACTIONS[action], text, _INV_ABORTS[abort], target, not_after, start_at
            )
        case Kind.TRACK:
            (n,) = rd.unpack("<H")
            if n > MAX_TRACK:
                raise DecodeError("malformed", "track too long")
            body = Track(tuple(rd.cell() for _ in range(n)))
        case Kind.STATUS:
            state, mode, cell = rd.str(), rd.str(), rd.cell(optional=True)
            battery, age, found, visited = rd.unpack("<ffHH")
            target = rd.cell(optional=True)
            lat7, lon7, alt, heading = rd.unpack("<iiff")
            lat, lon = _from_deg7(lat7), _from_deg7(lon7)
            if not (math.isnan(lat) or abs(lat) <= 90.0) or not (
                math.isnan(lon) or abs(lon) <= 180.0
            ):
                raise DecodeError("malformed", "position out of range")
            body = Status(
                state, mode, cell, battery, age, found, visited, target, lat, lon, alt, heading
            )
    if rd.pos != rd.end:
        raise DecodeError("malformed", f"{rd.end - rd.pos} trailing bytes")
    return body


def cells_of(body: Body) -> list[Cell]:
    """Every cell a body mentions (for the receiver's range check)."""
    match body:
        case State(cell, target):
            return [cell] + ([target] if target is not None else [])
        case Records(found, visited):
            return [c for c, _ in found] + [c for c, _ in visited]
        case Snapshot(agents, records):
            return (
                [s.cell for _, s in agents]
                + [s.target for _, s in agents if s.target]
                + cells_of(records)
            )
        case Status(cell=cell, target=target):
            return [c for c in (cell, target) if c is not None]
        case Track(cells):
            return list(cells)
    return []
