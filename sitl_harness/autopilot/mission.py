"""The MAVLink mission protocol as ArduPilot speaks it (mission_type MISSION only).

Upload: MISSION_COUNT -> the vehicle asks MISSION_REQUEST_INT for each seq -> the GCS
answers MISSION_ITEM_INT (or the deprecated MISSION_ITEM, float degrees, after which the
vehicle falls back to asking with MISSION_REQUEST) -> MISSION_ACK.
Download: MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT / MISSION_REQUEST
(the deprecated fallback, answered with MISSION_ITEM) -> items. Item 0 is home, as
ArduPilot keeps it: whatever is uploaded at seq 0 is replaced by the home position on
download. MISSION_CLEAR_ALL and MISSION_SET_CURRENT are handled too; flying the items
in AUTO is the vehicle's job (``current`` is the item being flown).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_harness.autopilot.link import Counters, Peer

MAX_ITEMS = 700
REQUEST_RESEND_S = 1.0  # wall seconds: ask again for an item that did not come
UPLOAD_TIMEOUT_S = 8.0  # wall seconds without progress abort an upload

GLOBAL_FRAMES = {
    mavlink.MAV_FRAME_GLOBAL,
    mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
}
SUPPORTED_FRAMES = GLOBAL_FRAMES | {mavlink.MAV_FRAME_MISSION}
# commands AUTO flies; others are stored and skipped, like unhandled DO_ commands
NAV_COMMANDS = {
    mavlink.MAV_CMD_NAV_WAYPOINT,
    mavlink.MAV_CMD_NAV_TAKEOFF,
    mavlink.MAV_CMD_NAV_LAND,
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    mavlink.MAV_CMD_NAV_LOITER_TIME,
    mavlink.MAV_CMD_NAV_LOITER_UNLIM,
}
MAX_ABS_ALT_M = 20000.0


@dataclass
class MissionItem:
    """One stored item; x, y in degE7 (MISSION_ITEM_INT encoding), z in metres."""

    seq: int
    frame: int
    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    autocontinue: int = 1

    @property
    def lat(self) -> float:
        return self.x * 1e-7

    @property
    def lon(self) -> float:
        return self.y * 1e-7

    @classmethod
    def from_msg(cls, msg: mavlink.MAVLink_message) -> MissionItem:
        if msg.get_type() == "MISSION_ITEM":  # float degrees
            x = (
                int(round(msg.x * 1e7))
                if math.isfinite(msg.x) and abs(msg.x) <= 1000
                else 2**31 - 1
            )
            y = (
                int(round(msg.y * 1e7))
                if math.isfinite(msg.y) and abs(msg.y) <= 1000
                else 2**31 - 1
            )
        else:
            x, y = msg.x, msg.y
        return cls(
            msg.seq,
            msg.frame,
            msg.command,
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            x,
            y,
            msg.z,
            msg.autocontinue,
        )

    def validate(self) -> int:
        """MAV_MISSION_ACCEPTED or the MAV_MISSION_RESULT that rejects this item."""
        if self.frame not in SUPPORTED_FRAMES:
            return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
        if not all(
            math.isfinite(p) or math.isnan(p)
            for p in (self.param1, self.param2, self.param3, self.param4)
        ):
            return mavlink.MAV_MISSION_INVALID_PARAM1
        if self.command in NAV_COMMANDS and self.frame in GLOBAL_FRAMES:
            if abs(self.x) > 900_000_000:
                return mavlink.MAV_MISSION_INVALID_PARAM5_X
            if abs(self.y) > 1_800_000_000:
                return mavlink.MAV_MISSION_INVALID_PARAM6_Y
            if not math.isfinite(self.z) or abs(self.z) > MAX_ABS_ALT_M:
                return mavlink.MAV_MISSION_INVALID_PARAM7
        return mavlink.MAV_MISSION_ACCEPTED


@dataclass
class _Upload:
    peer: Peer
    src: tuple[int, int]
    count: int
    items: list[MissionItem]
    last_request: float
    last_progress: float
    float_items: bool = False  # the GCS answers with the deprecated MISSION_ITEM: ask it in kind


class MissionProtocol:
    """Mission storage plus the upload/download transactions of one vehicle."""

    def __init__(
        self,
        sysid: int,
        send: Callable[[mavlink.MAVLink_message, Peer | None], None],
        home: Callable[[], tuple[float, float, float]],
        counters: Counters,
        on_change: Callable[[], None],
    ) -> None:
        self.sysid = sysid
        self._send = send
        self._home = home
        self._counters = counters
        self._on_change = on_change
        self.items: list[MissionItem] = []  # items[0] is home once something is uploaded
        self.current = 0
        self.generation = 0  # bumped whenever the items or the current item change
        self._upload: _Upload | None = None
        self._mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)

    @property
    def count(self) -> int:
        """Items including home at seq 0 (what MISSION_COUNT reports)."""
        return max(1, len(self.items))

    def handle(self, msg: mavlink.MAVLink_message, peer: Peer) -> bool:
        """Handle a mission-protocol message; False when `msg` is not one."""
        kind = msg.get_type()
        mission_type = getattr(msg, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind in (
            "MISSION_COUNT",
            "MISSION_ITEM_INT",
            "MISSION_ITEM",
            "MISSION_REQUEST_LIST",
            "MISSION_REQUEST_INT",
            "MISSION_REQUEST",
            "MISSION_CLEAR_ALL",
        ):
            if mission_type not in (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_ALL):
                if kind == "MISSION_REQUEST_LIST":  # no fences or rally points here: none stored
                    self._send(self._mav.mission_count_encode(*src, 0, mission_type), peer)
                else:
                    self._ack(src, peer, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)
                return True
        if kind == "MISSION_COUNT":
            self._start_upload(msg, peer, src)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._item(msg, peer, src)
        elif kind == "MISSION_REQUEST_LIST":
            self._send(self._mav.mission_count_encode(*src, self.count, 0), peer)
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._send_item(msg.seq, kind == "MISSION_REQUEST_INT", src, peer)
        elif kind == "MISSION_CLEAR_ALL":
            self._upload = None
            self.items = []
            self.set_current(0)
            self._ack(src, peer, mavlink.MAV_MISSION_ACCEPTED)
            self._on_change()
        elif kind == "MISSION_SET_CURRENT":
            if not self.set_current(msg.seq):
                self._counters.invalid_values += 1
        elif kind == "MISSION_ACK":
            pass  # the end of a download; nothing to do
        else:
            return False
        return True

    def reboot(self) -> None:
        """After a reboot: the stored items stay (ArduPilot keeps them in storage), an
        upload under way is forgotten and the mission starts again from the beginning."""
        self._upload = None
        self.current = 0
        self.generation += 1

    def set_current(self, seq: int) -> bool:
        """Make `seq` the item being flown; announces MISSION_CURRENT. False if out of range."""
        if not 0 <= seq < self.count:
            return False
        self.current = seq
        self.generation += 1
        self._send(self.mission_current(), None)
        return True

    def mission_current(self) -> mavlink.MAVLink_message:
        return self._mav.mission_current_encode(self.current, self.count - 1)

    def _ack(self, src: tuple[int, int], peer: Peer, result: int, mission_type: int = 0) -> None:
        self._send(self._mav.mission_ack_encode(src[0], src[1], result, mission_type), peer)

    def _request(self, up: _Upload) -> None:
        seq = len(up.items)
        encode = (
            self._mav.mission_request_encode
            if up.float_items
            else self._mav.mission_request_int_encode
        )
        self._send(encode(up.src[0], up.src[1], seq, 0), up.peer)
        up.last_request = time.monotonic()

    def _start_upload(self, msg: mavlink.MAVLink_message, peer: Peer, src: tuple[int, int]) -> None:
        if self._upload is not None and self._upload.peer is not peer:
            self._ack(src, peer, mavlink.MAV_MISSION_DENIED)
            return
        if msg.count > MAX_ITEMS:
            self._ack(src, peer, mavlink.MAV_MISSION_NO_SPACE)
            return
        if msg.count == 0:
            self._upload = None
            self.items = []
            self.set_current(0)
            self._ack(src, peer, mavlink.MAV_MISSION_ACCEPTED)
            self._on_change()
            return
        now = time.monotonic()
        self._upload = _Upload(peer, src, msg.count, [], now, now)
        self._request(self._upload)

    def _item(self, msg: mavlink.MAVLink_message, peer: Peer, src: tuple[int, int]) -> None:
        up = self._upload
        if up is None or up.peer is not peer:
            return  # a stray item (e.g. a retry after we finished): ArduPilot ignores it too
        if msg.seq != len(up.items):
            self._request(up)  # out of order: ask again for the one we need
            return
        item = MissionItem.from_msg(msg)
        result = item.validate()
        if result != mavlink.MAV_MISSION_ACCEPTED:
            self._counters.invalid_values += 1
            self._upload = None
            self._ack(src, peer, result)
            return
        up.items.append(item)
        up.float_items = msg.get_type() == "MISSION_ITEM"
        up.last_progress = time.monotonic()
        if len(up.items) < up.count:
            self._request(up)
            return
        self._upload = None
        self.items = up.items
        self.set_current(0)
        self._ack(src, peer, mavlink.MAV_MISSION_ACCEPTED)
        self._on_change()

    def _send_item(self, seq: int, as_int: bool, src: tuple[int, int], peer: Peer) -> None:
        if not 0 <= seq < self.count:
            self._ack(src, peer, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        if seq == 0:
            lat, lon, alt = self._home()
            item = MissionItem(
                0,
                mavlink.MAV_FRAME_GLOBAL,
                mavlink.MAV_CMD_NAV_WAYPOINT,
                x=int(round(lat * 1e7)),
                y=int(round(lon * 1e7)),
                z=alt,
            )
        else:
            item = self.items[seq]
        current = int(seq == self.current)
        encode, x, y = (
            (self._mav.mission_item_int_encode, item.x, item.y)
            if as_int
            else (self._mav.mission_item_encode, item.lat, item.lon)
        )
        out = encode(
            src[0],
            src[1],
            seq,
            item.frame,
            item.command,
            current,
            item.autocontinue,
            item.param1,
            item.param2,
            item.param3,
            item.param4,
            x,
            y,
            item.z,
            0,
        )
        self._send(out, peer)

    def poll(self) -> None:
        """Re-request a missing item; abort an upload that stalled."""
        up = self._upload
        if up is None:
            return
        now = time.monotonic()
        if now - up.last_progress > UPLOAD_TIMEOUT_S:
            self._upload = None
            self._ack(up.src, up.peer, mavlink.MAV_MISSION_OPERATION_CANCELLED)
        elif now - up.last_request > REQUEST_RESEND_S:
            self._request(up)
