"""Each kind of connection string carries a real MAVLink conversation: udpin, udpout,
tcp (we connect), tcpin (we listen) and a serial device (a pseudo-terminal here)."""

from __future__ import annotations

import asyncio
import os
import select
import socket
import threading
import time
import tty
from collections.abc import Callable

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.autopilot import connect

pytestmark = pytest.mark.timeout(30)


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Responder(threading.Thread):
    """A vehicle reduced to heartbeats and COMMAND_ACKs over any byte transport."""

    def __init__(self, recv: Callable[[], bytes], send: Callable[[bytes], None]):
        super().__init__(daemon=True)
        self.recv, self.send_bytes = recv, send
        self.mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
        self.rx = mavlink.MAVLink(None)
        self.commands: list[int] = []
        self.stop = threading.Event()

    def run(self) -> None:
        last = 0.0
        while not self.stop.is_set():
            if time.monotonic() - last > 0.2:
                last = time.monotonic()
                self._send(mavlink.MAVLink_heartbeat_message(2, 3, 1, 4, 4, 3))
            data = self.recv()
            for msg in (self.rx.parse_buffer(data) or []) if data else []:
                if msg.get_type() == "COMMAND_LONG":
                    self.commands.append(msg.command)
                    self._send(mavlink.MAVLink_command_ack_message(msg.command, 0, 0, 0, 3, 191))

    def _send(self, msg) -> None:
        try:
            self.send_bytes(msg.pack(self.mav))
        except OSError:
            pass


async def converse(url: str, responder: Responder) -> None:
    responder.start()
    try:
        ap = await connect(url, connect_timeout=5.0, command_timeout=0.5)
        try:
            assert ap.sysid == 3 and ap.telemetry.mode == "GUIDED"
            res = await ap.rtl()
            assert res.result_name == "MAV_RESULT_ACCEPTED"
            assert 20 in responder.commands
        finally:
            await ap.close()
    finally:
        responder.stop.set()
        responder.join(2)


def _sock_io(sock: socket.socket, peer: list):
    def recv() -> bytes:
        try:
            data, addr = sock.recvfrom(4096)
        except (TimeoutError, BlockingIOError):
            return b""
        peer[:] = [addr]
        return data

    def send(buf: bytes) -> None:
        if peer:
            sock.sendto(buf, peer[0])

    return recv, send


async def test_udpout():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.02)
    with sock:
        await converse(f"udpout:127.0.0.1:{sock.getsockname()[1]}", Responder(*_sock_io(sock, [])))


async def test_udpin():
    port = free_port(socket.SOCK_DGRAM)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(0.02)
    with sock:
        await converse(f"udpin:127.0.0.1:{port}", Responder(*_sock_io(sock, [("127.0.0.1", port)])))


async def test_tcp_client():
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    conn: list[socket.socket] = []

    def recv() -> bytes:
        if not conn:
            ready, _, _ = select.select([server], [], [], 0.02)
            if ready:
                c, _ = server.accept()
                c.settimeout(0.02)
                conn.append(c)
            return b""
        try:
            return conn[0].recv(4096)
        except TimeoutError:
            return b""

    def send(buf: bytes) -> None:
        if conn:
            conn[0].sendall(buf)

    with server:
        await converse(f"tcp:127.0.0.1:{server.getsockname()[1]}", Responder(recv, send))
        for c in conn:
            c.close()


async def test_tcpin_server():
    port = free_port(socket.SOCK_STREAM)
    client: list[socket.socket] = []

    def recv() -> bytes:
        if not client:
            try:
                client.append(socket.create_connection(("127.0.0.1", port), timeout=0.05))
                client[0].settimeout(0.02)
            except OSError:
                time.sleep(0.02)
            return b""
        try:
            return client[0].recv(4096)
        except TimeoutError:
            return b""

    def send(buf: bytes) -> None:
        if client:
            client[0].sendall(buf)

    await converse(f"tcpin:127.0.0.1:{port}", Responder(recv, send))
    for c in client:
        c.close()


async def test_serial_device_with_baud():
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)

    def recv() -> bytes:
        ready, _, _ = select.select([master], [], [], 0.02)
        return os.read(master, 4096) if ready else b""

    try:
        await converse(f"{path},57600", Responder(recv, lambda buf: os.write(master, buf)))
    finally:
        await asyncio.sleep(0)
        os.close(master)
        os.close(slave)


async def test_tcp_reconnects_after_the_vehicle_closes():
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(2)
    conn: list[socket.socket] = []
    accepted = []

    def recv() -> bytes:
        if not conn:
            ready, _, _ = select.select([server], [], [], 0.02)
            if ready:
                c, _ = server.accept()
                c.settimeout(0.02)
                conn.append(c)
                accepted.append(c)
            return b""
        try:
            return conn[0].recv(4096)
        except TimeoutError:
            return b""
        except OSError:
            return b""

    def send(buf: bytes) -> None:
        if conn:
            conn[0].sendall(buf)

    responder = Responder(recv, send)
    responder.start()
    try:
        ap = await connect(
            f"tcp:127.0.0.1:{server.getsockname()[1]}",
            connect_timeout=5.0,
            command_timeout=0.5,
            heartbeat_timeout=0.8,
        )
        try:
            await ap.rtl()
            old = conn.pop()  # the vehicle drops the connection
            old.close()
            await ap.wait_for(lambda t: not ap.link_ok, 3.0)
            await ap.wait_for(lambda t: ap.link_ok, 5.0)  # we reconnected; it accepted again
            assert len(accepted) == 2
            assert (await ap.rtl()).attempts == 1
        finally:
            await ap.close()
    finally:
        responder.stop.set()
        responder.join(2)
        for c in conn:
            c.close()
        server.close()
