"""MAVLink commands with acknowledgement, timeout and retry.

COMMAND_LONG is resent up to ``retries`` times when no COMMAND_ACK arrives within
``timeout`` seconds, with the confirmation field counting the resends (0, 1, 2...) as the
MAVLink command protocol says. COMMAND_INT has no confirmation field; it is resent the
same way. MAV_RESULT_IN_PROGRESS extends the wait (``progress_timeout``) without a resend.
Only one command per command id is in flight at a time, because COMMAND_ACK names only the
command id: two concurrent DO_SET_MODE could not tell their acks apart.

Outcomes: CommandResult (MAV_RESULT_ACCEPTED), CommandRejected (any other result, with its
MAV_RESULT name), CommandTimeout (no ack after every attempt), LinkLost (heartbeat lost
before or during the wait), NotConnected (link closed).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import defaultdict
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.autopilot.base import CommandRejected, CommandResult, CommandTimeout
from companion.autopilot.link import MavlinkLink

log = logging.getLogger("companion.autopilot.commands")

MAV_RESULT_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
MAV_RESULT_IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS
MAV_RESULT_NAMES = {
    0: "MAV_RESULT_ACCEPTED",
    1: "MAV_RESULT_TEMPORARILY_REJECTED",
    2: "MAV_RESULT_DENIED",
    3: "MAV_RESULT_UNSUPPORTED",
    4: "MAV_RESULT_FAILED",
    5: "MAV_RESULT_IN_PROGRESS",
    6: "MAV_RESULT_CANCELLED",
    7: "MAV_RESULT_COMMAND_LONG_ONLY",
    8: "MAV_RESULT_COMMAND_INT_ONLY",
    9: "MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME",
}


def command_name(command: int) -> str:
    """``MAV_CMD_...`` name of a command id (``MAV_CMD(<n>)`` if unknown)."""
    from companion.autopilot.connection import mavlink2

    entry = mavlink2().mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD({command})"


def result_name(result: int) -> str:
    return MAV_RESULT_NAMES.get(result, f"MAV_RESULT({result})")


class Commander:
    """Sends commands to the vehicle over ``link`` and waits for their acknowledgement."""

    def __init__(
        self,
        link: MavlinkLink,
        *,
        timeout: float = 1.0,
        retries: int = 3,
        progress_timeout: float = 10.0,
    ):
        self.link = link
        self.timeout = timeout
        self.retries = retries
        self.progress_timeout = progress_timeout
        self._locks: defaultdict[int, asyncio.Lock] = defaultdict(asyncio.Lock)

    async def long(
        self, command: int, *params: float, timeout: float | None = None, retries: int | None = None
    ) -> CommandResult:
        """COMMAND_LONG ``command`` with up to 7 params (missing ones are 0)."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError("COMMAND_LONG takes at most 7 params")

        def send(attempt: int) -> None:
            self.link.send(
                "command_long",
                self.link.target_system,
                self.link.target_component,
                command,
                min(attempt, 255),
                *p,
            )

        return await self._run(command, send, timeout, retries)

    async def int_(
        self,
        command: int,
        frame: int,
        p1: float = 0.0,
        p2: float = 0.0,
        p3: float = 0.0,
        p4: float = 0.0,
        x: int = 0,
        y: int = 0,
        z: float = 0.0,
        *,
        timeout: float | None = None,
        retries: int | None = None,
    ) -> CommandResult:
        """COMMAND_INT ``command``: x, y are degrees * 1e7 in global frames, z metres."""

        def send(_attempt: int) -> None:
            self.link.send(
                "command_int",
                self.link.target_system,
                self.link.target_component,
                frame,
                command,
                0,
                0,
                float(p1),
                float(p2),
                float(p3),
                float(p4),
                int(x),
                int(y),
                float(z),
            )

        return await self._run(command, send, timeout, retries)

    async def _run(
        self, command: int, send: Any, timeout: float | None, retries: int | None
    ) -> CommandResult:
        timeout = self.timeout if timeout is None else timeout
        attempts_max = 1 + (self.retries if retries is None else retries)
        name = command_name(command)
        link = self.link

        def is_ack(m: Any) -> bool:
            return (
                m.get_type() == "COMMAND_ACK" and m.command == command and link.addressed_to_us(m)
            )

        async with self._locks[command]:
            link.check_usable()
            with link.subscribe(is_ack) as acks:
                for attempt in range(1, attempts_max + 1):
                    sent = time.monotonic()
                    send(attempt - 1)
                    deadline = sent + timeout
                    while True:
                        try:
                            ack = await link.next(acks, deadline - time.monotonic())
                        except TimeoutError:
                            log.debug(
                                "command not acknowledged",
                                extra={"command": name, "attempt": attempt},
                            )
                            break
                        result = int(ack.result)
                        if result == MAV_RESULT_IN_PROGRESS:
                            deadline = time.monotonic() + self.progress_timeout
                            continue
                        if result != MAV_RESULT_ACCEPTED:
                            raise CommandRejected(name, result, result_name(result))
                        return CommandResult(
                            command,
                            name,
                            result,
                            result_name(result),
                            attempt,
                            time.monotonic() - sent,
                        )
            raise CommandTimeout(name, attempts_max, timeout)
