"""Fig. 3 / Fig. 4 regeneration: plotting from training logs and the steps-to-quality rule."""

import json

import pytest

from models import reproduce
from swarm_companion.cli import main as cli_main


def _log(path, rows):
    path.mkdir(parents=True)
    (path / "evals.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def _row(steps, ratio_maxmin, mean=8.0):
    return {
        "steps": steps,
        "grad_steps": steps // 10,
        "episodes": steps // 50,
        "wall_s": steps / 100,
        "mean": mean,
        "mean_maxmin": 5.0,
        "mean_optimum": 5.6,
        "ratio_optimum": ratio_maxmin * 0.9,
        "ratio_maxmin": ratio_maxmin,
    }


def test_steps_to_quality_is_the_first_evaluation_at_or_below_the_threshold():
    evals = [_row(0, 9.0), _row(100, 1.6), _row(200, 1.5), _row(300, 1.2)]
    assert reproduce.steps_to_quality(evals, "ratio_maxmin", 1.5) == 200
    assert reproduce.steps_to_quality(evals, "ratio_maxmin", 1.0) is None


def test_plot_only_regenerates_both_figures_from_logs(tmp_path, capsys):
    runs, out = tmp_path / "runs", tmp_path / "fig"
    for n in reproduce.GRIDS:
        _log(runs / "fig3" / f"{n}x{n}", [_row(0, 9.0, 50.0), _row(1000, 1.4, 7.0)])
        for i, v in enumerate(reproduce.VARIANTS):
            _log(
                runs / "fig4" / f"{n}x{n}_{v}",
                [_row(0, 9.0), _row(1000 * (i + 1), 1.4 if v != "none" else 1.8)],
            )
    rc = cli_main(["reproduce", "--plot-only", "--runs", str(runs), "--out", str(out), "--quiet"])
    assert rc == 0
    fig3 = json.loads((out / "fig3.json").read_text())
    fig4 = json.loads((out / "fig4.json").read_text())
    assert fig3["curves"]["12x12"][-1]["mean"] == 7.0
    assert fig4["table"]["10x10"]["maxpool"]["steps_to_quality"] == 2000
    assert fig4["table"]["14x14"]["none"]["steps_to_quality"] is None
    assert (
        fig4["budget_experiences"] == fig3["budget_experiences"] == 150_000
    )  # the settings given, not 0
    assert (out / "fig3_completion_vs_episodes.png").stat().st_size > 1000
    assert (out / "fig4_steps_per_variant.png").stat().st_size > 1000


def test_plot_only_without_runs_exits_2(tmp_path, capsys):
    assert cli_main(["reproduce", "--plot-only", "--runs", str(tmp_path / "none")]) == 2
    assert "no runs" in capsys.readouterr().err


def test_plot_only_with_a_missing_run_exits_2(tmp_path, capsys):
    (tmp_path / "runs").mkdir()
    assert (
        cli_main(["reproduce", "--figure", "3", "--plot-only", "--runs", str(tmp_path / "runs")])
        == 2
    )


@pytest.mark.parametrize("argv", [["--budget", "0"], ["--eval-instances", "0"]])
def test_bad_budgets_exit_2(argv, tmp_path):
    assert cli_main(["reproduce", "--runs", str(tmp_path), *argv]) == 2
