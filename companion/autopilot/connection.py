"""Connection strings, as pymavlink and MAVProxy users write them, and opening them.

    udpin:0.0.0.0:14550     listen for the vehicle on a UDP port (``udp:`` is a synonym)
    udpout:127.0.0.1:14550  send to a UDP port where the vehicle listens
    tcp:127.0.0.1:5760      connect to a TCP server (ArduPilot SITL's default)
    tcpin:0.0.0.0:5760      accept one TCP client
    /dev/ttyACM0            a serial device at 115200 baud
    /dev/ttyUSB0,57600      a serial device at a given baud (``/dev/ttyUSB0:57600`` too)

parse() validates a string (ValueError with one clear line); open_mavfile() opens it
through pymavlink with MAVLink 2 and our system/component ids. The opened mavfile is
used only by companion.autopilot.link, which owns its reader thread.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from typing import Any

SERIAL_BAUDS = (
    9600,
    19200,
    38400,
    57600,
    115200,
    230400,
    460800,
    500000,
    921600,
    1000000,
    1500000,
    2000000,
)
_NET_SCHEMES = {
    "udpin": "udpin",
    "udp": "udpin",
    "udpout": "udpout",
    "tcp": "tcp",
    "tcpin": "tcpin",
}
_HOSTPORT = re.compile(r"^(?P<host>[A-Za-z0-9_.\-]*|\[[0-9A-Fa-f:]+\]):(?P<port>\d{1,5})$")


@dataclass(frozen=True, slots=True)
class ConnectionSpec:
    """A parsed connection string: ``kind`` is udpin, udpout, tcp, tcpin or serial."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 115200

    @property
    def pymavlink_device(self) -> str:
        """The device string pymavlink.mavutil.mavlink_connection() expects."""
        if self.kind == "serial":
            return self.device
        return f"{self.kind}:{self.host}:{self.port}"

    @property
    def mavsdk_url(self) -> str:
        """The same link as a MAVSDK connection URL."""
        if self.kind == "serial":
            return f"serial://{self.device}:{self.baud}"
        host = self.host or "0.0.0.0"
        return {
            "udpin": f"udpin://{host}:{self.port}",
            "udpout": f"udpout://{host}:{self.port}",
            "tcp": f"tcpout://{host}:{self.port}",
            "tcpin": f"tcpin://{host}:{self.port}",
        }[self.kind]

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        return self.pymavlink_device


def parse(url: str) -> ConnectionSpec:
    """Parse a connection string (see the module docstring); ValueError if malformed."""
    if not isinstance(url, str) or not url.strip():
        raise ValueError(
            "empty connection string (e.g. udpin:0.0.0.0:14550, tcp:127.0.0.1:5760, /dev/ttyUSB0,57600)"
        )
    url = url.strip()
    scheme, sep, rest = url.partition(":")
    if sep and scheme in _NET_SCHEMES:
        m = _HOSTPORT.match(rest)
        if not m:
            raise ValueError(f"connection string {url!r}: expected {scheme}:HOST:PORT")
        port = int(m["port"])
        if not 0 < port < 65536:
            raise ValueError(f"connection string {url!r}: port {port} is outside 1..65535")
        kind = _NET_SCHEMES[scheme]
        host = m["host"].strip("[]") or ("0.0.0.0" if kind in ("udpin", "tcpin") else "")
        if not host:
            raise ValueError(f"connection string {url!r}: {kind} needs a host")
        return ConnectionSpec(kind, host=host, port=port)
    if url.startswith(("/", "COM", "serial:")):
        dev = url.removeprefix("serial:")
        baud = 115200
        m = re.match(r"^(?P<dev>.+?)[,:](?P<baud>\d+)$", dev)
        if m and not os.path.exists(dev):
            dev, baud = m["dev"], int(m["baud"])
            if baud not in SERIAL_BAUDS:
                raise ValueError(
                    f"connection string {url!r}: unusual baud rate {baud} "
                    f"(one of {', '.join(map(str, SERIAL_BAUDS))})"
                )
        return ConnectionSpec("serial", device=dev, baud=baud)
    raise ValueError(
        f"connection string {url!r} not understood: use udpin:HOST:PORT, udpout:HOST:PORT, "
        "tcp:HOST:PORT, tcpin:HOST:PORT or a serial device such as /dev/ttyUSB0,57600"
    )


def mavlink2() -> Any:
    """pymavlink's mavutil, switched to MAVLink 2 with the ardupilotmega dialect.

    pymavlink picks the wire protocol from the MAVLINK20 environment variable when it
    sets its dialect; a mavfile opened under MAVLink 1 would later swap its parser on
    the first MAVLink 2 frame and lose its signing state, so we fix MAVLink 2 up front.
    """
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0" or mavutil.current_dialect != "ardupilotmega":
        mavutil.set_dialect("ardupilotmega")
    return mavutil


def open_mavfile(spec: ConnectionSpec, source_system: int, source_component: int) -> Any:
    """Open the link (blocking: a TCP connect waits; call it from a worker thread).

    Raises OSError (or serial.SerialException, an OSError) when the link cannot be opened.
    """
    mavutil = mavlink2()
    if spec.kind == "serial":
        try:
            import serial  # noqa: F401  (pymavlink imports it lazily; fail clearly here)
        except ImportError as exc:  # pragma: no cover - pyserial is a dependency
            raise OSError("serial links need pyserial (pip install pyserial)") from exc
        conn = mavutil.mavlink_connection(
            spec.device,
            baud=spec.baud,
            source_system=source_system,
            source_component=source_component,
            autoreconnect=False,
        )
    else:
        conn = mavutil.mavlink_connection(
            spec.pymavlink_device,
            source_system=source_system,
            source_component=source_component,
            retries=1,
        )
    conn.mav.robust_parsing = True
    return conn
