"""The supervisor (issue 14): faults injected into a mock ArduCopter over real MAVLink,
the companion talking over a real Mosquitto broker. Each test ends with the vehicle's
own state read from the mock: 0 vehicles left armed in any fault test."""

import asyncio
import logging

import pytest

from companion.config import SafetySection
from companion.mission import State
from companion.supervisor import Fault
from tests.brokers import needs_mosquitto
from tests.service.fault_rig import SPEEDUP, FaultRig, mission_toml

pytestmark = [needs_mosquitto, pytest.mark.timeout(240)]

COVERING = (State.COVER,)


def faults_of(comp) -> list[Fault]:
    return [f.fault for _, f in comp.sup.findings]


async def fly_to_cover(rig: FaultRig) -> None:
    await rig.start()
    await rig.until(
        lambda: rig.comp.sm.state == State.COVER and rig.comp.target is not None, 90, "cover"
    )


async def released(rig: FaultRig) -> None:
    await rig.until(lambda: rig.comp._released, 20, "claims released")


async def test_nominal_mission_raises_no_finding(tmp_path):
    async with FaultRig(tmp_path) as rig:
        await rig.start()
        await rig.until(lambda: rig.comp.sm.state == State.LANDED, 120, "landed")
        assert not faults_of(rig.comp), rig.comp.sup.findings
    assert not rig.final.armed


@pytest.mark.parametrize("mode", ["LOITER", "ALT_HOLD"])
async def test_pilot_mode_switch_preempts_and_abort_is_still_obeyed(tmp_path, mode):
    async with FaultRig(tmp_path) as rig:
        await rig.add_peer()
        await fly_to_cover(rig)
        await rig.until(rig.d1_claims, 20, "the peer counts on d1")
        assert rig.faults.external_mode(mode)
        await rig.until(lambda: rig.comp.sm.state == State.PREEMPTED, 20, "preempted")
        await released(rig)
        await rig.until(lambda: not rig.d1_claims(), 10, "claims released at the peer")
        assert faults_of(rig.comp) == [Fault.EXTERNAL_MODE]
        assert mode in rig.comp.sm.reason
        assert rig.state.mode == mode  # we did not fight the pilot
        # the operator's abort is obeyed in a preempted state too: the vehicle flies, so it is commanded
        await rig.op.abort("rtl")
        await rig.until(
            lambda: rig.comp.sm.state in (State.RETURNING, State.LANDED), 20, "abort obeyed"
        )
        await rig.until(lambda: rig.comp.sm.state == State.LANDED, 90, "landed")
    assert not rig.final.armed


async def test_external_nav_land_preempts_and_the_vehicle_lands(tmp_path):
    async with FaultRig(tmp_path) as rig:
        await fly_to_cover(rig)
        assert rig.faults.external_land()
        await rig.until(lambda: rig.comp.sm.state == State.PREEMPTED, 20, "preempted")
        await released(rig)
        assert "LAND" in rig.comp.sm.reason
        await rig.until(lambda: not rig.state.armed, 90, "vehicle landed and disarmed")
        assert rig.comp.sm.state == State.PREEMPTED  # it stays what it was, with the reason
    assert not rig.final.armed


async def test_external_disarm_in_the_air_preempts(tmp_path):
    async with FaultRig(tmp_path) as rig:
        await fly_to_cover(rig)
        assert rig.faults.external_disarm(force=True)  # ArduPilot's 21196: it falls
        await rig.until(lambda: rig.comp.sm.state == State.PREEMPTED, 20, "preempted")
        await released(rig)
        assert faults_of(rig.comp)[0] == Fault.EXTERNAL_DISARM
    assert not rig.final.armed


async def test_gps_loss_failsafe_land_is_the_autopilots_failsafe(tmp_path):
    async with FaultRig(tmp_path) as rig:
        await rig.add_peer()
        await fly_to_cover(rig)
        await rig.until(rig.d1_claims, 20, "the peer counts on d1")
        rig.faults.gps_loss(600)
        await rig.until(lambda: rig.comp.sm.state == State.FAILSAFE, 30, "failsafe")
        await released(rig)
        await rig.until(lambda: not rig.d1_claims(), 10, "claims released at the peer")
        assert Fault.AUTOPILOT_FAILSAFE in faults_of(rig.comp)
        assert Fault.EXTERNAL_MODE not in faults_of(rig.comp)
        await rig.until(lambda: not rig.state.armed, 120, "landed by the failsafe")
    assert not rig.final.armed


