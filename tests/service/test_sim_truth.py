"""The simulation tells the truth (issue 14, "a truthful sim"; issue 17's simulation part).

Fast tests first (no flight): the mission and configs built as objects, a rotated area,
the physical-visit rule, the report written when the simulation fails. Then whole
simulated missions (slow): a full output disk, a cold autopilot, real-autopilot
endpoints through the relay.
"""

import asyncio
import json
import math
import os
from pathlib import Path

import pytest

from sitl_harness.sim import SimOptions, Simulation
from sitl_harness.vehicles import VehicleView, cells_entered, vehicle_problem


def built(tmp_path, **kw) -> Simulation:
    sim = Simulation(SimOptions(out=str(tmp_path / "run"), plot=False, **kw))
    sim.build()
    return sim


# ---------------------------------------------------------------- objects, not f-strings
@pytest.mark.parametrize("rotation", [0.0, 30.0, -115.0])
def test_rotated_mission_places_points_and_drones(tmp_path, rotation):
    sim = built(tmp_path, perception=False, seed=3, rotation=rotation)
    m = sim.make_mission([])
    g = m.grid()
    assert (g.rows, g.cols, g.rotation_deg) == (10, 10, rotation)
    assert not g.nogo.any()  # the area is the grid, rotated with it
    # known points: each in the cell of the damaged building it stands for
    assert sim.truth and m.interest_cells() == sim.truth
    for b_cell, _ in sim.damaged:
        assert b_cell in sim.truth
    # launch points: along the grid's southern edge, half a cell outside, spread over its width
    xy = [g.to_grid_xy(lat, lon) for lat, lon, _ in sim.launch_points()]
    for k, (x, y) in enumerate(xy):
        assert float(y) / g.cell_size == pytest.approx(-0.5, abs=1e-3)
        assert float(x) / g.cell_size == pytest.approx(2 * k + 1, abs=1e-3)
    hx, hy = g.to_grid_xy(m.home.lat, m.home.lon)
    assert (float(hx) / g.cell_size, float(hy) / g.cell_size) == pytest.approx(
        (5.0, -0.5), abs=1e-3
    )
    # the text sent to the drones is the mission's own serialisation, read back the same
    from geo.mission import loads_mission

    again = loads_mission(m.to_toml())
    assert again.to_toml() == m.to_toml() and again.interest_cells() == sim.truth


def test_drone_config_is_a_service_config_written_by_its_serialiser(tmp_path):
    from companion.config import parse_config

    sim = built(tmp_path, perception=False, policy="insertion", speedup=8.0)
    sim.out.mkdir(parents=True)
    path = sim.write_configs(["udpout:127.0.0.1:14550"] * sim.o.drones, "127.0.0.1", 1883)[0]
    cfg = parse_config(path.read_text(), label=path.name)
    want = sim.drone_config(0, "udpout:127.0.0.1:14550", "127.0.0.1", 1883)
    assert cfg == want
    assert cfg.planner.policy == "insertion" and cfg.planner.tick_s == 0.062
    assert cfg.bus.mission == "sim-0" and cfg.autopilot.connect_timeout == 30.0


# ---------------------------------------------------------------- the physical-visit rule
def test_cells_entered_follows_the_track_between_samples(tmp_path):
    g = built(tmp_path, perception=False).grid
    lat0, lon0 = g.from_grid_xy(0.5 * g.cell_size, 0.5 * g.cell_size)
    lat1, lon1 = g.from_grid_xy(4.5 * g.cell_size, 0.5 * g.cell_size)
    fast = [(0.0, float(lat0), float(lon0), 30.0), (1.0, float(lat1), float(lon1), 30.0)]
    assert cells_entered(g, fast) == {(0, c) for c in range(5)}  # two samples, five cells
    on_ground = [(t, la, lo, 0.2) for t, la, lo, _ in fast]
    assert cells_entered(g, on_ground) == set()  # taxiing is not flying over a point
    assert cells_entered(g, []) == set()


def test_vehicle_problem_is_the_autopilots_state():
    assert (
        vehicle_problem(
            VehicleView("mock", 1.0, 2.0, 0.0, armed=False, mode="LAND", landed=True, age_s=0.0)
        )
        is None
    )
    flying = VehicleView("mock", 1.0, 2.0, 36.0, armed=True, mode="GUIDED", landed=False, age_s=0.0)
    assert vehicle_problem(flying) == "armed in GUIDED at 36.0 m"
    assert "no telemetry" in vehicle_problem(VehicleView("telemetry"))
    stale = VehicleView("telemetry", 1.0, 2.0, 0.0, armed=False, mode="LAND", age_s=30.0)
    assert "telemetry lost" in vehicle_problem(stale)


# ---------------------------------------------------------------- the report is always written
async def test_a_crash_of_the_sim_still_writes_the_report(tmp_path, monkeypatch):
    async def broken_broker(self):
        raise RuntimeError("injected: broker would not start")

    monkeypatch.setattr(Simulation, "start_broker", broken_broker)
    sim = Simulation(SimOptions(out=str(tmp_path / "run"), perception=False, plot=False))
    rep = await sim.run()
    assert not rep.ok and "injected: broker would not start" in rep.error
    assert rep.reason.startswith("simulation error")
    on_disk = json.loads((tmp_path / "run" / "report.json").read_text())
    assert on_disk["ok"] is False and "injected" in on_disk["error"]
    assert set(on_disk["vehicles"]) == {
        f"d{i}" for i in range(1, 6)
    }  # read before the mock stopped
    assert "RuntimeError" in (tmp_path / "run" / "sim-error.txt").read_text()
    assert sim.swarm is not None and sim.swarm._closed  # everything stopped


