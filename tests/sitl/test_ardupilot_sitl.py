"""Optional: the whole companion against real ArduCopter SITL instead of the mock (issue 14).

Set ``ARDUPILOT_SITL`` to an ``arducopter`` SITL binary (``./waf configure --board sitl &&
./waf copter`` in an ArduPilot checkout gives ``build/sitl/bin/arducopter``) and, when your
build needs one, ``ARDUPILOT_SITL_DEFAULTS`` to its default parameters
(``Tools/autotest/default_params/copter.parm``). The instances boot cold, with ArduPilot's
real warm-up (home ~18 s, armable ~40 s after boot), so this takes minutes. Without the
variable every test here is skipped with that reason; CI has no SITL binary.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

from sitl_harness.sim import SimOptions, Simulation

SITL = os.environ.get("ARDUPILOT_SITL", "")
DEFAULTS = os.environ.get("ARDUPILOT_SITL_DEFAULTS", "")
HOME = "47.397742,8.545594,488,0"
DRONES = 2

pytestmark = pytest.mark.skipif(
    not (SITL and shutil.which(SITL)),
    reason="set ARDUPILOT_SITL to an arducopter SITL binary to fly against real ArduPilot",
)


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.fixture
def sitl(tmp_path: Path):
    """DRONES cold SITL instances (-I i: MAVLink on TCP 5760 + 10 i), wiped at boot."""
    procs = []
    for i in range(DRONES):
        cwd = tmp_path / f"sitl{i}"
        cwd.mkdir()
        cmd = [SITL, "--model", "+", "--speedup", "1", "-I", str(i), "-w", "--home", HOME]
        if DEFAULTS:
            cmd += ["--defaults", DEFAULTS]
        log = (cwd / "sitl.log").open("wb")
        procs.append(subprocess.Popen(cmd, cwd=cwd, stdout=log, stderr=subprocess.STDOUT))
    try:
        ports = [5760 + 10 * i for i in range(DRONES)]
        t0 = time.monotonic()
        while not all(_port_open(p) for p in ports):
            if time.monotonic() - t0 > 60 or any(p.poll() is not None for p in procs):
                pytest.fail(f"SITL did not open TCP {ports}: see {tmp_path}/sitl*/sitl.log")
            time.sleep(0.5)
        yield [f"tcp:127.0.0.1:{p}" for p in ports]
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


async def test_cold_sitl_swarm_flies_the_mission_and_lands(tmp_path, sitl):
    """Started at t = 0 on cold autopilots: preflight waits for armable, the drones cover
    every point and land; the verdict comes from SITL's own telemetry (the relay)."""
    sim = Simulation(
        SimOptions(
            out=str(tmp_path / "run"),
            drones=DRONES,
            autopilots=sitl,
            perception=False,
            policy="bottleneck",
            seed=0,
            speedup=1.0,
            timeout_s=900.0,
        )
    )
    rep = await sim.run()
    assert rep.ok, rep.text()
    assert all(v["source"] == "telemetry" for v in rep.vehicles.values())
    assert set(map(tuple, rep.found_cells)) <= set(map(tuple, rep.entered_cells))