@pytest.mark.parametrize("wall_s", [2.0, 8.0])  # shorter and longer than the 3 s heartbeat timeout
async def test_reboot_is_noticed_streams_come_back_and_it_never_resumes(tmp_path, wall_s, caplog):
    caplog.set_level(logging.INFO, logger="companion")
    async with FaultRig(tmp_path) as rig:
        await fly_to_cover(rig)
        boots = rig.state.boots
        rig.faults.reboot(wall_s * SPEEDUP)
        await rig.until(lambda: rig.comp.sm.state == State.FAILED, 40, "failed: rebooted")
        assert rig.state.boots == boots + 1
        assert "rebooted" in rig.comp.sm.reason
        assert Fault.REBOOT in faults_of(rig.comp)
        assert not {Fault.EXTERNAL_MODE, Fault.EXTERNAL_DISARM} & set(faults_of(rig.comp))
        await released(rig)
        # streams asked for again: fresh positions with the new boot's clock, home read again
        tel0 = rig.comp.ap.telemetry
        await rig.until(
            lambda: (
                rig.comp.ap.telemetry.position_stamp > tel0.position_stamp
                and rig.comp.ap.telemetry.home is not None
            ),
            20,
            "telemetry back",
        )
        assert rig.comp.ap.telemetry.time_boot_ms < rig.state.time_boot_s * 1000 + 5000
        # never resumes on its own: a while later still on the ground, disarmed, failed
        sim0 = rig.swarm.sim_time()
        await rig.until(lambda: rig.swarm.sim_time() > sim0 + 20, 30, "20 simulated seconds")
        assert not rig.state.armed and rig.comp.sm.state == State.FAILED
    failed_cmds = [r for r in caplog.records if r.getMessage() == "autopilot command failed"]
    assert len(failed_cmds) <= 2, [r.__dict__.get("error") for r in failed_cmds]
    assert not rig.final.armed


async def test_cold_autopilot_arms_when_armable_and_flies(tmp_path, caplog):
    """Item 1: a cold ArduCopter (home ~18 s, armable ~40 s after boot) and a start at once."""
    caplog.set_level(logging.INFO, logger="companion")
    async with FaultRig(tmp_path, warmup=True) as rig:
        assert not rig.state.armable
        await rig.start()
        await rig.until(lambda: rig.comp.sm.state == State.PREFLIGHT, 20, "preflight")
        await rig.until(lambda: "waiting for" in rig.comp.note, 20, "preflight note")
        await rig.until(lambda: rig.state.armed, 120, "armed")
        assert (
            rig.state.time_boot_s >= rig.swarm.vehicles[0].warmup.ready_s
        )  # not before it was armable
        await rig.until(lambda: rig.comp.sm.state == State.LANDED, 150, "mission flown")
        assert rig.comp.cover.visited_by_me
    notes = [r.__dict__.get("note", "") for r in caplog.records if r.getMessage() == "preflight"]
    assert any("home" in n for n in notes) and any("EKF" in n for n in notes), notes
    assert not rig.final.armed


async def test_cold_autopilot_preflight_timeout_fails_with_the_reason(tmp_path):
    async with FaultRig(
        tmp_path, warmup=True, safety=SafetySection(preflight_timeout_s=2.0)
    ) as rig:
        await rig.start()
        await rig.until(lambda: rig.comp.sm.state == State.FAILED, 30, "failed")
        assert "not ready after 2 s" in rig.comp.sm.reason
        assert not rig.state.armed
    assert not rig.final.armed


async def test_dead_companion_its_vehicle_returns_by_itself(tmp_path):
    """Item 3: the GCS failsafe is set at preflight to watch the companion's heartbeats."""
    async with FaultRig(tmp_path, safety=SafetySection(gcs_failsafe_timeout_s=10.0)) as rig:
        v = rig.swarm.vehicles[0]
        assert v.params["FS_GCS_ENABLE"] == 0  # ArduPilot's default: no GCS failsafe
        await fly_to_cover(rig)
        assert (
            v.params["FS_GCS_ENABLE"] == 1
            and v.params["SYSID_MYGCS"] == rig.comp.ap.link.source_system
        )
        assert v.params["FS_GCS_TIMEOUT"] == 10.0
        await rig.kill()
        await rig.until(lambda: rig.state.mode == "RTL", 30, "vehicle RTL by its own failsafe")
        await rig.until(lambda: not rig.state.armed and rig.state.landed, 120, "landed")
    assert not rig.final.armed


async def test_gcs_failsafe_require_refuses_an_unguarded_vehicle(tmp_path):
    async with FaultRig(tmp_path, safety=SafetySection(gcs_failsafe="require")) as rig:
        await rig.start()
        await rig.until(lambda: rig.comp.sm.state == State.FAILED, 30, "failed")
        assert "FS_GCS_ENABLE is 0" in rig.comp.sm.reason and not rig.state.armed
    assert not rig.final.armed


async def test_two_missions_in_a_row_on_one_companion(tmp_path):
    """Item 6: the second starts from a clean planner and map and is flown too."""
    async with FaultRig(tmp_path, mission=mission_toml(grid=4, points=((1.5, 1.5),))) as rig:
        await rig.start()
        await rig.until(lambda: rig.comp.sm.state == State.LANDED, 120, "first mission")
        first = list(rig.comp.cover.visited_by_me)
        assert first and not rig.comp.smap.unvisited()
        await rig.until(lambda: not rig.state.armed, 30, "disarmed")
        await rig.start()
        await rig.until(lambda: rig.comp.sm.state == State.COVER, 60, "second mission airborne")
        assert (
            rig.comp.smap.unvisited() and not rig.comp._released
        )  # fresh map, claims its points again
        await rig.until(lambda: rig.comp.sm.state == State.LANDED, 120, "second mission")
        assert sorted(rig.comp.cover.visited_by_me) == sorted(first)
        assert [e for _, _, e in rig.comp.sm.history].count("landed") == 2
    assert not rig.final.armed


