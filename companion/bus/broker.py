"""EmbeddedBroker: an in-process amqtt 0.12 MQTT broker for single-machine simulations.

It needs nothing installed beyond the Python packages and binds loopback on a free port
by default. It allows anonymous clients: payloads are still authenticated end to end by
the bus (security.py), but broker-level passwords, TLS and per-drone ACLs are for a real
broker (Mosquitto; see deploy/mosquitto/).

>>> async with EmbeddedBroker() as broker:          # doctest: +SKIP
...     cfg = BusConfig(port=broker.port)
"""

from __future__ import annotations

import logging

log = logging.getLogger("companion.bus")


class EmbeddedBroker:
    """Start with ``async with`` (or ``await start()``); ``port`` is the bound port."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0) -> None:
        self.host, self.port = host, port
        self._broker = None

    async def start(self) -> EmbeddedBroker:
        """Start listening; resolves port 0 to the port actually bound."""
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
        log.info("embedded broker started", extra={"host": self.host, "port": self.port})
        return self

    async def stop(self) -> None:
        """Shut the broker down (clients see a disconnect)."""
        if self._broker is not None:
            await self._broker.shutdown()
            self._broker = None

    async def __aenter__(self) -> EmbeddedBroker:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()
