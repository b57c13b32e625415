"""The simulated vehicles keep real time under the companions' load (issue 16, 50+ drones):
every companion runs `companion_nice` nice levels below the simulation (its process and,
with Linux's autogroup scheduling, its session's autogroup), so the mock autopilots, the
broker and the operator are not starved by 50-100 companions on a small machine."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from sitl_harness.errors import HarnessError
from sitl_harness.sim import (
    SimOptions,
    Simulation,
    _autogroup_nice,
    companion_nice_for,
    lower_priority,
)


def nice_of(pid: int) -> int:
    """Field 19 of /proc/<pid>/stat: the process's nice value."""
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])


def sleeper() -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", "import time; time.sleep(30)"], start_new_session=True
    )


def test_lower_priority_lowers_the_process_and_its_sessions_autogroup():
    own, own_group = os.getpriority(os.PRIO_PROCESS, 0), _autogroup_nice()
    child = sleeper()
    try:
        assert lower_priority(child.pid, 3) is None
        assert nice_of(child.pid) == min(19, own + 3)
        if own_group is not None:  # a kernel with autogroup scheduling (Linux's default)
            assert _autogroup_nice(child.pid) == min(19, own_group + 3)
    finally:
        child.kill()
        child.wait()


def test_lower_priority_zero_changes_nothing_and_a_gone_process_is_one_line():
    child = sleeper()
    try:
        before = (nice_of(child.pid), _autogroup_nice(child.pid))
        assert lower_priority(child.pid, 0) is None
        assert (nice_of(child.pid), _autogroup_nice(child.pid)) == before
    finally:
        child.kill()
        child.wait()
    problem = lower_priority(child.pid, 5)  # reaped: no such process
    assert problem is not None and str(child.pid) in problem and "\n" not in problem


def test_companion_nice_grows_with_the_swarm_and_leaves_the_default_sim_alone():
    nice = [companion_nice_for(n) for n in range(1, 251)]
    assert nice[:5] == [0] * 5  # the 5-drone default: the same priority as before
    assert (nice[49], nice[99]) == (10, 13)  # 50 and 100 drones
    assert nice == sorted(nice) and max(nice) <= 19


def test_the_sim_uses_the_rule_unless_told(tmp_path):
    auto = Simulation(SimOptions(out=str(tmp_path / "a"), drones=50, grid=2, damaged=1))
    auto.build()
    told = Simulation(SimOptions(out=str(tmp_path / "b"), companion_nice=0, grid=2, damaged=1))
    told.build()
    assert (auto.companion_nice, told.companion_nice) == (10, 0)


@pytest.mark.parametrize("bad", [-1, 20, 2.5])
def test_companion_nice_out_of_range_is_a_harness_error(tmp_path, bad):
    sim = Simulation(SimOptions(out=str(tmp_path / "run"), companion_nice=bad))
    with pytest.raises(HarnessError, match="companion_nice"):
        sim.build()


@pytest.mark.slow
@pytest.mark.timeout(200)
async def test_companions_fly_below_the_simulations_priority_and_land(tmp_path):
    """A whole mission (2 drones, known points) with the companions told to run 4 nice
    levels below the simulation: they did, and every vehicle is disarmed on the ground
    with every point entered."""
    seen: dict[str, tuple[int, int | None]] = {}
    sim = Simulation(
        SimOptions(
            out=str(tmp_path / "run"),
            drones=2,
            grid=6,
            damaged=2,
            perception=False,
            policy="insertion",
            seed=3,
            speedup=8.0,
            timeout_s=150.0,
            plot=False,
            companion_nice=4,
            on_bus=lambda *_: seen.update(
                {d: (nice_of(p.pid), _autogroup_nice(p.pid)) for d, p in sim.procs.items()}
            ),
        )
    )
    rep = await sim.run()
    assert rep.ok, rep.text()
    assert rep.companion_nice == 4
    own, own_group = os.getpriority(os.PRIO_PROCESS, 0), _autogroup_nice()
    assert sorted(seen) == ["d1", "d2"]
    for nice, group in seen.values():
        assert nice == min(19, own + 4)
        assert own_group is None or group == min(19, own_group + 4)


def test_the_wait_for_the_companions_first_status_grows_with_the_swarm(tmp_path, monkeypatch):
    """Every companion needs a few CPU-s to start: 100 of them on 2 cores take longer
    than the 5-drone default's 120 s."""
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    small = Simulation(SimOptions(out=str(tmp_path / "a")))
    big = Simulation(SimOptions(out=str(tmp_path / "b"), drones=100))
    assert small.ready_timeout() == 120.0
    assert big.ready_timeout() == 600.0
