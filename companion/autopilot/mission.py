"""The MAVLink mission upload protocol (vehicle-driven).

    companion -> MISSION_COUNT(n)
    vehicle   -> MISSION_REQUEST_INT(seq)      (or the deprecated MISSION_REQUEST)
    companion -> MISSION_ITEM_INT(seq)          ... repeated, in whatever order it asks
    vehicle   -> MISSION_ACK(MAV_MISSION_ACCEPTED)

MISSION_COUNT is resent while the vehicle has not asked for anything; once it has, the
vehicle owns the retries (it re-requests), and we give up after ``retries`` silent
timeouts in a row. ArduPilot keeps home at seq 0, so with ``home_item`` the items go
from seq 1 behind a placeholder home item.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.autopilot.base import CommandTimeout, MissionItem, MissionUploadError
from companion.autopilot.link import MavlinkLink

log = logging.getLogger("companion.autopilot.mission")

MAV_MISSION_TYPE_MISSION = mavlink.MAV_MISSION_TYPE_MISSION
MAV_MISSION_ACCEPTED = mavlink.MAV_MISSION_ACCEPTED
MAV_FRAME_GLOBAL = mavlink.MAV_FRAME_GLOBAL


def mission_result_name(result: int) -> str:
    from companion.autopilot.connection import mavlink2

    entry = mavlink2().mavlink.enums["MAV_MISSION_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_MISSION_RESULT({result})"


def plan(
    items: list[MissionItem], home: tuple[float, float, float] | None, home_item: bool
) -> list[MissionItem]:
    """The items as uploaded: a home placeholder first when the flavour keeps one."""
    if not home_item:
        return list(items)
    lat, lon, alt = home if home is not None else (0.0, 0.0, 0.0)
    return [MissionItem(lat, lon, alt, frame=MAV_FRAME_GLOBAL), *items]


async def upload(
    link: MavlinkLink, items: list[MissionItem], *, timeout: float = 1.0, retries: int = 5
) -> int:
    """Upload ``items`` (already planned) and return how many the vehicle accepted."""
    link.check_usable()
    count = len(items)

    def relevant(m: Any) -> bool:
        return (
            m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK")
            and link.addressed_to_us(m)
            and getattr(m, "mission_type", MAV_MISSION_TYPE_MISSION) == MAV_MISSION_TYPE_MISSION
        )

    with link.subscribe(relevant) as inbox:
        started = time.monotonic()
        link.send(
            "mission_count",
            link.target_system,
            link.target_component,
            count,
            MAV_MISSION_TYPE_MISSION,
        )
        asked = False
        sent_last = False
        silent = 0
        while True:
            try:
                msg = await link.next(inbox, timeout)
            except TimeoutError:
                silent += 1
                if silent > retries:
                    raise CommandTimeout("mission upload", silent, timeout) from None
                if not asked:
                    link.send(
                        "mission_count",
                        link.target_system,
                        link.target_component,
                        count,
                        MAV_MISSION_TYPE_MISSION,
                    )
                continue
            silent = 0
            if msg.get_type() == "MISSION_ACK":
                if msg.type != MAV_MISSION_ACCEPTED:
                    raise MissionUploadError(int(msg.type), mission_result_name(int(msg.type)))
                if sent_last or count == 0:
                    log.info(
                        "mission uploaded",
                        extra={"items": count, "seconds": round(time.monotonic() - started, 3)},
                    )
                    return count
                continue  # an ACCEPTED left over from an earlier transfer
            seq = int(msg.seq)
            if not 0 <= seq < count:
                log.debug("mission request out of range", extra={"seq": seq, "count": count})
                continue
            asked = True
            it = items[seq]
            link.send(
                "mission_item_int",
                link.target_system,
                link.target_component,
                seq,
                it.frame,
                it.command,
                0,
                int(it.autocontinue),
                *map(float, it.params),
                round(it.lat * 1e7),
                round(it.lon * 1e7),
                float(it.alt_rel),
                MAV_MISSION_TYPE_MISSION,
            )
            sent_last = sent_last or seq == count - 1
