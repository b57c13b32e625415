"""PeerBus: a drone's MQTT link to its peers (aiomqtt 2.x).

aiomqtt does not reconnect by itself, so :class:`Connection` runs a supervisor task:
connect (with a last will), subscribe, resynchronise, read messages; on any MQTT error
wait with exponential backoff and full jitter (``reconnect_min_s * 2**n``, capped at
``reconnect_max_s``, times a random factor in [0.5, 1)) and go again. Resynchronising after
every (re)connect means: publish the retained birth message and own state, flush the
unsent deltas, and publish a digest that asks every peer for theirs, so anything missed
while disconnected (or lost with a restarted broker) is repaired.

Liveness watchdog: a broker can accept a connection and then stay silent towards it (an
amqtt restarted under load left a drone connected but deaf). Every client here hears the
frames it publishes on its own subscribed topics, so while connected a watchdog checks
that what it published comes back: a frame not back within ``liveness_bound()``
(``liveness_s``, or 3 x the broker's measured lag if larger) ends the connection, and the
supervisor reconnects and resynchronises as after any other loss. A client that has
published nothing for that long sends a probe (``probe()``: a drone publishes a random
nonce on its own ``ping`` topic, which only it subscribes to, so peers never see it), so
an idle drone waiting for the start is not deaf unnoticed either.

Sessions are clean (MQTT 3.1.1 clean_session): nothing is queued for a drone by the
broker while it is away; the digest exchange after reconnecting does that job for
every kind of gap, including a broker restart that loses all sessions.
"""

from __future__ import annotations

import asyncio
import logging
import os
import random
import ssl
import time
from collections.abc import AsyncIterator, Iterable
from typing import Any

import aiomqtt
from aiomqtt.exceptions import MqttConnectError

from companion.bus.codec import Command, Kind, Status
from companion.bus.config import BusConfig
from companion.bus.security import Counters
from companion.bus.shared_map import Cell, SharedMap
from companion.bus.state import StateStore
from companion.bus.sync import Inbound, Outgoing, Replicator, drone_topic

log = logging.getLogger("companion.bus")

# CONNACK refusals that retrying cannot cure (MQTT 3.1.1 codes and their MQTT 5 reason codes):
# bad protocol version, client id rejected, bad user name or password, not authorized,
# banned, bad authentication method. "Server unavailable" (3 / 136) is retried.
REFUSED_FOR_GOOD = frozenset({1, 2, 4, 5, 132, 133, 134, 135, 138, 140})


