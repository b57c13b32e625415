"""`swarm-companion eval` and `swarm-companion plot`: figures, files, bad input -> exit 2."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from swarm_companion.cli import main

ROOT = Path(__file__).resolve().parents[2]


def run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_eval_prints_table_and_writes_json(capsys, tmp_path):
    path = tmp_path / "figures.json"
    rc, out, _ = run(
        capsys,
        "eval",
        "--grid",
        "6",
        "--count",
        "30",
        "--policy",
        "greedy,insertion",
        "--policy",
        "bottleneck",
        "--json",
        str(path),
        "--no-progress",
    )
    assert rc == 0
    assert "6x6 grid, 5 agents, 5 points, 30 instances" in out
    doc = json.loads(path.read_text())
    names = [r["policy"] for r in doc["results"]]
    assert names == ["greedy", "insertion", "bottleneck"]
    for r in doc["results"]:
        assert (
            r["instances"] == 30 and r["ratio_optimum"] >= 1.0 and 0 <= r["optimal_fraction"] <= 1
        )
        assert f"{r['mean']:.2f}" in out


def test_eval_coverage_target_and_instance_file(capsys, tmp_path):
    path = tmp_path / "inst.json"
    path.write_text(
        json.dumps(
            {
                "rows": 3,
                "cols": 5,
                "instances": [
                    {"agents": [[0, 0]], "points": [[0, 4]]},
                    {"agents": [[2, 4]], "points": [[2, 0]]},
                ],
            }
        )
    )
    rc, out, _ = run(
        capsys, "eval", "coverage", "--instances", str(path), "--policy", "greedy", "--no-progress"
    )
    assert rc == 0 and "3x5 grid, 1 agents, 1 points, 2 instances" in out
    assert "greedy            4.00" in out


@pytest.mark.parametrize(
    "argv",
    [
        ["--grid", "1"],
        ["--grid", "0"],
        ["--rows", "4"],
        ["--grid", "4", "--rows", "4", "--cols", "4"],
        ["--grid", "3", "--agents", "5", "--points", "5"],
        ["--agents", "0"],
        ["--count", "0"],
        ["--policy", "nonsense"],
        ["--policy", ","],
        ["--max-steps", "5"],
        ["--instances", "/nonexistent/file.json"],
        ["--json", "/nonexistent/dir/out.json", "--count", "2", "--policy", "greedy"],
    ],
)
def test_eval_bad_input_exits_2(capsys, argv):
    rc, _, err = run(capsys, "eval", "--no-progress", *argv)
    assert rc == 2
    lines = [line for line in err.splitlines() if line.startswith("swarm-companion: error:")]
    assert len(lines) == 1 and "Traceback" not in err


def test_eval_malformed_instance_file_exits_2(capsys, tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(
        '{"rows": 3, "cols": 3, "instances": [{"agents": [[0, 0]], "points": [[5, 5]]}]}'
    )
    rc, _, err = run(capsys, "eval", "--instances", str(path))
    assert rc == 2 and "outside the 3 x 3 grid" in err and str(path) in err
    rc, _, err = run(capsys, "eval", "--instances", str(path), "--grid", "3")
    assert rc == 2 and "drop --grid" in err


def test_plot_episode_and_bounds(capsys, tmp_path):
    ep, bd = tmp_path / "ep.png", tmp_path / "bd.png"
    rc, out, _ = run(
        capsys, "plot", "episode", "--grid", "8", "--policy", "insertion", "--out", str(ep)
    )
    assert rc == 0 and "completion" in out
    assert ep.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and ep.stat().st_size > 10_000
    rc, _, _ = run(
        capsys,
        "plot",
        "bounds",
        "--grids",
        "6,8",
        "--count",
        "20",
        "--out",
        str(bd),
        "--no-progress",
    )
    assert rc == 0 and bd.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "argv",
    [
        ["episode", "--policy", "nope"],
        ["episode", "--index", "-1"],
        ["episode", "--panels", "0"],
        ["bounds", "--grids", "ten"],
        ["bounds", "--grids", "2"],
        ["episode", "--out", "/nonexistent/x.png"],
    ],
)
def test_plot_bad_input_exits_2(capsys, argv):
    rc, _, err = run(capsys, "plot", *argv)
    assert rc == 2 and err.count("swarm-companion: error:") == 1


def test_console_entry_point_subprocess():
    cmd = [
        sys.executable,
        "-m",
        "swarm_companion.cli",
        "eval",
        "--grid",
        "5",
        "--agents",
        "2",
        "--points",
        "3",
        "--count",
        "10",
        "--policy",
        "greedy",
    ]
    ok = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert "greedy" in ok.stdout
    bad = subprocess.run(
        cmd[:4] + ["--grid", "2", "--agents", "3"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and "do not fit" in bad.stderr


def test_eval_ctrl_c_stops_cleanly(capsys, monkeypatch):
    from world import policies

    class Interrupted(policies.GreedyPolicy):
        name = "interrupted"
        calls = 0

        def act(self, batch):
            Interrupted.calls += 1
            if Interrupted.calls > 3:
                raise KeyboardInterrupt
            return super().act(batch)

    monkeypatch.setitem(policies.POLICIES, "interrupted", Interrupted)
    rc, out, err = run(capsys, "eval", "--policy", "interrupted", "--count", "5")
    assert rc == 130 and "interrupted" in err and "Traceback" not in err


def test_plot_bounds_from_json(capsys, tmp_path):
    figs = []
    for g in (5, 6):
        path = tmp_path / f"e{g}.json"
        assert (
            run(
                capsys,
                "eval",
                "--grid",
                str(g),
                "--count",
                "10",
                "--policy",
                "greedy",
                "--json",
                str(path),
                "--no-progress",
            )[0]
            == 0
        )
        figs += ["--from", str(path)]
    out_png = tmp_path / "b.png"
    rc, _, _ = run(capsys, "plot", "bounds", *figs, "--out", str(out_png))
    assert rc == 0 and out_png.read_bytes()[:4] == b"\x89PNG"
    bad = tmp_path / "bad.json"
    bad.write_text('{"results": [{"policy": "x"}]}')
    rc, _, err = run(capsys, "plot", "bounds", "--from", str(bad))
    assert rc == 2 and "lacks" in err