async def test_a_report_that_cannot_be_written_is_one_error_line(tmp_path, monkeypatch):
    import errno

    import sitl_harness.sim as simmod

    real = simmod._write_text

    def full_disk(path, text):
        if Path(path).name == "report.json":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        real(path, text)

    async def broken_broker(self):
        raise RuntimeError("stop early")

    monkeypatch.setattr(simmod, "_write_text", full_disk)
    monkeypatch.setattr(Simulation, "start_broker", broken_broker)
    rep = await Simulation(
        SimOptions(out=str(tmp_path / "run"), perception=False, plot=False)
    ).run()
    assert rep.write_error.endswith("report.json: No space left on device")
    assert "\n" not in rep.write_error and "error: cannot write" in rep.text()


# ---------------------------------------------------------------- whole missions (slow)
@pytest.mark.slow
@pytest.mark.timeout(300)
async def test_full_output_disk_the_sim_ends_with_its_report(tmp_path):
    """Every tlog and report.json on a full disk (/dev/full: ENOSPC on every write): the
    vehicles keep flying, the mission completes, and the report says what was lost."""
    out = tmp_path / "run"
    (out / "tlogs").mkdir(parents=True)
    for i in range(1, 4):
        (out / "tlogs" / f"vehicle_{i}.tlog").symlink_to("/dev/full")
    (out / "report.json").symlink_to("/dev/full")
    sim = Simulation(
        SimOptions(
            out=str(out),
            drones=3,
            perception=False,
            policy="insertion",
            seed=3,
            speedup=8.0,
            timeout_s=200.0,
            plot=True,
        )
    )
    rep = await sim.run()
    assert rep.ok, rep.text()  # the flight itself was fine ...
    assert "No space left on device" in rep.write_error  # ... its report.json was not written ...
    assert any("3 tlog(s) could not be written" in w for w in rep.warnings), rep.text()
    assert (out / "trajectories.png").stat().st_size > 0  # ... what could be written was
    assert (
        sum(sim.swarm.counters(i).tlog_errors for i in range(3)) == 3
    )  # one line per tlog, not 38,000


@pytest.mark.slow
@pytest.mark.timeout(300)
async def test_cold_autopilots_the_sim_waits_for_armable_and_completes(tmp_path):
    """ArduCopter 4.7's warm-up (home ~18 s, armable ~40 s after boot): started at t = 0,
    the mission still completes; the sim started it when the autopilots allowed."""
    rep = await Simulation(
        SimOptions(
            out=str(tmp_path / "run"),
            cold=True,
            perception=False,
            policy="insertion",
            seed=3,
            speedup=16.0,
            timeout_s=200.0,
            plot=False,
        )
    ).run()
    assert rep.ok, rep.text()
    assert rep.armable_after_s is not None and rep.armable_after_s >= 40.0, rep.armable_after_s


@pytest.mark.slow
@pytest.mark.timeout(300)
async def test_real_autopilot_endpoints_tracks_tlogs_and_verdict_from_telemetry(tmp_path):
    """`sim --autopilot URL` (here: a mock started outside the sim, over TCP as SITL is):
    the relay reads the telemetry itself, so tracks, tlogs, the plot and the verdict do
    not depend on the companions; the camera is rendered from that telemetry."""
    from sitl_harness.mock_autopilot import MockSwarm

    swarm = MockSwarm(
        3, (47.397742, 8.545594, 488.0), speedup=8.0, spacing_m=10.0, params={"WPNAV_SPEED": 500.0}
    ).start()
    try:
        urls = [swarm.endpoint(i, "tcp") for i in range(3)]
        sim = Simulation(
            SimOptions(
                out=str(tmp_path / "run"),
                drones=3,
                autopilots=urls,
                perception=False,
                policy="insertion",
                seed=3,
                speedup=8.0,
                timeout_s=200.0,
                plot=True,
            )
        )
        rep = await sim.run()
        truth = [swarm.state(i) for i in range(3)]
    finally:
        swarm.stop()
    assert rep.ok, rep.text()
    assert all(v["source"] == "telemetry" for v in rep.vehicles.values())
    assert all(not st.armed and st.landed for st in truth)  # the telemetry told the truth
    assert set(map(tuple, rep.found_cells)) <= set(map(tuple, rep.entered_cells))
    for d in ("d1", "d2", "d3"):
        assert len(sim.tracks[d]) > 50
        assert (tmp_path / "run" / "tlogs" / f"{d}.tlog").stat().st_size > 10_000
    assert (tmp_path / "run" / "trajectories.png").stat().st_size > 10_000
    assert not math.isnan(sim.views()["d1"].lat)


async def test_camera_is_rendered_from_the_relays_telemetry(tmp_path):
    """Perception stays available with real autopilots: the frames come from the pose the
    relay reads (no mock truth needed)."""
    from sitl_harness.mock_autopilot import MockSwarm

    swarm = MockSwarm(1, (47.397742, 8.545594, 488.0)).start()
    sim = Simulation(
        SimOptions(
            out=str(tmp_path / "run"),
            drones=1,
            autopilots=[swarm.endpoint(0, "tcp")],
            plot=False,
            grid=4,
        )
    )
    try:
        sim.out.mkdir(parents=True)
        await sim.start_relays()
        sim.build()
        [url] = sim.start_cameras()
        jpeg = await asyncio.to_thread(sim.cameras[0].wait_jpeg, 10.0)
        assert url.startswith("http://") and jpeg and jpeg[:2] == b"\xff\xd8"
    finally:
        for cam in sim.cameras:
            cam.stop()
        for r in sim.relays:
            r.stop()
        swarm.stop()