class Connection:
    """Reconnecting aiomqtt client: subclasses say what to subscribe to and do on messages."""

    ident: str

    def __init__(self, cfg: BusConfig, client_id: str) -> None:
        self.cfg = cfg
        self.client_id = client_id
        self.connected = asyncio.Event()
        self.connects = 0  # successful connections so far
        self.last_error: str | None = None
        self.refused: str | None = (
            None  # the broker refused us for good (credentials...): not retried
        )
        self._client: aiomqtt.Client | None = None
        self._task: asyncio.Task | None = None
        self._closing = False
        self._rng = random.Random()
        self._send_lock = asyncio.Lock()
        self._echoes: dict[bytes, asyncio.Future[None]] = {}  # payload -> its echo arrived
        self._unechoed_since: float | None = None  # monotonic: oldest own frame not back yet
        self._own_heard = 0.0  # monotonic: an own frame last came back (or we connected)
        self.deaf_reconnects = 0  # connections the liveness watchdog ended

    # ---- hooks ------------------------------------------------------------------------
    def subscriptions(self) -> list[tuple[str, int]]:
        return []

    def will(self) -> aiomqtt.Will | None:
        return None

    async def on_connect(self) -> None:
        """Called after every (re)connect, once subscribed."""

    def on_message(self, topic: str, payload: bytes, retained: bool) -> None:
        """Called for every message (must not raise for bad input)."""

    async def background(self) -> None:
        """Runs while connected; cancelled on disconnect."""

    def hears_own(self, topic: str) -> bool:
        """Whether a frame this client publishes on `topic` comes back to it (the liveness
        watchdog waits for those)."""
        return False

    async def probe(self) -> None:
        """Publish something that comes back (``hears_own``), for the watchdog of a client
        that has been quiet; default: nothing (such a client is not watched while quiet)."""

    def liveness_bound(self) -> float:
        """Seconds an own frame may take to come back before the link counts as deaf."""
        return self.cfg.liveness_s

    # ---- lifecycle ----------------------------------------------------------------------
    async def __aenter__(self) -> Connection:
        self.ensure_started()
        return self

    def ensure_started(self) -> None:
        """Start the connection supervisor if it is not running (``async with`` does this)."""
        if self._task is None:
            self._closing = False
            self._task = asyncio.create_task(self._supervise(), name=f"bus-{self.client_id}")

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def wait_connected(self, timeout: float | None = None) -> bool:
        """True once connected (False after `timeout` seconds)."""
        if self.refused:
            return False
        waiter = asyncio.ensure_future(self.connected.wait())
        others = {self._task} if self._task is not None else set()  # ends when refused for good
        await asyncio.wait({waiter, *others}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
        waiter.cancel()
        return self.connected.is_set()

    async def goodbye(self) -> None:
        """Last words before a clean disconnect."""

    async def last_words(self) -> None:
        """What close() says before disconnecting (default: goodbye)."""
        await self.goodbye()

    async def close(self) -> None:
        """Say the last words (if connected), disconnect and stop reconnecting."""
        if self._task is None:
            return
        if self.connected.is_set():
            try:
                await asyncio.wait_for(
                    self.last_words(), self.cfg.connect_timeout_s + self.cfg.flush_timeout_s
                )
            except (aiomqtt.MqttError, TimeoutError) as exc:
                log.info(
                    "goodbye not delivered", extra={"client": self.client_id, "error": str(exc)}
                )
        self._closing = True
        self._task.cancel()
        try:
            await self._task
        except asyncio.CancelledError:
            pass
        self._task = None

    def _make_client(self) -> aiomqtt.Client:
        cfg = self.cfg
        tls = None
        if cfg.tls_ca:
            tls = aiomqtt.TLSParameters(
                ca_certs=cfg.tls_ca,
                certfile=cfg.tls_cert,
                keyfile=cfg.tls_key,
                cert_reqs=ssl.CERT_REQUIRED,
            )
        return aiomqtt.Client(
            cfg.host,
            cfg.port,
            identifier=self.client_id,
            username=cfg.username,
            password=cfg.password,
            tls_params=tls,
            tls_insecure=cfg.tls_insecure if tls else None,
            will=self.will(),
            keepalive=cfg.keepalive_s,
            timeout=cfg.connect_timeout_s,
            clean_session=True,
            logger=logging.getLogger("companion.bus.mqtt"),
        )

    def backoff(self, attempt: int) -> float:
        """Delay before reconnect attempt `attempt` (0-based): exponential, capped, jittered."""
        base = min(self.cfg.reconnect_max_s, self.cfg.reconnect_min_s * 2 ** min(attempt, 30))
        return base * self._rng.uniform(0.5, 1.0)

    async def _supervise(self) -> None:
        attempt = 0
        while not self._closing:
            try:
                async with self._make_client() as client:
                    self._client = client
                    for topic, qos in self.subscriptions():
                        await client.subscribe(topic, qos=qos)
                    attempt = 0
                    self.connects += 1
                    log.info(
                        "bus connected",
                        extra={
                            "client": self.client_id,
                            "broker": f"{self.cfg.host}:{self.cfg.port}",
                            "connects": self.connects,
                        },
                    )
                    self._unechoed_since, self._own_heard = None, time.monotonic()
                    await self.on_connect()
                    self.connected.set()
                    bg = asyncio.create_task(self.background())
                    reader = asyncio.create_task(self._read(client))
                    dog = asyncio.create_task(self._watchdog())
                    try:
                        await asyncio.wait({reader, dog}, return_when=asyncio.FIRST_COMPLETED)
                        if dog.done():
                            self.deaf_reconnects += 1
                            raise aiomqtt.MqttError(dog.result())
                        reader.result()  # its MqttError, if that is how it ended
                    finally:
                        for task in (bg, reader, dog):
                            task.cancel()
            except MqttConnectError as exc:
                self.last_error = str(exc)
                if getattr(exc.rc, "value", exc.rc) in REFUSED_FOR_GOOD:
                    self.refused = (
                        f"broker {self.cfg.host}:{self.cfg.port} refused the connection ({exc})"
                    )
                    log.error(
                        "bus connection refused, not retrying",
                        extra={"client": self.client_id, "error": self.refused},
                    )
                else:
                    log.warning(
                        "bus connect failed", extra={"client": self.client_id, "error": str(exc)}
                    )
            except aiomqtt.MqttError as exc:
                self.last_error = str(exc)
                log.warning("bus disconnected", extra={"client": self.client_id, "error": str(exc)})
            finally:
                self._client = None
                self.connected.clear()
            if self._closing or self.refused:
                break
            delay = self.backoff(attempt)
            attempt += 1
            await asyncio.sleep(delay)

    async def _read(self, client: aiomqtt.Client) -> None:
        async for msg in client.messages:
            payload = msg.payload
            if not isinstance(payload, bytes | bytearray):
                payload = b"" if payload is None else str(payload).encode()
            self._dispatch(msg.topic.value, bytes(payload), bool(msg.retain))

    async def _watchdog(self) -> str:
        """Returns (ending the connection) once an own frame has not come back in time."""
        while True:
            bound = self.liveness_bound()
            await asyncio.sleep(min(1.0, bound / 4))
            now = time.monotonic()
            since = self._unechoed_since
            if since is not None and now - since > bound:
                log.warning(
                    "bus deaf: own frames not back from the broker, reconnecting",
                    extra={"client": self.client_id, "waited_s": round(now - since, 2)},
                )
                return f"no own frame back from the broker in {bound:.1f} s"
            if since is None and now - self._own_heard > bound:
                await self.probe()
                self._own_heard = now  # probe again after another bound, if it went nowhere

    def _own_frame_back(self) -> None:
        """One of our frames came back: the link hears us."""
        self._unechoed_since, self._own_heard = None, time.monotonic()

    def _dispatch(self, topic: str, payload: bytes, retained: bool) -> None:
        if not retained and self.hears_own(topic):
            self._own_frame_back()
        echo = self._echoes.pop(payload, None)
        if echo is not None and not echo.done():
            echo.set_result(None)
        try:
            self.on_message(topic, payload, retained)
        except Exception:  # a bug must not take the link down; hostile input is handled inside
            log.exception(
                "bus message handler failed", extra={"client": self.client_id, "topic": topic}
            )

    async def publish(self, outs: Iterable[Outgoing]) -> int:
        """Publish frames; returns how many went out. Failures are handed to `failed`.

        Frames of one kind must reach the broker in stamp order, or receivers take them for
        replays: batches are handed to the MQTT client one at a time, in the order they were
        stamped, under the send lock. The lock is not held while waiting for the broker's
        acknowledgements (QoS 1 PUBACKs), so a slow broker does not hold back the frames
        stamped after them (the next state, a visit).
        """
        outs = list(outs)
        async with self._send_lock:
            client = self._client
            if client is None:
                for out in outs:
                    self.failed(out)
                return 0
            tasks = []
            for out in outs:
                if self._unechoed_since is None and self.hears_own(out.topic):
                    self._unechoed_since = time.monotonic()
                task = asyncio.ensure_future(
                    client.publish(out.topic, out.payload, qos=out.qos, retain=out.retain)
                )
                task.add_done_callback(lambda t, out=out: self._settle(out, t))
                tasks.append(task)
            # Each task hands its packet to the client (which queues it in order) in its
            # first step; one turn of the loop runs them all, in this order.
            await asyncio.sleep(0)
        if not tasks:
            return 0
        await asyncio.wait(tasks)
        return sum(1 for t in tasks if not t.cancelled() and t.exception() is None)

    def _settle(self, out: Outgoing, task: asyncio.Future) -> None:
        """A publish finished: hand a failure to `failed` (the exception is consumed)."""
        exc = None if task.cancelled() else task.exception()
        if task.cancelled() or exc is not None:
            log.info(
                "publish failed",
                extra={
                    "client": self.client_id,
                    "topic": out.topic,
                    "error": "cancelled" if exc is None else str(exc),
                },
            )
            self.failed(out)

    async def publish_confirmed(self, out: Outgoing, timeout: float) -> bool | None:
        """Publish `out` (on a topic this client subscribes to) and wait up to `timeout`
        seconds for the broker to hand it back.

        True once it came back: the broker has then dealt with everything this client
        published before it (a broker handles one client's publishes in order). False if
        it did not come back in time (also when its acknowledgement timed out: the frame
        may still be on its way), None if there was no link to publish it on.
        This is the flush before a disconnect: amqtt, for one, drops the publishes it has
        read (and even acknowledged) but not yet handled when the DISCONNECT arrives.
        """
        echo: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._echoes[out.payload] = echo
        t0 = time.monotonic()
        try:
            if not await self.publish([out]) and not echo.done():
                # handed over but not acknowledged in time (a starved loop, a slow broker):
                # the frame may still be on its way; only a client without a link gives up
                if self._client is None:
                    return None
            await asyncio.wait_for(echo, max(0.0, timeout - (time.monotonic() - t0)))
            return True
        except TimeoutError:
            return False
        finally:
            self._echoes.pop(out.payload, None)

    def failed(self, out: Outgoing) -> None:
        """A frame could not be published."""


class PeerBus(Connection):
    """One drone's peer bus over its SharedMap.

    >>> async with PeerBus(BusConfig(port=1883), "d1", smap) as bus:   # doctest: +SKIP
    ...     await bus.publish_state((3, 4), target=(5, 5))
    ...     async for cmd in bus.commands(): ...
    """

    def __init__(
        self, cfg: BusConfig, drone_id: str, smap: SharedMap, store: object | None = None
    ) -> None:
        super().__init__(cfg, f"{cfg.mission}-{drone_id}")
        self.drone_id = drone_id
        if store is None:
            path = cfg.state_path(drone_id)
            store = StateStore(path) if path is not None else None
        self.replicator = Replicator(cfg, drone_id, smap, store=store)
        self.replicator.on_merge = self._merged
        self._own_prefix = drone_topic(cfg.prefix, drone_id, "")
        self._ping = drone_topic(cfg.prefix, drone_id, "ping")  # the watchdog's probes
        self._nonce = b""
        self._leaves = {t.rpartition("/")[2] for t, _ in self.replicator.subscriptions()}
        self.changed = asyncio.Event()  # set whenever a remote message changed the map
        self._commands: asyncio.Queue[Command | None] = asyncio.Queue()

    async def __aenter__(self) -> PeerBus:
        await super().__aenter__()
        return self

    @property
    def smap(self) -> SharedMap:
        """The shared map."""
        return self.replicator.smap

    @smap.setter
    def smap(self, new: SharedMap) -> None:
        """Swap in another map (e.g. once the mission's grid is known); see Replicator.smap."""
        self.replicator.smap = new

    @property
    def counters(self) -> Counters:
        """Incoming payload counters (received, accepted, and one per reject reason)."""
        return self.replicator.counters

    def hears_own(self, topic: str) -> bool:
        return topic.startswith(self._own_prefix) and topic.rpartition("/")[2] in self._leaves

    async def probe(self) -> None:
        """A random nonce on the own ping topic (QoS 0, 8 bytes; no peer subscribes)."""
        self._nonce = os.urandom(8)
        await self.publish([Outgoing(self._ping, self._nonce, 0, False, Kind.STATUS)])

    def liveness_bound(self) -> float:
        return max(self.cfg.liveness_s, 3 * self.replicator.lag)

    def now(self) -> float:
        """The bus's "now": the map clock's physical time (the wall clock without its
        steps), for timers and receipt times; pass it to ``smap.stale`` too."""
        return self.smap.clock.physical()

    # ---- hooks --------------------------------------------------------------------------
    def subscriptions(self) -> list[tuple[str, int]]:
        return self.replicator.subscriptions() + [(self._ping, 0)]

    def will(self) -> aiomqtt.Will:
        w = self.replicator.will()
        return aiomqtt.Will(w.topic, w.payload, qos=w.qos, retain=w.retain)

    async def on_connect(self) -> None:
        await self.publish(self.replicator.resync(self.now()))

    def on_message(self, topic: str, payload: bytes, retained: bool) -> None:
        if topic == self._ping:  # our probe (anything else there is nobody's business)
            if payload == self._nonce:
                self._own_frame_back()
            return
        m = self.replicator.receive(topic, payload, retained, self.now())
        if m is not None and isinstance(m.body, Command) and m.body.target in ("", self.drone_id):
            log.info("operator command", extra={"drone": self.drone_id, "action": m.body.action})
            self._commands.put_nowait(m.body)

    def _merged(self, m: Inbound) -> None:
        self.changed.set()

    async def background(self) -> None:
        period = min(0.05, self.cfg.repair_jitter_s / 4 or 0.05)
        next_stale_check = 0.0
        while True:
            await asyncio.sleep(period)
            now = self.now()
            outs = self.replicator.poll(now)
            if outs:
                await self.publish(outs)
            self.replicator.verifier.maybe_save()  # the own clock, for a restart
            if now >= next_stale_check:  # release the targets of peers gone silent
                next_stale_check = now + 1.0
                before = set(self.smap.stale_ids)
                for peer in self.smap.stale(now, self.cfg.stale_timeout_s) - before:
                    log.info("peer stale", extra={"drone": self.drone_id, "peer": peer})

    async def goodbye(self) -> None:
        """Publish what is still unsent, then the 'offline' presence (peers release this
        drone's targets)."""
        await self.publish(self.replicator.unsent() + [self.replicator.goodbye()])

    async def last_words(self) -> None:
        """The goodbye, confirmed: close() returns only once the broker has handed our
        'offline' presence back (at most ``flush_timeout_s``), so every frame published
        before close() has been dealt with by the broker, the last status included."""
        t0 = time.monotonic()
        await self.publish(self.replicator.unsent())
        ok = await self.publish_confirmed(self.replicator.goodbye(), self.cfg.flush_timeout_s)
        log.info(
            "bus closing",
            extra={
                "drone": self.drone_id,
                "flushed": bool(ok),
                "flush_s": round(time.monotonic() - t0, 4),
                "lag_s": round(self.replicator.lag, 4),
                **self.counters.as_dict(),
            },
        )

    def failed(self, out: Outgoing) -> None:
        self.replicator.failed(out)

    # ---- the service's API ------------------------------------------------------------
    async def publish_state(
        self, cell: Cell | None = None, target: Cell | None = None, stamp: float | None = None
    ) -> int:
        """One planner tick: record own cell/target (if given) and send state + deltas.

        Without arguments the map's current own entry is re-sent; with them, the STATE
        goes out only when the cell or target changed (scheme delta: the heartbeat in
        ``Replicator.poll`` keeps an unchanged drone alive at its peers). Returns the
        number of frames published (0 while disconnected: deltas are kept and sent after
        reconnect).
        """
        moved = True
        if cell is not None:
            own = self.smap.agents.get(self.drone_id)
            moved = own is None or (own.cell, own.target) != (cell, target)
            self.smap.set_agent(self.drone_id, cell, target, stamp)
        return await self.publish(self.replicator.tick(self.now(), state=moved))

    async def publish_status(self, status: Status | None = None, **fields: Any) -> int:
        """Send a status report for the operator: a codec.Status or its fields as keywords."""
        st = status if status is not None else Status(**fields)
        return await self.publish([self.replicator.status(st)])

    async def commands(self) -> AsyncIterator[Command]:
        """Operator commands addressed to this drone (or to all), until the bus closes."""
        while True:
            cmd = await self._commands.get()
            if cmd is None:
                return
            yield cmd

    async def close(self) -> None:
        await super().close()
        self.replicator.verifier.save()
        self._commands.put_nowait(None)
