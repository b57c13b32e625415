"""The MAVLink link to one vehicle: pymavlink I/O off the event loop.

A dedicated reader thread waits on the link's file descriptor (select) and parses what
arrives; it classifies every frame and hands the good ones to the event loop in batches
(call_soon_threadsafe). Nothing on the event loop blocks on the socket. Sends happen on
the loop under the same lock as parsing, because pymavlink's signing state (the
timestamp) is shared by both directions.

Hostile or foreign input is counted and dropped, never raised:
  bad_data       CRC errors, truncated or garbage frames (pymavlink BAD_DATA)
  bad_signature  frames whose MAVLink 2 signature does not verify (or unsigned ones on a
                 signed link)
  parse_errors   anything else pymavlink choked on
  foreign        valid frames from another system or component than the vehicle's autopilot

The vehicle is the first system whose autopilot component (id 1 unless told otherwise)
sends a HEARTBEAT with a real autopilot type, unless ``target_system`` is given.
The link sends its own HEARTBEAT at 1 Hz as MAV_TYPE_ONBOARD_CONTROLLER from
MAV_COMP_ID_ONBOARD_COMPUTER (191), and declares the link lost when the vehicle's last
heartbeat is older than ``heartbeat_timeout`` (and recovered on the next one).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import select
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.autopilot.base import LinkLost, LinkStats, NotConnected

log = logging.getLogger("companion.autopilot.link")

MAV_COMP_ID_ONBOARD_COMPUTER = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
MAV_TYPE_GCS = mavlink.MAV_TYPE_GCS
MAV_TYPE_ONBOARD_CONTROLLER = mavlink.MAV_TYPE_ONBOARD_CONTROLLER
MAV_AUTOPILOT_INVALID = mavlink.MAV_AUTOPILOT_INVALID
MAV_STATE_ACTIVE = mavlink.MAV_STATE_ACTIVE
_NOT_VEHICLES = {
    MAV_TYPE_GCS,
    MAV_TYPE_ONBOARD_CONTROLLER,
    26,
    27,
    30,
    31,
}  # GCS, gimbal, ADSB, camera...

Handler = Callable[[Any, float], None]
READ_SIZE = 65536
TCP_RECONNECT_S = 1.0


class MavlinkLink:
    """Reader thread, locked sends, message dispatch and link-loss watch for one mavfile."""

    def __init__(
        self,
        conn: Any,
        *,
        target_system: int | None = None,
        target_component: int = 1,
        source_system: int | None = None,
        source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER,
        heartbeat_timeout: float = 3.0,
        heartbeat_period: float = 1.0,
    ):
        self.conn = conn
        self.target_system = target_system
        self.target_component = target_component
        self.source_component = source_component
        self._fixed_source = source_system
        self.heartbeat_timeout = heartbeat_timeout
        self.heartbeat_period = heartbeat_period
        self.stats = LinkStats()
        self.last_heartbeat = 0.0  # time.monotonic() of the vehicle's last HEARTBEAT
        self.link_ok = False
        self.closed = False
        self.on_state: Callable[[bool], None] | None = None  # called with link_ok on loss/recovery
        self._handlers: list[Handler] = []
        self._waiters: list[tuple[Callable[[Any], bool], asyncio.Queue]] = []
        self._lock = threading.Lock()
        self._tlog: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._tasks: list[asyncio.Task] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._heard = asyncio.Event()
        self._set_source(source_system or target_system or 1)
        from pymavlink import mavutil

        self._kind = (
            "udp"
            if isinstance(conn, mavutil.mavudp)
            else "tcp"
            if isinstance(conn, mavutil.mavtcp)
            else "tcpin"
            if isinstance(conn, mavutil.mavtcpin)
            else "serial"
        )
        self._eof = False
        self._header_len = sys.modules[type(conn.mav).__module__].HEADER_LEN_V1 + 2

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        """Start the reader thread, the 1 Hz heartbeat and the link watch."""
        self._loop = asyncio.get_running_loop()
        self._thread = threading.Thread(target=self._reader, name="mavlink-reader", daemon=True)
        self._thread.start()
        self._tasks = [
            asyncio.create_task(self._heartbeat_loop(), name="mavlink-heartbeat"),
            asyncio.create_task(self._watch_loop(), name="mavlink-watch"),
        ]

    async def wait_vehicle(self, timeout: float) -> None:
        """Wait for the first HEARTBEAT of the vehicle; NotConnected after ``timeout``."""
        try:
            await asyncio.wait_for(self._heard.wait(), timeout)
        except TimeoutError:
            raise NotConnected(f"no heartbeat from a vehicle within {timeout:g} s") from None

    async def close(self) -> None:
        """Stop everything and close the mavfile (idempotent)."""
        if self.closed:
            return
        self.closed = True
        self.link_ok = False
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._stop.set()
        if self._thread is not None:
            await asyncio.get_running_loop().run_in_executor(None, self._thread.join, 2.0)
        self._fail_waiters(NotConnected("link closed"))
        with self._lock, contextlib.suppress(Exception):
            self._close_tlog()
            self.conn.close()

    # ---------------------------------------------------------------- properties

    @property
    def heartbeat_age(self) -> float:
        """Seconds since the vehicle's last HEARTBEAT (inf before the first)."""
        return time.monotonic() - self.last_heartbeat if self.last_heartbeat else float("inf")

    @property
    def source_system(self) -> int:
        return self.conn.mav.srcSystem

    def check_usable(self) -> None:
        """Raise NotConnected or LinkLost unless commands can be sent now."""
        if self.closed:
            raise NotConnected("link closed")
        if self.target_system is None:
            raise NotConnected("no vehicle heard yet")
        if not self.link_ok:
            raise LinkLost(
                f"no heartbeat from system {self.target_system} for {self.heartbeat_age:.1f} s"
            )

    # ------------------------------------------------------------------- sending

    def send(self, name: str, *args: Any) -> None:
        """Send one message: ``send("command_long", ...)`` calls ``mav.command_long_send``."""
        if self.closed:
            raise NotConnected("link closed")
        with self._lock:
            msg = getattr(self.conn.mav, f"{name}_encode")(*args)
            if self.conn_down:
                return  # TCP reconnecting / no client yet: nothing to send on
            self.conn.mav.send(msg)
            if self._tlog is not None:
                self._write_tlog(msg.get_msgbuf())
        self.stats.sent += 1

    @property
    def conn_down(self) -> bool:
        """True while a TCP link has no open socket (reconnecting, or no client yet)."""
        return self._kind in ("tcp", "tcpin") and self.conn.port is None

    def start_tlog(self, path: str) -> None:
        """Record both directions (what we send, what the vehicle sends us) to a .tlog:
        8-byte big-endian microseconds since the epoch, then the raw frame (MAVProxy's format,
        readable by pymavlink, MAVExplorer, QGroundControl)."""
        with self._lock:
            self._close_tlog()
            self._tlog = open(path, "ab")  # noqa: SIM115 - closed in stop_tlog / close

    def stop_tlog(self) -> None:
        """Stop recording (idempotent)."""
        with self._lock:
            self._close_tlog()

    def _close_tlog(self) -> None:
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None

    def _write_tlog(self, frame: bytes) -> None:
        try:
            self._tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(frame))
        except (OSError, ValueError) as exc:
            log.warning("tlog write failed; tlog stopped", extra={"error": repr(exc)})
            self._tlog = None

    def _set_source(self, sysid: int) -> None:
        self.conn.mav.srcSystem = sysid
        self.conn.mav.srcComponent = self.source_component

    # ------------------------------------------------------------------ receiving

    def add_handler(self, handler: Handler) -> None:
        """Call ``handler(msg, monotonic_stamp)`` on the loop for every message of the vehicle."""
        self._handlers.append(handler)

    @contextlib.contextmanager
    def subscribe(self, predicate: Callable[[Any], bool]) -> Iterator[asyncio.Queue]:
        """A queue receiving every vehicle message matching ``predicate`` while in the block.

        Subscribe *before* sending a request, so a fast answer cannot be missed. When the
        link is lost or closed meanwhile, the exception (LinkLost, NotConnected) is put in
        the queue: use ``await link.next(queue, timeout)``, which raises it.
        """
        queue: asyncio.Queue = asyncio.Queue()
        entry = (predicate, queue)
        self._waiters.append(entry)
        try:
            yield queue
        finally:
            with contextlib.suppress(ValueError):
                self._waiters.remove(entry)

    @staticmethod
    async def next(queue: asyncio.Queue, timeout: float) -> Any:
        """The next message of a subscription; TimeoutError after ``timeout`` seconds."""
        item = await asyncio.wait_for(queue.get(), max(0.0, timeout))
        if isinstance(item, Exception):
            raise item
        return item

    def _reader(self) -> None:
        """Reader thread: wait for bytes, parse them, pass good messages to the loop."""
        while not self._stop.is_set():
            if self._eof:
                self._stop.wait(TCP_RECONNECT_S)
                self._reconnect()
                continue
            fd = getattr(self.conn, "fd", None)
            try:
                if fd is None:
                    time.sleep(0.01)
                else:
                    ready, _, _ = select.select([fd], [], [], 0.1)
                    if not ready:
                        continue
                batch = self._drain()
            except (OSError, ValueError) as exc:  # socket closed under us, or a dead fd
                if self._stop.is_set():
                    return
                log.debug("link read error", extra={"error": repr(exc)})
                time.sleep(0.05)
                continue
            except Exception:  # the reader must outlive any bug or hostile input
                self.stats.parse_errors += 1
                log.exception("link reader error")
                time.sleep(0.05)
                continue
            if batch and self._loop is not None and not self._stop.is_set():
                try:
                    self._loop.call_soon_threadsafe(self._dispatch, batch)
                except RuntimeError:  # loop closed
                    return

    def _read(self) -> bytes | None:
        """What is waiting on the link (b"" for nothing yet); None at end of stream.

        pymavlink's own TCP recv prints to stdout and spins at EOF without autoreconnect,
        so TCP sockets are read here directly."""
        c = self.conn
        if self._kind not in ("tcp", "tcpin"):
            data = c.recv(READ_SIZE)  # pymavlink returns "" (a str) when there is nothing
            return bytes(data) if data else b""
        if c.port is None:  # tcpin with no client yet: mavtcpin.recv accepts one
            c.recv(0)
            return b""
        try:
            data = c.port.recv(READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            data = b""
        return data or None

    def _drain(self) -> list[tuple[Any, float]]:
        """Parse what is waiting. UDP datagrams are parsed each on its own: a MAVLink frame
        never spans datagrams, so bytes left at the end of one are garbage, not the start of
        the next frame (a stream parser would let a junk datagram swallow the good one after
        it). Streams (TCP, serial) keep partial frames for the next read."""
        batch: list[tuple[Any, float]] = []
        mav = self.conn.mav
        for _ in range(256):  # bounded: a flood cannot starve the hand-over to the loop
            with self._lock:
                data = self._read()
                if data is None:
                    self._lost_stream()
                    break
                if not data:
                    break
                try:
                    msgs = mav.parse_buffer(data) or []
                except Exception as exc:  # noqa: BLE001 - hostile bytes must never kill the reader
                    self.stats.parse_errors += 1
                    log.debug("parse error", extra={"error": repr(exc)})
                    msgs = []
                    self._reset_parser()
                if self._kind == "udp" and mav.buf_len() > 0:
                    self.stats.bad_data += 1
                    self._reset_parser()
                stamp = time.monotonic()
                for m in msgs:
                    if self._accept(m):
                        batch.append((m, stamp))
                        if self._tlog is not None:
                            self._write_tlog(m.get_msgbuf())
        return batch

    def _lost_stream(self) -> None:
        """End of a TCP stream (lock held): tcpin listens again, tcp reconnects later."""
        c = self.conn
        with contextlib.suppress(OSError):
            c.port.close()
        c.port = None
        self._reset_parser()
        if self._kind == "tcpin":
            c.fd = c.listen.fileno()
            log.warning("tcp client gone; listening again")
        else:
            self._eof = True
            log.warning("tcp connection closed by the vehicle; reconnecting")

    def _reconnect(self) -> None:
        c = self.conn
        with self._lock:
            try:
                c.do_connect()
            except OSError as exc:
                log.debug("tcp reconnect failed", extra={"error": repr(exc)})
                return
            c.fd = c.port.fileno()
            self._eof = False
        log.info("tcp reconnected")

    def _reset_parser(self) -> None:
        mav = self.conn.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = self._header_len
        mav.have_prefix_error = False

    def _accept(self, msg: Any) -> bool:
        """Classify one parsed frame (reader thread); True when it is the vehicle's."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "signature" in reason.lower():
                self.stats.bad_signature += 1
            else:
                self.stats.bad_data += 1
            return False
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if (
            self.target_system is None
            and mtype == "HEARTBEAT"
            and comp == self.target_component
            and msg.autopilot != MAV_AUTOPILOT_INVALID
            and msg.type not in _NOT_VEHICLES
        ):
            self.target_system = src
            if self._fixed_source is None:
                with contextlib.suppress(Exception):
                    self._set_source(src)
            log.info(
                "vehicle found",
                extra={"sysid": src, "autopilot": msg.autopilot, "mav_type": msg.type},
            )
        if src != self.target_system or comp != self.target_component:
            self.stats.foreign += 1
            return False
        self.stats.received += 1
        self.stats.by_type[mtype] = self.stats.by_type.get(mtype, 0) + 1
        return True

    def addressed_to_us(self, msg: Any) -> bool:
        """True unless the message names another target system/component."""
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.source_system) and tc in (0, self.source_component)

    def _dispatch(self, batch: list[tuple[Any, float]]) -> None:
        """On the loop: heartbeat bookkeeping, handlers, waiters."""
        for msg, stamp in batch:
            if msg.get_type() == "HEARTBEAT":
                self.last_heartbeat = stamp
                if not self._heard.is_set():
                    self._heard.set()
                    self.link_ok = True
                elif not self.link_ok and not self.closed:
                    self.link_ok = True
                    log.info("link recovered", extra={"sysid": self.target_system})
                    if self.on_state is not None:
                        self.on_state(True)
            for handler in self._handlers:
                try:
                    handler(msg, stamp)
                except Exception:  # a handler bug must not stop the others
                    log.exception("message handler failed", extra={"msg_type": msg.get_type()})
            for predicate, queue in list(self._waiters):
                try:
                    hit = predicate(msg)
                except Exception:  # noqa: BLE001 - a malformed field must not break dispatch
                    hit = False
                if hit:
                    queue.put_nowait(msg)

    def _fail_waiters(self, exc: Exception) -> None:
        for _, queue in list(self._waiters):
            queue.put_nowait(exc)

    # -------------------------------------------------------------- background

    async def _heartbeat_loop(self) -> None:
        while True:
            try:
                self.send(
                    "heartbeat",
                    MAV_TYPE_ONBOARD_CONTROLLER,
                    MAV_AUTOPILOT_INVALID,
                    0,
                    0,
                    MAV_STATE_ACTIVE,
                )
            except NotConnected:
                return
            except OSError as exc:
                log.debug("heartbeat send failed", extra={"error": repr(exc)})
            except Exception:  # keep beating: a silent companion would look dead to the vehicle
                log.exception("heartbeat send failed")
            await asyncio.sleep(self.heartbeat_period)

    async def _watch_loop(self) -> None:
        while True:
            await asyncio.sleep(min(0.1, self.heartbeat_timeout / 5))
            if self.link_ok and self.heartbeat_age > self.heartbeat_timeout:
                self.link_ok = False
                self.stats.link_losses += 1
                log.warning(
                    "link lost",
                    extra={
                        "sysid": self.target_system,
                        "heartbeat_age": round(self.heartbeat_age, 2),
                    },
                )
                self._fail_waiters(
                    LinkLost(
                        f"no heartbeat from system {self.target_system} "
                        f"for {self.heartbeat_age:.1f} s"
                    )
                )
                if self.on_state is not None:
                    self.on_state(False)
