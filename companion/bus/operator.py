"""Operator side of the bus: mission commands out, drone status reports in.

Commands (START with the mission TOML, up to 64 KiB; ABORT with rtl/land/hold) are signed
with the operator key (keyring id ``operator``) and published with QoS 1 on
``swarm/<mission>/ops/command``; drones accept them only with a valid operator MAC.
Status reports are signed by each drone and verified here with the drones' keys.

A START carries ``not_after`` = its stamp + ``ttl_s`` (default ``max_command_age_s``) and
is refused by drones once older than that. ``start_in`` (seconds) gives it a start time,
``start_at_us`` = its stamp + the lead: every drone takes off, waits at its cover
altitude (status ``ready``) and enters coverage at that HLC time, so the swarm starts
together; a start re-sent to a drone that missed it passes the same ``start_at_us``.
``start_progress`` says who confirmed a start and who is ready, from the status reports; before sealing one the client waits (up to
``SYNC_S``) to hear a drone's retained status or presence, whose stamp pulls its hybrid
logical clock up to the swarm's, so a start from a laptop whose clock is behind is not
taken for a stale one. An ABORT is sealed at once and never expires.

>>> async with OperatorClient(BusConfig(port=1883)) as op:      # doctest: +SKIP
...     await op.start(open("mission.toml").read())
...     async for report in op.status(): print(report)
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
import tomllib
from collections.abc import AsyncIterator
from dataclasses import dataclass

from companion.bus.clock import HybridClock, to_s, to_us
from companion.bus.codec import ABORT_ACTIONS, MAX_MISSION_BYTES, Command, Kind, Status
from companion.bus.config import BusConfig
from companion.bus.security import OPERATOR, Counters, Rejected, Sealer, Verifier
from companion.bus.sync import Outgoing, command_topic, drone_topic, parse_topic
from companion.bus.transport import Connection
from companion.errors import ConfigError, MissionError

log = logging.getLogger("companion.bus")

SYNC_S = 1.0  # a start waits at most this long to hear the swarm's clock first
#: States of a drone that accepted a start (the part before ":"), in their order.
STARTED_STATES = ("preflight", "takeoff", "ready", "cover")


@dataclass(frozen=True)
class StatusReport:
    """A verified status report from one drone (stamp: the drone's clock, float seconds)."""

    drone: str
    stamp: float
    status: Status


@dataclass(frozen=True)
class StartSent:
    """A start as the broker confirmed it: its stamp and its start time (HLC microseconds;
    start_at_us 0: each drone enters coverage as soon as it is ready)."""

    stamp_us: int
    start_at_us: int


def is_ready(state: str) -> bool:
    """A drone at its cover altitude waiting for the start time, or already covering."""
    return state == "ready" or state.startswith("cover")


def start_progress(
    latest: dict[str, StatusReport], drones: list[str], since_us: int
) -> tuple[list[str], list[str], dict[str, str]]:
    """(confirmed, ready, not ready: drone -> its state) of `drones` after a start stamped
    `since_us`: confirmed = its latest status, reported after the start, is one of
    STARTED_STATES; ready = that status is ``ready`` or ``cover:*``."""
    confirmed, ready, waiting = [], [], {}
    for d in drones:
        rep = latest.get(d)
        fresh = rep is not None and to_us(rep.stamp) >= since_us
        state = rep.status.state if fresh else ""
        if state.split(":")[0] in STARTED_STATES:
            confirmed.append(d)
        if is_ready(state):
            ready.append(d)
        else:
            waiting[d] = state or (
                f"{rep.status.state} (no report since the start)" if rep else "never heard"
            )
    return confirmed, ready, waiting


def check_mission_text(text: str) -> None:
    """ConfigError unless `text` is TOML within the 64 KiB limit."""
    size = len(text.encode())
    if size > MAX_MISSION_BYTES:
        raise ConfigError(f"mission document is {size} bytes; the limit is {MAX_MISSION_BYTES}")
    try:
        tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"mission document is not valid TOML: {exc}") from exc


