"""The `mission-file` command: check, inline, export; bad input is a UsageError."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from geo.mission import loads_mission
from geo.qgc import read_wpl
from swarm_companion.commands import mission_file
from swarm_companion.errors import UsageError

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "missions" / "amatrice.toml"


def run(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    mission_file.configure(parser)
    return mission_file.run(parser.parse_args(list(argv)))


def test_check_summarises_the_mission(capsys) -> None:
    assert run("check", str(EXAMPLE)) == 0
    out = capsys.readouterr().out
    assert "mission 'amatrice-demo' is valid" in out
    assert "grid 10 x 10 cells of 20 m" in out and "drone uav5: cover 50 m" in out


def test_inline_prints_a_loadable_self_contained_copy(capsys, tmp_path) -> None:
    assert run("inline", str(EXAMPLE)) == 0
    m = loads_mission(capsys.readouterr().out, base_dir=tmp_path)
    assert m.id == "amatrice-demo" and m.grid().shape == (10, 10)


def test_export_sweep_plan_and_cells_wpl(tmp_path) -> None:
    plan = tmp_path / "uav2.plan"
    assert run("export", str(EXAMPLE), "--drone", "uav2", "-o", str(plan)) == 0
    doc = json.loads(plan.read_text())
    items = doc["mission"]["items"]
    assert len(items) == 102  # takeoff + 100 free cells + RTL
    assert items[1]["params"][6] == 35.0 and doc["geoFence"]["polygons"]
    wpl = tmp_path / "r.waypoints"
    assert (
        run(
            "export",
            str(EXAMPLE),
            "--drone",
            "uav1",
            "--cells",
            "0,0 0,1",
            "--no-rtl",
            "-o",
            str(wpl),
        )
        == 0
    )
    home, its = read_wpl(wpl.read_text())
    assert home == (42.6283, 13.2893, 955.0) and [i.command for i in its] == [22, 16, 16]


def test_export_flown_track(tmp_path) -> None:
    track = tmp_path / "t.csv"
    track.write_text("lat,lon,alt\n42.629,13.289,31.5\n42.6291,13.2891,32\n")
    out = tmp_path / "flown.plan"
    assert (
        run(
            "export",
            str(EXAMPLE),
            "--drone",
            "uav1",
            "--track",
            str(track),
            "--no-takeoff",
            "-o",
            str(out),
        )
        == 0
    )
    items = json.loads(out.read_text())["mission"]["items"]
    assert [it["params"][4:] for it in items[:2]] == [
        [42.629, 13.289, 31.5],
        [42.6291, 13.2891, 32.0],
    ]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["export", str(EXAMPLE), "--drone", "nope", "-o", "x.plan"], "no drone 'nope'"),
        (
            ["export", str(EXAMPLE), "--drone", "uav1", "--cells", "0,0 10,1", "-o", "x.plan"],
            "off the 10 x 10",
        ),
        (
            ["export", str(EXAMPLE), "--drone", "uav1", "--cells", "a,b", "-o", "x.plan"],
            "not row,col",
        ),
        (["export", str(EXAMPLE), "--drone", "uav1", "-o", "x.kml"], "unknown route file type"),
        (["check", "/nonexistent/m.toml"], "cannot read"),
    ],
)
def test_bad_input_is_a_usage_error(argv, message, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UsageError, match=message):
        run(*argv)


def test_bad_track_is_a_usage_error(tmp_path) -> None:
    track = tmp_path / "t.csv"
    track.write_text("42.629,13.289,31.5\n42.6291,x,32\n")
    with pytest.raises(UsageError, match="line 2"):
        run(
            "export",
            str(EXAMPLE),
            "--drone",
            "uav1",
            "--track",
            str(track),
            "-o",
            str(tmp_path / "o.plan"),
        )


def test_grid_geojson(tmp_path) -> None:
    out = tmp_path / "grid.geojson"
    assert run("grid", str(EXAMPLE), "-o", str(out)) == 0
    doc = json.loads(out.read_text())
    assert len(doc["features"]) == 100 and not any(f["properties"]["nogo"] for f in doc["features"])
