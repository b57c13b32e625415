"""The decision latency ends when the goto is written to the link (issue 16): the pymavlink
backend stamps that moment (``goto_sent_at``), before the vehicle's echo confirms it."""

from __future__ import annotations

import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.mavlink.test_link_unit import LAT, LON, Peer, open_link

pytestmark = pytest.mark.timeout(30)


async def test_goto_sent_stamp_precedes_the_echo():
    with Peer() as peer:
        ap = await open_link(peer)
        target: dict = {}
        echoed: list[float] = []

        def on_msg(m):
            if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT":
                target.update(lat=m.lat_int, lon=m.lon_int, alt=m.alt, mask=m.type_mask)
            if m.get_type() == "COMMAND_LONG" and m.command == 512 and target:
                # the echo request follows the stamped send: the echo goes out after it
                echoed.append(time.monotonic())
                peer.send(
                    mavlink.MAVLink_position_target_global_int_message(
                        0, 6, target["mask"], target["lat"], target["lon"], target["alt"],
                        0, 0, 0, 0, 0, 0, 0, 0,
                    )
                )  # fmt: skip

        peer.on_message = on_msg
        try:
            assert ap.goto_sent_at is None
            before = time.monotonic()
            res = await ap.goto(LAT + 0.001, LON, 25.0)
            after = time.monotonic()
            assert res.confirmed and res.how == "position_target_echo"
            assert echoed, "the peer never echoed the target"
            assert before <= ap.goto_sent_at < echoed[0] < after
        finally:
            await ap.close()
