"""The MAVLink endpoint of one mock vehicle: a UDP socket and a TCP server on loopback.

Like ArduPilot SITL's serial-over-UDP port, the UDP socket listens and answers whoever
sent to it (several peers at once); the TCP server takes several clients. Every peer
has its own parser (robust parsing: bad bytes become counted ``bad_data``, never an
exception). Telemetry goes to every peer; replies go to the peer that asked.

Optional MAVLink 2 signing (a 32-byte key): outgoing packets are signed, incoming
packets that are unsigned or wrongly signed are rejected and counted.

Faults (link drop, freeze, reboot, loss, latency) are applied per packet here; a ``.tlog``
(8-byte big-endian microsecond timestamp + raw packet, both directions) can be written.
A tlog that cannot be written (a full disk) is logged once, counted and closed: the
vehicle flies and talks on without it.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import random
import selectors
import socket
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, fields
from typing import BinaryIO

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_harness.autopilot.faults import Faults
from sitl_harness.autopilot.telemetry import Streams

log = logging.getLogger("sitl_harness.autopilot")

SIGNING_EPOCH = 1420070400  # 2015-01-01T00:00:00Z, the MAVLink signing epoch
MAX_UDP_PEERS = 16  # beyond this the UDP peer heard from least recently is forgotten
TCP_MAX_BACKLOG = 1 << 20  # bytes queued for a slow TCP reader before it is dropped


def signing_timestamp() -> int:
    """Now, in the MAVLink signing unit (10 microseconds since 2015-01-01)."""
    return int((time.time() - SIGNING_EPOCH) * 1e5)


@dataclass
class Counters:
    """What one vehicle's link saw; hostile input is counted here and dropped."""

    rx_packets: int = 0
    tx_packets: int = 0
    bad_prefix: int = 0  # bytes that are not the start of a frame
    bad_crc: int = 0
    bad_length: int = 0
    bad_signature: int = 0  # unsigned or wrongly signed, while signing is on
    bad_other: int = 0
    unknown_messages: int = 0  # well-formed frames of ids the dialect does not know
    dropped_fault: int = 0  # lost to an injected fault (drop, freeze, loss rate)
    tx_dropped: int = 0  # could not be sent (socket full, slow TCP reader)
    wrong_target: int = 0  # addressed to another system or component
    spoofed_source: int = 0  # claims to come from this autopilot itself
    invalid_values: int = 0  # NaN, latitude > 90, absurd altitude, bad parameter value...
    ignored_setpoints: int = 0  # position targets outside GUIDED, as ArduPilot ignores them
    commands: int = 0
    unsupported_commands: int = 0
    denied_commands: int = 0  # answered DENIED or FAILED
    tlog_errors: int = 0  # the tlog could not be written (e.g. ENOSPC) and was stopped

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @property
    def rejected_input(self) -> int:
        """Every kind of bad or refused input together."""
        return (
            self.bad_prefix
            + self.bad_crc
            + self.bad_length
            + self.bad_signature
            + self.bad_other
            + self.wrong_target
            + self.spoofed_source
            + self.invalid_values
        )


@dataclass(eq=False)
class Peer:
    """One client of the link: a UDP address or a TCP connection.

    Like one ArduPilot MAVLink channel, each peer has its own stream rates: what one
    client asks for does not change what another gets.
    """

    kind: str  # "udp" or "tcp"
    addr: tuple[str, int]
    parser: mavlink.MAVLink
    sock: socket.socket | None = None  # the TCP connection
    outbuf: bytearray = field(default_factory=bytearray)
    last_rx: float = field(default_factory=time.monotonic)
    streams: Streams = field(default_factory=Streams)


class _Capture:
    """A write()-able sink: MAVLink.send() packs into it so we can fan the bytes out."""

    def __init__(self) -> None:
        self.data = b""

    def write(self, buf: bytes) -> None:
        self.data = bytes(buf)


