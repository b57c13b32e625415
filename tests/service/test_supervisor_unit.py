"""The supervisor's classification rules on hand-made telemetry (no vehicle, no bus)."""

import dataclasses

from companion.autopilot.base import StatusText, Telemetry
from companion.supervisor import REACTIONS, Fault, Supervisor

FLYING = Telemetry(
    stamp=10.0,
    lat=47.0,
    lon=8.0,
    alt_rel=20.0,
    mode="GUIDED",
    armed=True,
    system_status=4,
    position_stamp=10.0,
    time_boot_ms=60_000,
    ekf_flags=831,
)


def sup_flying() -> Supervisor:
    s = Supervisor(stale_s=1.0)
    s.expect_mode("GUIDED")
    s.expect_armed(True)
    assert s.check(FLYING, True, 0.1, [], 10.0, True) == []
    return s


def kinds(found) -> list[Fault]:
    return [f.fault for f in found]


def test_every_fault_has_a_reaction():
    assert set(REACTIONS) == set(Fault)


def test_uncommanded_mode_is_external_once():
    s = sup_flying()
    tel = dataclasses.replace(FLYING, mode="LOITER", stamp=10.1, position_stamp=10.1)
    assert kinds(s.check(tel, True, 0.1, [], 10.1, True)) == [Fault.EXTERNAL_MODE]
    assert s.check(tel, True, 0.1, [], 10.15, True) == []  # one episode, one finding


def test_mode_change_with_critical_status_or_failsafe_text_is_the_autopilots():
    s = sup_flying()
    tel = dataclasses.replace(FLYING, mode="LAND", system_status=5, position_stamp=10.1)
    assert kinds(s.check(tel, True, 0.1, [], 10.1, True)) == [Fault.AUTOPILOT_FAILSAFE]
    s = sup_flying()
    text = [StatusText(1, 10.05, 2, "Radio Failsafe - Disarming")]
    tel = dataclasses.replace(FLYING, mode="RTL", position_stamp=10.1)
    found = s.check(tel, True, 0.1, text, 10.1, True)
    assert kinds(found) == [Fault.AUTOPILOT_FAILSAFE] and "Radio Failsafe" in found[0].reason


def test_our_own_commands_and_unsupervised_states_are_not_faults():
    s = sup_flying()
    s.expect_mode("RTL")  # we commanded it
    assert (
        s.check(
            dataclasses.replace(FLYING, mode="RTL", position_stamp=10.1), True, 0.1, [], 10.1, True
        )
        == []
    )
    s = sup_flying()  # returning / landed: not supervising modes
    assert (
        s.check(
            dataclasses.replace(FLYING, mode="LOITER", position_stamp=10.1),
            True,
            0.1,
            [],
            10.1,
            False,
        )
        == []
    )


def test_disarm_not_by_us():
    s = sup_flying()
    tel = dataclasses.replace(FLYING, armed=False, position_stamp=10.1)
    assert kinds(s.check(tel, True, 0.1, [], 10.1, True)) == [Fault.EXTERNAL_DISARM]


def test_heartbeat_gap_holds_judgement_until_the_boot_clock_says_reboot():
    s = sup_flying()
    for k in range(20):  # heartbeats every 0.25 s: that is the period
        s.check(
            dataclasses.replace(FLYING, position_stamp=10 + k * 0.05),
            True,
            (k % 5) * 0.05,
            [],
            10 + k * 0.05,
            True,
        )
    # 2 s silence, then a fresh autopilot: STABILIZE, disarmed (would read as a pilot's disarm)
    s.check(dataclasses.replace(FLYING, position_stamp=11.0), True, 2.0, [], 12.0, True)
    booted = dataclasses.replace(FLYING, mode="STABILIZE", armed=False, position_stamp=11.0)
    found = s.check(booted, True, 0.01, [], 12.05, True)
    assert Fault.EXTERNAL_MODE not in kinds(found) and Fault.EXTERNAL_DISARM not in kinds(found)
    assert s.reboot_suspected and s.want_streams(12.05)  # ask for the streams at once
    back = dataclasses.replace(booted, position_stamp=12.2, time_boot_ms=1500, reboots=1)
    assert kinds(s.check(back, True, 0.05, [], 12.2, True)) == [Fault.REBOOT]


def test_stale_position_with_heartbeat_asks_for_streams():
    s = sup_flying()
    found = s.check(FLYING, True, 0.1, [], 11.5, True)
    assert kinds(found) == [Fault.TELEMETRY_STALE] and s.position_stale
    assert s.want_streams(11.5) and not s.want_streams(11.6)  # paced
    s.check(dataclasses.replace(FLYING, position_stamp=11.7), True, 0.1, [], 11.7, True)
    assert not s.position_stale


def test_ekf_losing_its_position_is_reported_once():
    s = sup_flying()
    bad = dataclasses.replace(FLYING, ekf_flags=0x80 | 1, position_stamp=10.1)
    assert kinds(s.check(bad, True, 0.1, [], 10.1, True)) == [Fault.EKF_POSITION_LOST]
    assert s.check(dataclasses.replace(bad, position_stamp=10.2), True, 0.1, [], 10.2, True) == []
