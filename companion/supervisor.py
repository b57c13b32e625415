"""The vehicle and mission supervisor: what the vehicle reports, against what the mission
expects, in every phase.

The service tells the supervisor what it commanded (``expect_mode``, ``expect_armed``);
20 times a second the supervisor compares that with the vehicle's own reports (HEARTBEAT
mode / armed / system_status, EXTENDED_SYS_STATE, the position's age, time_boot_ms,
STATUSTEXT, EKF_STATUS_REPORT) and returns what it found as :class:`Finding` s. What the
service does about each kind is one row of :data:`REACTIONS` (docs/safety.md, "Fault
matrix", is the same table in words); the service applies a row in one place
(``Companion._react``), so there are no scattered checks.

Classification rules (the order matters; the first that applies wins):

1. ``reboot``: time_boot_ms went backwards (Telemetry.reboots grew). While a reboot is
   only suspected (a heartbeat gap, or the position went stale: a rebooted ArduPilot
   streams nothing but HEARTBEAT until asked again), judgements about the mode and the
   armed state are held back for up to ``REBOOT_SUSPECT_S``, because a freshly booted
   autopilot reports STABILIZE, disarmed, which would otherwise read as a pilot taking over.
2. ``autopilot_failsafe``: a mode we did not command, or a disarm, while the autopilot
   says it is in a failsafe: system_status CRITICAL/EMERGENCY in the same HEARTBEAT
   (ArduCopter reports CRITICAL in every failsafe), or a STATUSTEXT with "failsafe" in the
   last ``FAILSAFE_TEXT_S``, or an RTL/LAND within ``LINK_FAILSAFE_S`` of a lost link (the
   GCS failsafe's, whose STATUSTEXT was lost with the link).
3. ``external_mode`` / ``external_disarm``: the same without failsafe evidence: a pilot's
   switch, another ground station's command (NAV_LAND, a disarm).
4. ``telemetry_stale``: the position is older than ``stale_s`` with the heartbeat still
   there (streams lost, e.g. after a reboot): the streams are asked for again, and the
   service's link-loss path runs on it as on a lost heartbeat.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass
from enum import StrEnum

from pymavlink.dialects.v20 import ardupilotmega as mavlink

log = logging.getLogger("companion.supervisor")

MAV_STATE_CRITICAL = mavlink.MAV_STATE_CRITICAL
MAV_STATE_EMERGENCY = mavlink.MAV_STATE_EMERGENCY
# EKF_STATUS_REPORT flags a GUIDED flight needs (ArduPilot's EKF_POS_HORIZ_ABS and
# EKF_PRED_POS_HORIZ_ABS: a horizontal position estimate, and one predicted for arming)
EKF_POS_HORIZ_ABS = mavlink.EKF_POS_HORIZ_ABS
EKF_PRED_POS_HORIZ_ABS = mavlink.EKF_PRED_POS_HORIZ_ABS
FAILSAFE_TEXT_S = 5.0  # a "failsafe" STATUSTEXT this recent explains an uncommanded mode change
REBOOT_SUSPECT_S = (
    3.0  # hold mode/armed judgements this long after a heartbeat gap or stale position
)
MIN_GAP_S = 0.3  # a heartbeat gap shorter than this is never a reboot
GAP_FACTOR = 1.8  # ... and one shorter than this many heartbeat periods neither
LINK_FAILSAFE_S = (
    30.0  # an RTL/LAND we did not command this soon after a link loss: the GCS failsafe's
)
STREAM_RETRY_S = 2.0  # re-request the streams at most this often while the position is stale


class Fault(StrEnum):
    EXTERNAL_MODE = "external_mode"
    EXTERNAL_DISARM = "external_disarm"
    AUTOPILOT_FAILSAFE = "autopilot_failsafe"
    REBOOT = "reboot"
    TELEMETRY_STALE = "telemetry_stale"
    LINK_LOST = "link_lost"
    EKF_POSITION_LOST = "ekf_position_lost"
    SPEED_NOT_OBEYED = "speed_not_obeyed"
    COMMAND_FAILING = "command_failing"


@dataclass(frozen=True)
class Reaction:
    """What the service does about one kind of finding."""

    release: bool  # leave the coverage: bus goodbye, peers take this drone's points
    stop_commanding: bool  # send the vehicle nothing more (someone else has it)
    event: str | None  # mission state machine event ("preempt", "failsafe", "fail", "abort"...)
    request_streams: bool  # ask for the telemetry streams and home again
    text: str  # the docs' words


# The table. docs/safety.md "Fault matrix" says the same in prose, with measured times.
REACTIONS: dict[Fault, Reaction] = {
    Fault.EXTERNAL_MODE: Reaction(
        True,
        True,
        "preempt",
        False,
        "someone else took the vehicle: stop commanding it, release, state preempted",
    ),
    Fault.EXTERNAL_DISARM: Reaction(
        True,
        True,
        "preempt",
        False,
        "disarmed by someone else: stop commanding it, release, state preempted",
    ),
    Fault.AUTOPILOT_FAILSAFE: Reaction(
        True, True, "failsafe", False, "the autopilot's failsafe flies it: release, state failsafe"
    ),
    Fault.REBOOT: Reaction(
        True,
        True,
        "fail",
        True,
        "autopilot rebooted: streams and home asked again, release, state failed; never resumes",
    ),
    Fault.TELEMETRY_STALE: Reaction(
        False,
        False,
        None,
        True,
        "position stale: streams asked again; the link-loss path releases after "
        "safety.autopilot_timeout_s",
    ),
    Fault.LINK_LOST: Reaction(
        True,
        False,
        None,
        False,
        "heartbeat lost for safety.autopilot_timeout_s: release; rejoin when it is back",
    ),
    Fault.EKF_POSITION_LOST: Reaction(
        False,
        False,
        None,
        False,
        "reported (status, one log line); the autopilot's EKF failsafe acts",
    ),
    Fault.SPEED_NOT_OBEYED: Reaction(
        False,
        False,
        None,
        False,
        "ground speed above the commanded speed: DO_CHANGE_SPEED sent again",
    ),
    Fault.COMMAND_FAILING: Reaction(
        True,
        False,
        "abort",
        False,
        "bounded retries with backoff, then the abort action with the reason",
    ),
}


@dataclass(frozen=True)
class Finding:
    fault: Fault
    reason: str


class Supervisor:
    """Compares the vehicle's reports with what the service expects; see the module doc.

    ``check(tel, link_ok, heartbeat_age, texts, now, supervising)`` returns the new
    findings (each episode once). ``supervising`` is True while the service commands the
    vehicle (takeoff, cover, holding): only then are mode changes and disarms someone else's.
    """

    def __init__(
        self,
        failsafe_modes: frozenset[str] = frozenset(
            {"LAND", "RTL", "SMART_RTL", "BRAKE", "AUTO_RTL"}
        ),
        stale_s: float = 1.0,
    ) -> None:
        self.failsafe_modes = failsafe_modes  # modes an autopilot's failsafe flies in
        self.stale_s = stale_s
        self.expected_mode: str | None = None
        self.expected_armed: bool | None = None
        self.reboots_seen = 0
        self.last_failsafe_text: tuple[float, str] | None = None
        self._text_seq = 0
        self._last_heartbeat_age = 0.0
        self._hb_period = 1.0  # smoothed interval between the vehicle's heartbeats
        self._suspect_until = -math.inf
        self._suspect_reason = ""
        self._stale_since: float | None = None
        self._link_lost_at = -math.inf
        self._streams_asked = -math.inf
        self._streams_now = False
        self._ekf_bad = False
        self._active: set[Fault] = set()  # episodes reported and not over yet
        self.findings: deque[tuple[float, Finding]] = deque(
            maxlen=1000
        )  # (monotonic, finding), for tests

    # ------------------------------------------------------------------ expectations
    def expect_mode(self, mode: str | None) -> None:
        """The mode the service just commanded (None: no expectation)."""
        self.expected_mode = mode
        self._active.discard(Fault.EXTERNAL_MODE)

    def expect_armed(self, armed: bool | None) -> None:
        self.expected_armed = armed
        self._active.discard(Fault.EXTERNAL_DISARM)

    def reset(self, reboots: int) -> None:
        """A new mission: forget the previous one's expectations and episodes."""
        self.expected_mode = self.expected_armed = None
        self.reboots_seen = reboots
        self._active.clear()

    _now = 0.0

    @property
    def reboot_suspected(self) -> bool:
        return self._now < self._suspect_until

    @property
    def position_stale(self) -> bool:
        return self._stale_since is not None

    # ------------------------------------------------------------------ observation
    def heartbeat_gap(self, heartbeat_age: float, now: float) -> bool:
        """Track the heartbeat period; True when the last gap was a suspicious one."""
        age, prev = heartbeat_age, self._last_heartbeat_age
        self._last_heartbeat_age = age
        if not math.isfinite(age) or age >= prev:
            return False
        # a heartbeat arrived since the last check: prev was (about) the gap before it
        gap = prev
        suspicious = gap > max(MIN_GAP_S, GAP_FACTOR * self._hb_period)
        if not suspicious:
            self._hb_period = 0.8 * self._hb_period + 0.2 * max(gap, 0.01)
        return suspicious

    def check(
        self, tel, link_ok: bool, heartbeat_age: float, texts, now: float, supervising: bool
    ) -> list[Finding]:
        self._now = now
        out: list[Finding] = []
        self._read_texts(texts)
        if not link_ok:  # the link-loss path (the service) owns this; judge nothing on old data
            self._last_heartbeat_age = heartbeat_age
            self._link_lost_at = now
            self._suspect(now, "heartbeat lost")
            return out
        if self.heartbeat_gap(heartbeat_age, now):
            self._suspect(now, "heartbeat gap")
            self._streams_now = (
                True  # back after a silence: a rebooted autopilot streams nothing unasked
            )
        # position freshness
        age = now - tel.position_stamp if tel.position_stamp else math.inf
        if tel.has_position and age > self.stale_s:
            if self._stale_since is None:
                self._stale_since = now
                self._suspect(now, "position stale")
                out += self._new(
                    Fault.TELEMETRY_STALE, f"no position for {age:.1f} s with the heartbeat there"
                )
        elif self._stale_since is not None and age <= self.stale_s:
            self._stale_since = None
            self._active.discard(Fault.TELEMETRY_STALE)
        # reboot
        if tel.reboots > self.reboots_seen:
            self.reboots_seen = tel.reboots
            self._suspect_until = -math.inf
            self._active.discard(Fault.REBOOT)
            out += self._new(
                Fault.REBOOT,
                f"autopilot rebooted (time_boot_ms went back to {tel.time_boot_ms} ms)",
            )
            return out
        if self.reboot_suspected or not supervising:
            return out
        # mode and armed state against what we commanded
        critical = tel.system_status in (MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY)
        fs_text = (
            self.last_failsafe_text
            if self.last_failsafe_text and now - self.last_failsafe_text[0] <= FAILSAFE_TEXT_S
            else None
        )
        evidence = f'"{fs_text[1]}"' if fs_text else ("system_status CRITICAL" if critical else "")
        if (
            not evidence
            and tel.mode in self.failsafe_modes
            and now - self._link_lost_at <= LINK_FAILSAFE_S
        ):
            evidence = (
                f"after the link was lost {now - self._link_lost_at:.0f} s ago: its GCS failsafe"
            )
        if (
            self.expected_mode is not None
            and tel.mode != self.expected_mode
            and tel.mode != "UNKNOWN"
        ):
            if evidence:
                out += self._new(
                    Fault.AUTOPILOT_FAILSAFE, f"autopilot failsafe: mode {tel.mode} ({evidence})"
                )
            else:
                out += self._new(
                    Fault.EXTERNAL_MODE,
                    f"mode changed to {tel.mode}, not by us (expected {self.expected_mode})",
                )
        elif self.expected_armed and not tel.armed:
            if evidence:
                out += self._new(
                    Fault.AUTOPILOT_FAILSAFE, f"autopilot failsafe: disarmed ({evidence})"
                )
            else:
                out += self._new(Fault.EXTERNAL_DISARM, "disarmed, not by us")
        # EKF: report only (the autopilot's EKF failsafe acts on it)
        if tel.ekf_flags is not None:
            bad = not tel.ekf_flags & EKF_POS_HORIZ_ABS
            if bad and not self._ekf_bad:
                out += self._new(
                    Fault.EKF_POSITION_LOST,
                    f"EKF reports no horizontal position (flags 0x{tel.ekf_flags:x})",
                )
            elif not bad:
                self._active.discard(Fault.EKF_POSITION_LOST)
            self._ekf_bad = bad
        return out

    def want_streams(self, now: float) -> bool:
        """True when the streams should be asked for again now: right after a heartbeat gap,
        and while the position is stale (paced)."""
        if self._streams_now:
            self._streams_now = False
        elif self._stale_since is None or now - self._streams_asked < STREAM_RETRY_S:
            return False
        self._streams_asked = now
        return True

    def note(self, fault: Fault, reason: str) -> Finding | None:
        """A finding the service made itself (a command that keeps failing, the speed)."""
        found = self._new(fault, reason)
        return found[0] if found else None

    def clear(self, fault: Fault) -> None:
        self._active.discard(fault)

    # ------------------------------------------------------------------ helpers
    def _suspect(self, now: float, why: str) -> None:
        if not self.reboot_suspected:
            log.info("reboot suspected: holding mode judgements", extra={"why": why})
        self._suspect_until = now + REBOOT_SUSPECT_S
        self._suspect_reason = why

    def _read_texts(self, texts) -> None:
        for t in texts:
            if t.seq <= self._text_seq:
                continue
            self._text_seq = t.seq
            low = t.text.lower()
            if "failsafe" in low and "cleared" not in low:
                self.last_failsafe_text = (t.stamp, t.text)

    def _new(self, fault: Fault, reason: str) -> list[Finding]:
        if fault in self._active:
            return []
        self._active.add(fault)
        f = Finding(fault, reason)
        self.findings.append((self._now, f))
        return [f]


def is_prearm_text(text: str) -> bool:
    """An ArduPilot/PX4 pre-arm message ("PreArm: ...", "Arm: ...", PX4 "Preflight Fail: ...")."""
    low = text.lower()
    return low.startswith(("prearm", "arm:", "preflight fail")) or "pre-arm" in low
