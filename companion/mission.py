"""The mission state machine of one drone.

::

    idle --start--> preflight --ready--> takeoff --airborne--> cover --complete--> returning --landed--> landed
                        |                    |                   ^  |
                        +--fail--> failed    +--climbed--> ready-+  +--low_battery--> returning
                                                     (--go-->, at the start time)

    ready: airborne at the cover altitude, holding for a coordinated start (the operator's
    start_at_us); it enters the coverage when the bus clock reaches the start time.

    abort (from any state): -> returning (rtl), landing (land) or holding (hold)
    landing --landed--> landed

    supervisor (companion/supervisor.py, docs/safety.md "Fault matrix"), while flying:
    takeoff | cover | holding | returning | landing --preempt--> preempted  (someone else took the vehicle)
                                                    --failsafe--> failsafe  (the autopilot's failsafe flies it)
                                                    --fail--> failed        (autopilot rebooted, a task died)
    preempted | failsafe | failed --start--> preflight (on the ground); an operator abort
    while the vehicle still flies commands it again: -> returning | landing | holding

The machine only decides what state the drone is in; the service performs the actions
(arm, take off, goto, RTL ...) on entering a state. Every transition is logged.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from enum import StrEnum

log = logging.getLogger("companion.mission")


#: The operator's default lead time of a start (CLI and web view): preflight, arming and the
#: climb to cover altitude, after which the swarm enters coverage together.
START_IN_S = 30.0


class State(StrEnum):
    IDLE = "idle"
    PREFLIGHT = "preflight"
    TAKEOFF = "takeoff"
    READY = "ready"  # airborne at the cover altitude, waiting for the swarm's start time
    COVER = "cover"
    RETURNING = "returning"
    LANDING = "landing"
    HOLDING = "holding"
    LANDED = "landed"
    FAILED = "failed"
    PREEMPTED = "preempted"  # someone else took the vehicle: we command it no more
    FAILSAFE = "failsafe"  # the autopilot's own failsafe flies it


class AbortAction(StrEnum):
    """What an abort does (config ``safety.abort_action``, the operator's ``--action``, the
    bus's abort command): return to launch, land where it is, or hold in place. Each is
    also the name of the autopilot call that performs it (``Autopilot.rtl`` ...)."""

    RTL = "rtl"
    LAND = "land"
    HOLD = "hold"


ABORT_TARGETS = {
    AbortAction.RTL: State.RETURNING,
    AbortAction.LAND: State.LANDING,
    AbortAction.HOLD: State.HOLDING,
}

# (state, event) -> next state
TRANSITIONS: dict[tuple[State, str], State] = {
    (State.IDLE, "start"): State.PREFLIGHT,
    (State.LANDED, "start"): State.PREFLIGHT,
    (State.FAILED, "start"): State.PREFLIGHT,
    (State.PREFLIGHT, "ready"): State.TAKEOFF,
    (State.PREFLIGHT, "fail"): State.FAILED,
    (State.TAKEOFF, "airborne"): State.COVER,
    (State.TAKEOFF, "climbed"): State.READY,
    (State.READY, "go"): State.COVER,
    (State.READY, "low_battery"): State.RETURNING,
    (State.TAKEOFF, "fail"): State.FAILED,
    (State.COVER, "complete"): State.RETURNING,
    (State.COVER, "low_battery"): State.RETURNING,
    (State.TAKEOFF, "low_battery"): State.RETURNING,
    (State.HOLDING, "low_battery"): State.RETURNING,
    (State.RETURNING, "landed"): State.LANDED,
    (State.LANDING, "landed"): State.LANDED,
    (State.PREEMPTED, "start"): State.PREFLIGHT,
    (State.FAILSAFE, "start"): State.PREFLIGHT,
    (State.PREFLIGHT, "preempt"): State.PREEMPTED,
    (State.PREFLIGHT, "failsafe"): State.FAILSAFE,
}
for _flying in (
    State.TAKEOFF,
    State.READY,
    State.COVER,
    State.HOLDING,
    State.RETURNING,
    State.LANDING,
):
    TRANSITIONS[(_flying, "preempt")] = State.PREEMPTED
    TRANSITIONS[(_flying, "failsafe")] = State.FAILSAFE
    TRANSITIONS[(_flying, "fail")] = State.FAILED

AIRBORNE = {
    State.TAKEOFF,
    State.READY,
    State.COVER,
    State.RETURNING,
    State.LANDING,
    State.HOLDING,
}
# states in which the service commands nothing (an operator abort may still, if the vehicle flies)
HANDS_OFF = {State.IDLE, State.LANDED, State.FAILED, State.PREEMPTED, State.FAILSAFE}


class TransitionError(RuntimeError):
    pass


@dataclass
class MissionStateMachine:
    drone_id: str
    state: State = State.IDLE
    history: list[tuple[float, State, str]] = field(default_factory=list)
    reason: str = ""

    def can(self, event: str) -> bool:
        return event.startswith("abort") or (self.state, event) in TRANSITIONS

    def fire(self, event: str, reason: str = "") -> State:
        """Apply ``event`` ("start", "ready", ..., or "abort:rtl|land|hold"); returns the new state."""
        if event.startswith("abort"):
            action = event.partition(":")[2] or "rtl"
            if action not in ABORT_TARGETS:
                raise TransitionError(f"unknown abort action {action!r} (rtl, land or hold)")
            target = ABORT_TARGETS[action]
            if self.state in (State.IDLE, State.LANDED):
                target = self.state  # nothing is flying: an abort changes nothing
            # failed / preempted / failsafe: the service fires an abort there only while the
            # vehicle still flies (it commands it again: the operator's word is the last)
        else:
            try:
                target = TRANSITIONS[(self.state, event)]
            except KeyError:
                raise TransitionError(
                    f"event {event!r} is not valid in state {self.state}"
                ) from None
        if target != self.state:
            log.info(
                "mission state",
                extra={
                    "drone": self.drone_id,
                    "from": str(self.state),
                    "to": str(target),
                    "event": event,
                    "reason": reason,
                },
            )
        self.state, self.reason = target, reason
        self.history.append((time.time(), target, event))
        return target

    @property
    def airborne(self) -> bool:
        return self.state in AIRBORNE
