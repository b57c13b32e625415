"""CLI of the service and the operator: bad input is one line and exit status 2."""

import subprocess
import sys
from pathlib import Path

import pytest

from companion.config import load_config
from swarm_companion.cli import main
from swarm_companion.commands.mission import render_table

ROOT = Path(__file__).resolve().parents[2]


def test_example_config_and_mission_load():
    cfg = load_config(ROOT / "examples" / "drone.toml")
    from geo.mission import load_mission

    mission = load_mission(cfg.path(cfg.drone.mission))
    assert cfg.drone.id in mission.drone_ids


@pytest.mark.parametrize(
    "argv,needle",
    [
        (
            ["run", "--config", "/nonexistent/drone.toml"],
            "/nonexistent/drone.toml: cannot read (No such file",
        ),
        (["mission", "start"], "needs a mission file"),
        (["mission", "start", "/nonexistent.toml"], "cannot read"),
        (["sim", "--drones", "0"], "--drones must be in 1..100"),
        (["sim", "--drones", "101"], "--drones must be in 1..100, got 101"),
        (["sim", "--broker", "nohost"], "HOST:PORT"),
    ],
)
def test_bad_input_exits_2_with_one_line(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err and "Traceback" not in err


def test_bad_config_field_via_subprocess(tmp_path):
    bad = tmp_path / "drone.toml"
    bad.write_text('[safety]\nabort_action = "explode"\n')
    p = subprocess.run(
        [sys.executable, "-m", "swarm_companion.cli", "run", "--config", str(bad)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [
        "swarm-companion: error: drone.toml: safety.abort_action: must be one of rtl, land, hold, got 'explode'"
    ]


def test_status_table_shows_drones_and_progress():
    from companion.bus import StatusReport
    from companion.bus.codec import Status

    reports = {
        "d1": StatusReport("d1", 100.0, Status("cover:cover", "GUIDED", (3, 4), 87.0, 0.2, 4, 2)),
        "d2": StatusReport(
            "d2", 99.0, Status("landed", "LAND", None, float("nan"), float("nan"), 4, 3)
        ),
    }
    text = render_table(reports, now=101.0)
    lines = text.splitlines()
    assert lines[2].split()[:5] == ["d1", "cover:cover", "GUIDED", "3,4", "87"]
    assert lines[3].split()[:4] == ["d2", "landed", "LAND", "-"]
    assert lines[-1].endswith("3/4 points visited")


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["mission", "start", "m.toml", "--start-in", "-1"], "--start-in"),
        (["mission", "start", "m.toml", "--start-in", "nan"], "--start-in"),
        (["mission", "status", "--wait", "-5"], "--wait"),
    ],
)
def test_bad_start_options_exit_2_with_one_line(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err and "Traceback" not in err


@pytest.mark.timeout(90)
@pytest.mark.parametrize("ready", [True, False])
async def test_mission_start_wait_names_who_is_ready(tmp_path, ready):
    """`mission start FILE --start-in S --wait T` against a real Mosquitto and one drone's
    bus: the drone confirms (takeoff) and is ready, or stays in takeoff (exit status 1,
    named)."""
    import asyncio

    from companion.bus import BusConfig, PeerBus, SharedMap
    from tests.brokers import Mosquitto, have_mosquitto

    if not have_mosquitto():
        pytest.skip("mosquitto not installed")
    with Mosquitto(tmp_path) as mq:
        cfg = BusConfig(port=mq.port, mission="clistart", persist_state=False)
        async with PeerBus(cfg, "uav2", SharedMap(8, 8, owner="uav2")) as bus:
            assert await bus.wait_connected(5)

            async def drone() -> None:
                async for cmd in bus.commands():
                    assert cmd.action == "start" and cmd.start_at_us > 0
                    await bus.publish_status(status_of("takeoff"))
                    await asyncio.sleep(0.3)
                    if ready:
                        await bus.publish_status(status_of("ready"))

            task = asyncio.create_task(drone())
            proc = await asyncio.create_subprocess_exec(
                sys.executable,
                "-m",
                "swarm_companion.cli",
                "mission",
                "start",
                str(ROOT / "examples" / "missions" / "amatrice.toml"),
                "--port",
                str(mq.port),
                "--mission-id",
                "clistart",
                "--drone",
                "uav2",
                "--start-in",
                "20",
                "--wait",
                "4",
                stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.PIPE,
                cwd=ROOT,
            )
            out, err = await asyncio.wait_for(proc.communicate(), 60)
            task.cancel()
    out, err = out.decode(), err.decode()
    assert "the swarm enters coverage at" in out, out + err
    assert "confirmed 1/1: uav2" in out, out + err
    if ready:
        assert proc.returncode == 0, out + err
        assert "ready 1/1: uav2" in out
    else:
        assert proc.returncode == 1, out + err
        assert "not ready: uav2 (takeoff)" in out and "not ready: uav2" in err


def status_of(state: str):
    from companion.bus.codec import Status

    return Status(state, "GUIDED", None, 90.0, 0.1, 0, 0)


def test_sim_drone_count_is_checked_against_the_machine_memory():
    from swarm_companion.commands.sim import COMPANION_MIB, MAX_DRONES, drones_problem

    assert drones_problem(MAX_DRONES, False, None) is None  # memory unknown: the cap alone
    assert drones_problem(50, True, 64 * 1024) is None
    small = 8 * COMPANION_MIB[False]  # room for 7 companions (a 10 % margin)
    assert drones_problem(7, False, small) is None
    msg = drones_problem(8, False, small)
    assert msg.startswith("--drones 8: the companions need about") and "available" in msg
    assert "\n" not in msg
