"""EmbeddedBroker: the MQTT broker of a single-machine simulation.

``kind="auto"`` (the default) starts a real ``mosquitto`` binary when one is installed
(``shutil.which("mosquitto")`` or /usr/sbin/mosquitto) on a generated configuration in a
temporary folder, and kills it on stop; without one it runs amqtt 0.12 in-process, which
needs nothing beyond the Python packages. ``kind`` = "mosquitto" or "amqtt" picks one.
``kind_used`` says which one runs. Mosquitto is the default because amqtt does not carry
a large swarm on a small box: at 20 drones on 2 cores it confirms a command in seconds,
Mosquitto in milliseconds (bench/bench_broker.py, docs/BENCHMARKS.md).

Both bind loopback on a free port by default and allow anonymous clients: payloads are
still authenticated end to end by the bus (security.py), but broker-level passwords, TLS
and per-drone ACLs are for the deployment broker (Mosquitto; see deploy/mosquitto/).

>>> async with EmbeddedBroker() as broker:          # doctest: +SKIP
...     cfg = BusConfig(port=broker.port)
"""

from __future__ import annotations

import asyncio
import logging
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from companion.errors import ConfigError, MissionError

log = logging.getLogger("companion.bus")

KINDS = ("auto", "mosquitto", "amqtt")
START_TIMEOUT_S = 10.0


def find_mosquitto() -> str | None:
    """Path of an installed mosquitto binary, or None."""
    path = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    return path if os.access(path, os.X_OK) else None


def _free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _accepts(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


def _die_with_us() -> list[str]:
    """A command prefix that ends the child with SIGTERM when this process dies, even by
    SIGKILL (Linux's parent-death signal, through util-linux ``setpriv``): an embedded
    broker never outlives its simulation. Started from the event loop's thread, which
    lives as long as the process. Empty where there is no ``setpriv``."""
    setpriv = shutil.which("setpriv") if sys.platform == "linux" else None
    return [setpriv, "--pdeathsig", "TERM", "--"] if setpriv else []


class EmbeddedBroker:
    """Start with ``async with`` (or ``await start()``); ``port`` is the bound port.

    ``stop()`` then ``start()`` again comes back on the same port (broker-restart faults).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, kind: str = "auto") -> None:
        if kind not in KINDS:
            raise ConfigError(f"broker kind must be one of {', '.join(KINDS)}, not {kind!r}")
        self.host, self.port, self.kind = host, port, kind
        self.kind_used = ""  # "mosquitto" or "amqtt" once started
        self._broker = None  # amqtt's Broker
        self._proc: subprocess.Popen | None = None
        self._dir: Path | None = None

    def describe(self) -> str:
        """One line for logs and reports: which broker, where."""
        where = f"{self.host}:{self.port}"
        if self.kind_used == "mosquitto":
            return f"mosquitto ({find_mosquitto()}, embedded) on {where}"
        return f"amqtt (in-process, embedded) on {where}"

    async def start(self) -> EmbeddedBroker:
        """Start listening; resolves port 0 to the port actually bound."""
        binary = find_mosquitto() if self.kind != "amqtt" else None
        if self.kind == "mosquitto" and binary is None:
            raise ConfigError("broker kind 'mosquitto' asked for, but no mosquitto is installed")
        if binary is not None:
            await self._start_mosquitto(binary)
        else:
            await self._start_amqtt()
        log.info(
            "embedded broker started",
            extra={"broker": self.kind_used, "host": self.host, "port": self.port},
        )
        return self

    async def _start_mosquitto(self, binary: str) -> None:
        if not self.port:
            self.port = _free_port(self.host)
        self._dir = Path(tempfile.mkdtemp(prefix="swarm-mosquitto-"))  # removed by stop()
        conf = self._dir / "mosquitto.conf"
        conf.write_text(
            "\n".join(
                [
                    "per_listener_settings false",
                    "persistence false",
                    "user root" if os.geteuid() == 0 else "",  # as root: do not drop privileges
                    "set_tcp_nodelay true",  # Nagle adds ~40 ms to small frames
                    "max_queued_messages 10000",
                    f"log_dest file {self._dir / 'mosquitto.log'}",
                    "log_type error",
                    "log_type warning",
                    f"listener {self.port} {self.host}",
                    "allow_anonymous true",
                    "",
                ]
            )
        )
        self._proc = subprocess.Popen(
            [*_die_with_us(), binary, "-c", str(conf)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # a Ctrl-C to the simulation is not the broker's
        )
        self.kind_used = "mosquitto"
        deadline = time.monotonic() + START_TIMEOUT_S
        while not await asyncio.to_thread(_accepts, self.host, self.port):
            if self._proc.poll() is not None or time.monotonic() > deadline:
                logf = self._dir / "mosquitto.log"
                why = logf.read_text(errors="replace").strip() if logf.exists() else ""
                await self.stop()
                raise MissionError(
                    f"mosquitto did not start on {self.host}:{self.port}"
                    f" ({why.splitlines()[-1] if why else 'no log'})"
                )
            await asyncio.sleep(0.02)

    async def _start_amqtt(self) -> None:
        from amqtt.broker import Broker  # heavy-ish import, only when used

        config = {
            "listeners": {"default": {"type": "tcp", "bind": f"{self.host}:{self.port}"}},
            "plugins": {
                "amqtt.plugins.authentication.AnonymousAuthPlugin": {"allow_anonymous": True}
            },
        }
        for name in ("amqtt", "transitions"):
            logging.getLogger(name).setLevel(logging.WARNING)
        self._broker = Broker(config)
        await self._broker.start()
        server = self._broker._servers["default"].instance  # amqtt keeps its asyncio Server here
        self.port = server.sockets[0].getsockname()[1]
        self.kind_used = "amqtt"

    async def stop(self) -> None:
        """Shut the broker down (clients see a disconnect); mosquitto is killed and its
        generated configuration removed."""
        if self._broker is not None:
            await self._broker.shutdown()
            self._broker = None
        if self._proc is not None:
            if self._proc.poll() is None:
                self._proc.kill()
            await asyncio.to_thread(self._proc.wait)
            self._proc = None
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    async def close(self) -> None:
        """The same as stop()."""
        await self.stop()

    async def __aenter__(self) -> EmbeddedBroker:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