async def test_takeoff_the_link_refuses_becomes_a_failed_state(tmp_path):
    """Item 7: no task dies unnoticed; the vehicle is disarmed again."""
    from companion.service import Companion

    class High(Companion):
        @property
        def altitude(self):
            return 6000.0

    async with FaultRig(tmp_path, companion_cls=High) as rig:
        await rig.start()
        await rig.until(lambda: rig.comp.sm.state == State.FAILED, 60, "failed")
        assert "6000" in rig.comp.sm.reason
        await rig.until(lambda: not rig.state.armed, 20, "disarmed again")
        assert rig.comp.exit_code == 0 and not rig.task.done()  # the service lives on
    assert not rig.final.armed


async def test_mission_speed_is_commanded_not_wpnav_speed(tmp_path):
    """Item 9: default WPNAV_SPEED (10 m/s); the mission says cover 5 m/s."""
    async with FaultRig(tmp_path) as rig:
        assert rig.swarm.vehicles[0].params["WPNAV_SPEED"] == 1000
        await rig.start()
        speeds = []
        while rig.comp.sm.state not in (State.RETURNING, State.LANDED) and len(speeds) < 100:
            st = rig.state
            if rig.comp.sm.state == State.COVER and rig.comp._speed_sent == 5.0:
                speeds.append((st.vn**2 + st.ve**2) ** 0.5)
            await asyncio.sleep(0.05)
        assert len(speeds) > 20
        settled = speeds[10:]  # the deceleration from the transit speed
        assert max(settled) <= 5.0 * 1.05, max(settled)
        assert max(settled) >= 4.0  # it did fly at the cover speed
    assert not rig.final.armed


async def test_goto_that_keeps_failing_is_retried_with_backoff_then_aborted(tmp_path):
    from companion.autopilot import CommandTimeout

    async with FaultRig(tmp_path) as rig:
        await rig.start()
        await rig.until(lambda: rig.comp.sm.state in (State.TAKEOFF, State.COVER), 60, "takeoff")
        calls = []

        async def refuse(*args):
            calls.append(args)
            raise CommandTimeout("goto (SET_POSITION_TARGET_GLOBAL_INT echo)", 4, 1.0)

        rig.comp.ap.goto = refuse
        await rig.until(lambda: rig.comp.sm.state == State.RETURNING, 90, "aborted")
        assert len(calls) == rig.comp.cfg.safety.command_failures
        assert "goto failed 5 times" in rig.comp.sm.reason
        assert Fault.COMMAND_FAILING in faults_of(rig.comp)
        await rig.until(lambda: rig.comp.sm.state == State.LANDED, 90, "landed")
        assert len(calls) == rig.comp.cfg.safety.command_failures  # and never again
    assert not rig.final.armed


async def test_abort_during_a_cold_preflight_never_arms(tmp_path):
    async with FaultRig(tmp_path, warmup=True) as rig:
        await rig.start()
        await rig.until(lambda: "waiting for" in rig.comp.note, 20, "preflight waiting")
        await rig.op.abort("rtl")
        await rig.until(lambda: rig.comp.sm.state == State.LANDED, 20, "landed (never flew)")
        sim0 = rig.swarm.sim_time()
        await rig.until(lambda: rig.swarm.sim_time() > max(sim0, 45.0), 30, "past the warm-up")
        assert not rig.state.armed and rig.comp.sm.state == State.LANDED
    assert not rig.final.armed


async def test_link_drop_releases_then_the_gcs_failsafe_rtl_is_seen_as_the_autopilots(tmp_path):
    """Telemetry lost -> the link-loss path releases; the vehicle's GCS failsafe (set at
    preflight) brings it home meanwhile; back, the companion says failsafe, not resuming."""
    safety = SafetySection(gcs_failsafe_timeout_s=10.0)
    async with FaultRig(tmp_path, safety=safety) as rig:
        await fly_to_cover(rig)
        rig.faults.link_drop(8.0 * SPEEDUP)
        await released(rig)
        assert rig.comp.sm.state == State.COVER  # released, the vehicle not yet judged
        await rig.until(lambda: rig.state.mode == "RTL", 30, "the vehicle's own GCS failsafe")
        await rig.until(
            lambda: rig.comp.sm.state == State.FAILSAFE, 30, "failsafe once the link is back"
        )
        assert Fault.EXTERNAL_MODE not in faults_of(rig.comp)
        await rig.until(lambda: not rig.state.armed, 120, "landed by the failsafe")
    assert not rig.final.armed
