"""The web view's bus client: the CLI's OperatorClient, listening to more of the swarm.

Besides status and presence (what `mission status` reads), it subscribes to every
drone's events, repair and digest topics and verifies and decodes them with the same
Verifier (the drones' keys), read-only: the points found (by whom, when, how sure) and
visited. Nothing is published except the operator's own start and abort commands.
Frames that fail verification are counted (``counters``) and dropped, as everywhere.
"""

from __future__ import annotations

from companion.bus.codec import Digest, Records
from companion.bus.operator import OperatorClient
from companion.bus.security import OPERATOR, Rejected
from companion.bus.sync import LEAF_KINDS, drone_topic, parse_topic

EXTRA_LEAVES = ("events", "repair", "digest")


class WebOperator(OperatorClient):
    """OperatorClient that also hands points and digests to a LiveView."""

    def __init__(self, cfg, view) -> None:
        super().__init__(cfg)
        self.view = view

    def subscriptions(self) -> list[tuple[str, int]]:
        p = self.cfg.prefix
        return super().subscriptions() + [(drone_topic(p, "+", leaf), 1) for leaf in EXTRA_LEAVES]

    def on_message(self, topic: str, payload: bytes, retained: bool) -> None:
        where = parse_topic(self.cfg.prefix, topic)
        if where is None or where[1] not in EXTRA_LEAVES or where[0] == OPERATOR:
            before = set(self.online.items())
            super().on_message(topic, payload, retained)
            for drone, online in set(self.online.items()) - before:
                self.view.on_presence(drone, online)
            return
        try:
            head, body = self.verifier.open(payload, where[0], LEAF_KINDS[where[1]], retained)
        except Rejected:
            return
        self.verifier.accept()
        if isinstance(body, Records):
            self.view.on_records(head.sender, body.found, body.visited)
        elif isinstance(body, Digest):
            self.view.on_digest(head.sender, body.blocks)
