"""Regression test of the shipped DDQN models (inference only), on a fixed seeded set of
300 held-out instances per model.

Two levels, kept apart on purpose:
* what the shipped models measured when they were shipped (ratio to the exact optimum on
  this very set, plus a 0.01 tolerance; every episode finished; better than the
  baselines they beat then) - a regression in the world rules, the observation builder
  or model loading breaks these;
* the issue's targets (ratio <= 1.10 / 1.11 / 1.12 and better than *every* baseline):
  asserted for the models that reach them, a strict xfail for those that do not
  (docs/policy.md), so that a change either way turns the test red until the
  expectation is updated.
"""

import pytest
import torch

from models.ddqn import load_metadata, load_policy, shipped_models
from world.core import WorldSpec
from world.evaluate import evaluate
from world.instances import InstanceSet

torch.set_num_threads(1)

SEED = 777  # neither a training seed nor the training-time evaluation seed
COUNT = 300
# name -> (world, measured ratio to the optimum on this set when shipped, baselines beaten then,
#          issue target, whether the shipped model meets the issue's targets)
SHIPPED = {
    "10x10": (WorldSpec(10, 10, 5, 5), 1.0276, ("greedy", "insertion", "bottleneck"), 1.10, True),
    "12x12": (WorldSpec(12, 12, 5, 5), 1.0268, ("greedy", "insertion", "bottleneck"), 1.11, True),
    "14x14": (WorldSpec(14, 14, 5, 5), 1.0369, ("greedy", "insertion", "bottleneck"), 1.12, True),
}


# The any-grid model (glimpse observation, Q-values averaged over the 8 grid symmetries as its
# metadata says): world -> (instances, its mean completion measured on this set when shipped);
# the issue's target at 32x32 / 20 / 40 is to finish faster on average than greedy, where the
# exact optimum is out of reach. The slack is relative: near-tied Q-values break differently
# under other CPUs' float kernels, and a changed decision moves an episode by a step or more
# (the same network without averaging measured 17.73 on one box and 17.81 on another here).
ANY = "any32"
ANY_WORLDS = {
    "32x32:20:40": (WorldSpec(32, 32, 20, 40, max_steps=160), 100, 17.53),
    "10x10:5:5": (WorldSpec(10, 10, 5, 5), 300, 5.99),
}
ANY_SLACK = 0.015  # relative


@pytest.fixture(scope="module")
def results():
    cache = {}

    def get(name, policy):
        key = (name, policy)
        if key not in cache:
            iset = _sets.setdefault(name, InstanceSet.random(SHIPPED[name][0], COUNT, seed=SEED))
            cache[key] = evaluate(load_policy(name) if policy == "ddqn" else policy, iset).summary()
        return cache[key]

    _sets: dict = {}
    return get


def test_every_issue_model_is_shipped_with_metadata():
    for name in SHIPPED:
        assert name in shipped_models()
        meta = load_metadata(name)
        assert meta["command"].startswith("python -m models.train_ddqn")
        assert (
            meta["seed"] is not None
            and meta["training"]["wall_s"] > 0
            and meta["training"]["evals"]
        )


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_model_keeps_its_measured_quality(name, results):
    _, measured, beaten, _, _ = SHIPPED[name]
    ddqn = results(name, "ddqn")
    assert ddqn["finished_fraction"] == 1.0
    assert ddqn["ratio_optimum"] <= measured + 0.01, ddqn
    for baseline in beaten:
        assert ddqn["mean"] < results(name, baseline)["mean"], baseline


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(
            n,
            marks=()
            if SHIPPED[n][4]
            else pytest.mark.xfail(
                strict=True,
                reason="issue 8 target not reached by this shipped model (docs/policy.md)",
            ),
        )
        for n in sorted(SHIPPED)
    ],
)
def test_issue_targets(name, results):
    target = SHIPPED[name][3]
    ddqn = results(name, "ddqn")
    assert ddqn["ratio_optimum"] <= target
    for baseline in ("greedy", "insertion", "bottleneck"):
        assert ddqn["mean"] < results(name, baseline)["mean"], baseline


@pytest.fixture(scope="module")
def any_sets():
    return {w: InstanceSet.random(spec, n, seed=SEED) for w, (spec, n, _) in ANY_WORLDS.items()}


@pytest.mark.parametrize("world", sorted(ANY_WORLDS))
def test_any_grid_model_keeps_its_measured_quality_and_beats_greedy(world, any_sets):
    assert ANY in shipped_models() and load_metadata(ANY)["config"]["extent"] == 32
    mean = ANY_WORLDS[world][2]
    ddqn = evaluate(load_policy(ANY), any_sets[world]).summary()
    assert ddqn["finished_fraction"] == 1.0
    assert load_policy(ANY).symmetries == load_metadata(ANY)["symmetries"] == 8
    assert ddqn["mean"] <= mean * (1 + ANY_SLACK), ddqn
    assert ddqn["mean"] < evaluate("greedy", any_sets[world]).summary()["mean"]
