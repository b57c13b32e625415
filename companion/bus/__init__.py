"""Peer bus: the swarm's shared map over MQTT (issue 6). See docs/bus.md.

One module per capability:

* shared_map  the CRDT SharedMap (LWW agents, grow-only points and visits)
* clock       hybrid logical clock for every stamp
* codec       versioned binary codec (explicit schema, checked decoding)
* security    per-sender HMAC keys, authentication, replay protection, drop counters
* state       the state file: command replay state and the clock across restarts
* sync        sans-IO protocol: deltas, digests (k x k downsampled map), repairs
* config      BusConfig
* transport   PeerBus over aiomqtt: presence, QoS per kind, reconnect + resync
* operator    OperatorClient: mission start/abort, status stream
* broker      EmbeddedBroker (amqtt, in-process) for single-machine simulations

Importing this package does not import aiomqtt; PeerBus/OperatorClient/EmbeddedBroker
are loaded on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from companion.bus.clock import HybridClock
from companion.bus.codec import Command, DecodeError, Kind, Status, Track
from companion.bus.config import BusConfig
from companion.bus.security import Counters, Keyring
from companion.bus.shared_map import AgentState, PointInfo, SharedMap, VisitInfo
from companion.bus.state import MemoryStore, StateStore
from companion.bus.sync import Replicator

if TYPE_CHECKING:
    from companion.bus.broker import EmbeddedBroker
    from companion.bus.operator import OperatorClient, StatusReport
    from companion.bus.transport import PeerBus

_LAZY = {
    "PeerBus": "transport",
    "OperatorClient": "operator",
    "StatusReport": "operator",
    "EmbeddedBroker": "broker",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"companion.bus.{_LAZY[name]}"), name)
    raise AttributeError(name)


__all__ = [
    "AgentState",
    "BusConfig",
    "Command",
    "Counters",
    "DecodeError",
    "EmbeddedBroker",
    "HybridClock",
    "Keyring",
    "Kind",
    "MemoryStore",
    "OperatorClient",
    "PeerBus",
    "PointInfo",
    "Replicator",
    "SharedMap",
    "StateStore",
    "Status",
    "StatusReport",
    "Track",
    "VisitInfo",
]
