"""End to end: whole simulated missions (mock autopilots over MAVLink, broker, one
companion process per drone). Slow-ish (~30-60 s each) but the real thing."""

import pytest

from companion.bus.broker import find_mosquitto
from sitl_harness.sim import SimOptions, Simulation

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]


async def fly(tmp_path, **kw):
    opts = SimOptions(out=str(tmp_path / "run"), timeout_s=240.0, plot=False, **kw)
    return await Simulation(opts).run()


async def test_mission_with_known_points_completes_and_visits_every_point(tmp_path):
    rep = await fly(tmp_path, perception=False, policy="insertion", seed=3)
    assert rep.ok, rep.text()
    assert set(map(tuple, rep.truth_cells)) <= set(map(tuple, rep.visited_cells))
    assert rep.missed == 0 and rep.false_positives == 0
    assert rep.optimum is not None and rep.cover_steps >= rep.optimum >= rep.maxmin_bound
    assert rep.waypoint_violations == 0
    assert (tmp_path / "run" / "tlogs").is_dir() and any((tmp_path / "run" / "tlogs").iterdir())
    assert rep.bus_bytes > 0
    # one start with a start time; every drone's coverage entry is in the report
    assert rep.start_in_s is not None and rep.start_in_s > 0, rep.text()
    assert sorted(rep.cover_entry_s) == sorted(rep.final_states), rep.text()
    assert rep.cover_entry_spread_s is not None and rep.cover_entry_spread_s >= 0
    assert rep.broker.startswith("mosquitto" if find_mosquitto() else "amqtt"), rep.broker


async def test_operator_abort_returns_every_drone(tmp_path):
    rep = await fly(tmp_path, perception=False, policy="insertion", seed=4, abort_at=4.0)
    assert set(rep.final_states.values()) == {"landed"}, rep.text()
    assert not rep.ok
    assert len(rep.visited_cells) < len(rep.truth_cells)  # it really was cut short


async def test_killed_companion_its_points_are_taken_by_the_others(tmp_path):
    """SIGKILL of one companion mid-mission: the others take its points; the report is not
    OK and says so from the vehicles' side (issue 14 item 10), and the orphaned vehicle's
    own GCS failsafe (set by its companion's preflight) brings it home by itself."""
    rep = await fly(tmp_path, perception=False, policy="insertion", seed=5, kill_drone_at=2.0)
    assert "d5" not in rep.final_states
    assert set(rep.final_states.values()) == {"landed"}
    assert set(map(tuple, rep.truth_cells)) <= set(map(tuple, rep.visited_cells)), rep.text()
    assert set(map(tuple, rep.truth_cells)) <= set(map(tuple, rep.entered_cells)), rep.text()
    # the truth: not OK, the dead companion named, its vehicle's own state in the report
    assert not rep.ok, rep.text()
    assert rep.companion_exit["d5"] == -9
    assert any("companion d5 died" in p and "signal 9" in p for p in rep.problems), rep.text()
    assert "d5=" in rep.text() and rep.vehicles["d5"]["source"] == "mock"
    # GCS failsafe: the vehicle whose companion died returned and landed by itself
    d5 = rep.vehicles["d5"]
    assert d5["mode"] in ("RTL", "LAND") and not d5["armed"] and d5["on_ground"], rep.text()
    assert all(not v["armed"] and v["on_ground"] for v in rep.vehicles.values()), rep.text()


@pytest.mark.parametrize("broker_kind", ["auto", "amqtt"])
async def test_broker_restart_mid_mission_still_completes(tmp_path, broker_kind):
    """The embedded broker (mosquitto when installed; amqtt, which once left a drone
    connected but deaf after its restart: the transport's liveness watchdog reconnects
    it) is restarted on its port 2 s into the coverage; every drone reconnects."""
    rep = await fly(
        tmp_path,
        perception=False,
        policy="insertion",
        seed=6,
        restart_broker_at=2.0,
        broker_kind=broker_kind,
    )
    assert rep.ok, rep.text()
    used = "mosquitto" if broker_kind == "auto" and find_mosquitto() else "amqtt"
    assert rep.broker.startswith(used), rep.broker


async def test_default_mission_finds_points_with_perception_and_visits_them(tmp_path):
    """The README's job: points discovered by detector + DAN in the rendered MJPEG frames."""
    rep = await fly(tmp_path, seed=0)
    assert rep.found_cells, rep.text()
    assert rep.missed == 0, rep.text()  # every damaged building was found ...
    assert rep.ok, rep.text()  # ... and visited, every drone landed
    assert rep.true_positives >= rep.false_positives, rep.text()
