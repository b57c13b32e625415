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
        (["sim", "--drones", "0"], "--drones must be in 1..50"),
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