class OperatorClient(Connection):
    """Publishes operator commands and streams drone status reports."""

    def __init__(self, cfg: BusConfig, ident: str = OPERATOR) -> None:
        super().__init__(cfg, f"{cfg.mission}-{ident}-{int(time.time() * 1000) % 10**8}")
        keys = cfg.keys()
        self.clock = HybridClock(max_skew_s=cfg.max_skew_s)
        self.sealer = Sealer(OPERATOR, keys, cfg.prefix, self.clock)
        self.verifier = Verifier(
            keys, cfg.prefix, self.clock, cfg.max_payload, window_s=cfg.replay_window_s
        )
        self.online: dict[str, bool] = {}  # presence of every drone heard of
        self._heard = asyncio.Event()  # a verified drone frame arrived (its stamp is in our clock)
        self.latest: dict[str, StatusReport] = {}
        self._reports: asyncio.Queue[StatusReport | None] = asyncio.Queue()

    @property
    def counters(self) -> Counters:
        """Incoming payload counters."""
        return self.verifier.counters

    def subscriptions(self) -> list[tuple[str, int]]:
        p = self.cfg.prefix
        # its own commands too: their echo confirms that the broker has dealt with them
        return [
            (drone_topic(p, "+", "status"), 1),
            (drone_topic(p, "+", "presence"), 1),
            (command_topic(p), 1),
        ]

    def hears_own(self, topic: str) -> bool:
        return topic == command_topic(self.cfg.prefix)

    def on_message(self, topic: str, payload: bytes, retained: bool) -> None:
        where = parse_topic(self.cfg.prefix, topic)
        if where == (OPERATOR, "command"):
            self.counters.own += 1  # our own command, handed back (see _command)
            return
        if where is None or where[1] not in ("status", "presence") or where[0] == OPERATOR:
            self.counters.received += 1
            self.counters.reject("wrong_topic")
            return
        kinds = (Kind.STATUS,) if where[1] == "status" else (Kind.BIRTH, Kind.WILL)
        try:
            head, body = self.verifier.open(payload, where[0], kinds, retained)
        except Rejected:
            return
        self.verifier.accept()
        self._heard.set()
        if head.kind == Kind.STATUS:
            report = StatusReport(head.sender, to_s(head.stamp_us), body)
            self.latest[head.sender] = report
            self._reports.put_nowait(report)
        else:
            self.online[head.sender] = head.kind == Kind.BIRTH

    async def _command(
        self, cmd: Command, ttl_s: float | None = None, start_in: float | None = None
    ) -> StartSent:
        self.ensure_started()
        if not await self.wait_connected(self.cfg.connect_timeout_s):
            raise MissionError(
                f"cannot reach the broker at {self.cfg.host}:{self.cfg.port}"
                f" ({self.last_error or 'timeout'})"
            )
        if ttl_s is not None:
            # hear the swarm's clock first (retained status/presence arrive right after
            # subscribing): our HLC then stamps the start no earlier than the drones' time
            try:
                await asyncio.wait_for(self._heard.wait(), min(SYNC_S, self.cfg.connect_timeout_s))
            except TimeoutError:
                log.info("no drone heard before the start: stamped with this machine's clock")
            stamp = self.clock.now_us()
            cmd = dataclasses.replace(cmd, not_after_us=stamp + to_us(ttl_s))
            if start_in is not None:
                cmd = dataclasses.replace(cmd, start_at_us=stamp + to_us(start_in))
        else:
            stamp = self.clock.now_us()
        frame = self.sealer.seal(Kind.COMMAND, cmd, stamp_us=stamp)
        out = Outgoing(command_topic(self.cfg.prefix), frame, 1, False, Kind.COMMAND)
        # Wait for the broker to hand the command back, so that a client that disconnects
        # right after (the CLI) does not lose it: amqtt drops what it has acknowledged but
        # not yet handled when a DISCONNECT arrives.
        confirmed = await self.publish_confirmed(out, self.cfg.flush_timeout_s)
        if confirmed is None:
            raise MissionError("the command could not be published (link lost)")
        if not confirmed:
            log.warning(
                "command not confirmed by the broker",
                extra={"action": cmd.action, "wait_s": self.cfg.flush_timeout_s},
            )
        log.info(
            "command sent",
            extra={
                "action": cmd.action,
                "target": cmd.target or "all",
                "confirmed": bool(confirmed),
                "start_at_us": cmd.start_at_us,
            },
        )
        return StartSent(stamp, cmd.start_at_us)

    async def start(
        self,
        mission_toml: str,
        drones: str = "",
        ttl_s: float | None = None,
        start_in: float | None = None,
        start_at_us: int = 0,
    ) -> StartSent:
        """Start the mission described by `mission_toml` on every drone (or drone `drones`).

        Drones refuse the start once it is `ttl_s` old (default ``max_command_age_s``).
        `start_in` seconds: the swarm enters coverage together, that long after the
        start's stamp; `start_at_us`: at this HLC time (a re-sent start passes the first
        one's); neither: each drone as soon as it is ready.
        """
        check_mission_text(mission_toml)
        ttl = self.cfg.max_command_age_s if ttl_s is None else ttl_s
        if not ttl > 0:
            raise ConfigError("the start's ttl must be > 0 s")
        if start_in is not None and not (start_in >= 0 and start_in < 3600):
            raise ConfigError(f"the start's lead time must be in [0, 3600) s, got {start_in!r}")
        if start_in is not None and start_at_us:
            raise ConfigError("give a start either a lead time or a start time, not both")
        cmd = Command("start", mission=mission_toml, target=drones, start_at_us=start_at_us)
        return await self._command(cmd, ttl_s=ttl, start_in=start_in)

    async def abort(self, action: str = "rtl", drones: str = "") -> None:
        """Abort: return to launch (rtl), land, or hold position."""
        if action not in ABORT_ACTIONS:
            raise ConfigError(
                f"abort action must be one of {', '.join(ABORT_ACTIONS)}, not {action!r}"
            )
        await self._command(Command("abort", abort_action=action, target=drones))

    async def status(self) -> AsyncIterator[StatusReport]:
        """Status reports as they arrive (retained ones first), until the client closes."""
        self.ensure_started()
        while True:
            report = await self._reports.get()
            if report is None:
                return
            yield report

    async def close(self) -> None:
        await super().close()
        self._reports.put_nowait(None)
