"""Monte Carlo evaluation and instance files."""

import json

import numpy as np
import pytest

from world.core import Instance, WorldError, WorldSpec
from world.evaluate import evaluate, format_table
from world.instances import InstanceFileError, InstanceSet, load_instances, save_instances


def test_figures_on_a_hand_made_instance():
    insts = [Instance(1, 6, ((0, 0),), ((0, 3),)), Instance(1, 6, ((0, 5),), ((0, 0),))]
    s = evaluate("greedy", insts).summary()
    assert s["instances"] == 2 and s["mean"] == 4.0 and s["median"] == 4.0
    assert s["ratio_maxmin"] == s["ratio_tight"] == s["ratio_optimum"] == 1.0
    assert s["optimal_fraction"] == 1.0 and s["finished_fraction"] == 1.0
    assert s["mean_maxmin"] == s["mean_optimum"] == 4.0


def test_unfinished_episodes_are_censored_at_the_limit():
    spec = WorldSpec(4, 4, 2, 1, max_steps=10)
    res = evaluate("random", InstanceSet.random(spec, 50, seed=0))
    s = res.summary()
    assert 0.0 < s["finished_fraction"] < 1.0
    assert (res.completion[~res.finished] == 10).all()
    assert (res.completion[res.finished] <= 10).all()
    assert s["optimal_fraction"] <= s["finished_fraction"]


def test_references_are_cached_and_ordered():
    iset = InstanceSet.random(WorldSpec(10, 10, 5, 5), 100, seed=3)
    first = evaluate("insertion", iset)
    assert iset.optimum is iset.optimum and iset.tight is iset.tight
    s = first.summary()
    assert s["mean_maxmin"] <= s["mean_tight"] <= s["mean_optimum"] <= s["mean"]
    assert s["ratio_optimum"] >= 1.0 and s["ratio_maxmin"] >= s["ratio_tight"] >= s["ratio_optimum"]


def test_chunking_does_not_change_results():
    iset = InstanceSet.random(WorldSpec(8, 8, 3, 4), 40, seed=1)
    whole = evaluate("bottleneck", iset).completion
    chunks = evaluate("bottleneck", iset, batch_size=7).completion
    assert (whole == chunks).all()


def test_spec_count_seed_tuple_and_table():
    res = [evaluate(name, (WorldSpec(6, 6, 2, 2), 20, 5)) for name in ("greedy", "bottleneck")]
    table = format_table(res)
    assert "greedy" in table and "bottleneck" in table and "6x6 grid" in table


def test_no_optimum_past_its_limit():
    iset = InstanceSet.random(WorldSpec(12, 12, 2, 13), 3, seed=0)
    s = evaluate("greedy", iset).summary()
    assert s["ratio_optimum"] is None and s["optimal_fraction"] is None
    assert s["ratio_tight"] >= 1.0
    assert "-" in format_table([evaluate("greedy", iset)])


def test_instance_file_round_trip(tmp_path):
    blocked = np.zeros((5, 6), bool)
    blocked[2, 3] = True
    iset = InstanceSet.random(WorldSpec(5, 6, 2, 3, max_steps=20), 4, seed=2, blocked=blocked)
    path = tmp_path / "inst.json"
    save_instances(path, iset)
    back = load_instances(path)
    assert (
        back.spec == iset.spec
        and (back.agents == iset.agents).all()
        and (back.points == iset.points).all()
    )
    assert (back.blocked == blocked).all()
    assert load_instances(path, max_steps=30).spec.max_steps == 30


GOOD = {"rows": 4, "cols": 4, "instances": [{"agents": [[0, 0]], "points": [[3, 3], [1, 2]]}]}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"rows": 0}, "'rows' must be a positive integer"),
        ({"cols": "4"}, "'cols' must be a positive integer"),
        ({"instances": []}, "non-empty list"),
        ({"instances": [{"agents": [[0, 0]]}]}, "'agents' and 'points'"),
        ({"instances": [{"agents": [[0, 4]], "points": [[1, 1]]}]}, "outside the 4 x 4 grid"),
        ({"instances": [{"agents": [[0, 0.5]], "points": [[1, 1]]}]}, "pair of integers"),
        ({"instances": [{"agents": [[0, 0]], "points": []}]}, "at least one agent and one point"),
        (
            {"instances": GOOD["instances"] + [{"agents": [[0, 0]], "points": [[1, 1]]}]},
            "all must match",
        ),
        ({"blocked": [[1, 2]]}, "is blocked"),
        ({"format": "other"}, "format must be"),
        ({"max_steps": 2}, "below the grid diameter"),
        ({"instances": [{"agents": [[0, 0]] * 9, "points": [[1, 1]] * 8}]}, "do not fit"),
    ],
)
def test_malformed_instance_files(tmp_path, change, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**GOOD, **change}))
    with pytest.raises(InstanceFileError, match=message) as info:
        load_instances(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    assert isinstance(info.value, WorldError)


def test_unreadable_and_non_json_files(tmp_path):
    with pytest.raises(InstanceFileError, match="cannot read"):
        load_instances(tmp_path / "missing.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(InstanceFileError, match="not valid JSON"):
        load_instances(tmp_path / "x.json")
    (tmp_path / "y.json").write_text("[1, 2]")
    with pytest.raises(InstanceFileError, match="top level"):
        load_instances(tmp_path / "y.json")