class Link:
    """UDP + TCP MAVLink endpoint for one system id."""

    def __init__(
        self,
        sysid: int,
        faults: Faults,
        counters: Counters,
        host: str = "127.0.0.1",
        udp_port: int = 0,
        tcp_port: int = 0,
        signing_key: bytes | None = None,
        rng: random.Random | None = None,
    ) -> None:
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError("a MAVLink 2 signing key is 32 bytes")
        self.sysid = sysid
        self.faults = faults
        self.counters = counters
        self.signing_key = signing_key
        self.rng = rng or random.Random(sysid)
        self._capture = _Capture()
        self.mav = mavlink.MAVLink(
            self._capture, srcSystem=sysid, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1
        )
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = signing_timestamp()
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.tcp = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self.udp.bind((host, udp_port))
            self.tcp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.tcp.bind((host, tcp_port))
            self.tcp.listen(8)
        except OSError:
            self.udp.close()
            self.tcp.close()
            raise
        self.udp.setblocking(False)
        self.tcp.setblocking(False)
        self.host = host
        self.udp_port = self.udp.getsockname()[1]
        self.tcp_port = self.tcp.getsockname()[1]
        self.peers: dict[object, Peer] = {}
        self._selector: selectors.BaseSelector | None = None
        self._inbox: list[tuple[float, int, mavlink.MAVLink_message, Peer]] = []
        self._outbox: list[tuple[float, int, bytes, Peer]] = []
        self._seq = itertools.count()
        self._tlog: BinaryIO | None = None
        self._tlog_path = ""

    # ------------------------------------------------------------------ sockets
    def register(self, selector: selectors.BaseSelector) -> None:
        self._selector = selector
        selector.register(self.udp, selectors.EVENT_READ, (self, "udp"))
        selector.register(self.tcp, selectors.EVENT_READ, (self, "accept"))

    def close(self) -> None:
        for peer in list(self.peers.values()):
            self._drop_peer(peer)
        for s in (self.udp, self.tcp):
            if self._selector is not None:
                try:
                    self._selector.unregister(s)
                except (KeyError, ValueError):
                    pass
            s.close()
        self.stop_tlog()

    def _new_parser(self) -> mavlink.MAVLink:
        parser = mavlink.MAVLink(
            None, srcSystem=self.sysid, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1
        )
        parser.robust_parsing = True
        if self.signing_key is not None:
            parser.signing.secret_key = self.signing_key
            parser.signing.timestamp = signing_timestamp()
        return parser

    def on_event(self, what: str, sock: socket.socket | None, now: float) -> None:
        """Selector callback: read a datagram, accept a TCP client, or read TCP bytes."""
        if what == "udp":
            for _ in range(64):  # drain, bounded
                try:
                    data, addr = self.udp.recvfrom(65536)
                except (BlockingIOError, InterruptedError):
                    return
                except OSError:  # e.g. ICMP port unreachable from an earlier send
                    continue
                peer = self.peers.get(("udp", addr))
                if peer is None:
                    if sum(p.kind == "udp" for p in self.peers.values()) >= MAX_UDP_PEERS:
                        oldest = min(
                            (p for p in self.peers.values() if p.kind == "udp"),
                            key=lambda p: p.last_rx,
                        )
                        self._drop_peer(oldest)
                    peer = Peer("udp", addr, self._new_parser())
                    self.peers[("udp", addr)] = peer
                    log.debug(
                        "udp peer", extra={"sysid": self.sysid, "peer": f"{addr[0]}:{addr[1]}"}
                    )
                self._receive(peer, data, now, datagram=True)
        elif what == "accept":
            try:
                conn, addr = self.tcp.accept()
            except (BlockingIOError, InterruptedError, OSError):
                return
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            peer = Peer("tcp", addr, self._new_parser(), sock=conn)
            self.peers[conn] = peer
            if self._selector is not None:
                self._selector.register(conn, selectors.EVENT_READ, (self, "tcp"))
            log.debug("tcp client", extra={"sysid": self.sysid, "peer": f"{addr[0]}:{addr[1]}"})
        elif what == "tcp" and sock is not None:
            peer = self.peers.get(sock)
            if peer is None:
                return
            try:
                data = sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                data = b""
            if not data:
                self._drop_peer(peer)
                return
            self._receive(peer, data, now, datagram=False)

    def _drop_peer(self, peer: Peer) -> None:
        key = ("udp", peer.addr) if peer.kind == "udp" else peer.sock
        self.peers.pop(key, None)
        if peer.sock is not None:
            if self._selector is not None:
                try:
                    self._selector.unregister(peer.sock)
                except (KeyError, ValueError):
                    pass
            peer.sock.close()

    # ------------------------------------------------------------------ receive
    def _receive(self, peer: Peer, data: bytes, now: float, datagram: bool) -> None:
        peer.last_rx = time.monotonic()
        parser = peer.parser
        c = self.counters
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # robust parsing should not raise; never let a peer crash us
            c.bad_other += 1
            msgs = []
            self._reset_parser(parser)
        if datagram and parser.buf_len() > 0:  # a frame cut short at the datagram's end
            c.bad_length += 1
            self._reset_parser(parser)
        for msg in msgs:
            if isinstance(msg, mavlink.MAVLink_bad_data):
                reason = msg.reason.lower()
                if "prefix" in reason:
                    c.bad_prefix += 1
                elif "crc" in reason:
                    c.bad_crc += 1
                elif "signature" in reason:
                    c.bad_signature += 1
                elif "length" in reason:
                    c.bad_length += 1
                else:
                    c.bad_other += 1
                continue
            if isinstance(msg, mavlink.MAVLink_unknown):
                c.unknown_messages += 1
                continue
            if self._tlog is not None:
                self._write_tlog(msg.get_msgbuf())
            if self._faulted(now):
                c.dropped_fault += 1
                continue
            c.rx_packets += 1
            latency = self.faults.state.latency_s
            heapq.heappush(self._inbox, (now + latency, next(self._seq), msg, peer))

    @staticmethod
    def _reset_parser(parser: mavlink.MAVLink) -> None:
        parser.buf = bytearray()
        parser.buf_index = 0
        parser.expected_length = mavlink.HEADER_LEN_V1 + 2

    def _faulted(self, now: float) -> bool:
        f = self.faults
        if f.link_down(now) or f.silent(now):
            return True
        rate = f.state.loss_rate
        return rate > 0.0 and self.rng.random() < rate

    def reboot(self) -> None:
        """A freshly booted autopilot on the same ports: sequence numbers from 0, every
        peer back to HEARTBEAT only, nothing received is still waiting to be handled."""
        self.mav.seq = 0
        self._inbox.clear()
        for peer in self.peers.values():
            peer.streams = Streams()

    def received(self, now: float) -> Iterator[tuple[mavlink.MAVLink_message, Peer]]:
        """Messages whose (injected) latency has elapsed, oldest first."""
        while self._inbox and self._inbox[0][0] <= now:
            _, _, msg, peer = heapq.heappop(self._inbox)
            yield msg, peer

    # ------------------------------------------------------------------ send
    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        """Encode (and sign) one message with this vehicle's sequence number."""
        if self.signing_key is not None:
            self.mav.signing.timestamp = max(self.mav.signing.timestamp, signing_timestamp())
        self.mav.send(msg)
        return self._capture.data

    def send(
        self, msg: mavlink.MAVLink_message, now: float, to: Peer | list[Peer] | None = None
    ) -> None:
        """Send to one peer (a reply), to a list of peers (a stream), or to every peer."""
        if self.faults.silent(now):
            return
        peers = list(self.peers.values()) if to is None else ([to] if isinstance(to, Peer) else to)
        if not peers and self._tlog is None:
            return
        buf = self.pack(msg)
        if self._tlog is not None:
            self._write_tlog(buf)
        latency = self.faults.state.latency_s
        for peer in peers:
            if self._faulted(now):
                self.counters.dropped_fault += 1
            elif latency > 0.0:
                heapq.heappush(self._outbox, (now + latency, next(self._seq), buf, peer))
            else:
                self._transmit(peer, buf)

    def _transmit(self, peer: Peer, buf: bytes) -> None:
        if peer.kind == "udp":
            try:
                self.udp.sendto(buf, peer.addr)
            except (BlockingIOError, InterruptedError):
                self.counters.tx_dropped += 1
                return
            except OSError:
                self.counters.tx_dropped += 1
                return
        else:
            if len(peer.outbuf) + len(buf) > TCP_MAX_BACKLOG:
                log.warning(
                    "dropping slow tcp client",
                    extra={"sysid": self.sysid, "peer": f"{peer.addr[0]}:{peer.addr[1]}"},
                )
                self._drop_peer(peer)
                return
            peer.outbuf += buf
            self._flush_tcp(peer)
        self.counters.tx_packets += 1

    def _flush_tcp(self, peer: Peer) -> None:
        if not peer.outbuf or peer.sock is None:
            return
        try:
            n = peer.sock.send(peer.outbuf)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop_peer(peer)
            return
        del peer.outbuf[:n]

    def poll(self, now: float) -> None:
        """Release delayed packets and flush TCP backlogs."""
        while self._outbox and self._outbox[0][0] <= now:
            _, _, buf, peer = heapq.heappop(self._outbox)
            if peer.kind == "udp" or peer.sock in self.peers:
                self._transmit(peer, buf)
        for peer in list(self.peers.values()):
            if peer.kind == "tcp":
                self._flush_tcp(peer)

    # ------------------------------------------------------------------ tlog
    def start_tlog(self, path: str) -> None:
        """Record every packet sent and received (good ones) to a .tlog file."""
        self.stop_tlog()
        self._tlog = open(path, "wb")  # noqa: SIM115 - closed in stop_tlog
        self._tlog_path = path

    def stop_tlog(self) -> None:
        tlog, self._tlog = self._tlog, None
        if tlog is not None:
            try:
                tlog.close()  # flushes: a full disk can fail here too
            except OSError as exc:
                self._tlog_failed(exc)

    def _write_tlog(self, buf: bytes) -> None:
        assert self._tlog is not None
        try:
            self._tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(buf))
        except OSError as exc:
            tlog, self._tlog = self._tlog, None
            self._tlog_failed(exc)
            try:
                tlog.close()
            except OSError:
                pass  # already counted and logged: one line per failed tlog

    def _tlog_failed(self, exc: OSError) -> None:
        """The tlog is given up (logged once, counted); the vehicle carries on without it."""
        self.counters.tlog_errors += 1
        log.error(
            "tlog write failed, tlog stopped",
            extra={"sysid": self.sysid, "path": self._tlog_path, "error": str(exc)},
        )
