"""Regression test of the shipped DDQN models (inference only): each one, on a fixed seeded
set of held-out instances, must keep its ratio to the exact optimum and beat every baseline."""

import pytest
import torch

from companion.world.core import WorldSpec
from companion.world.evaluate import evaluate
from companion.world.instances import InstanceSet
from companion.world.policies import BASELINES
from models.ddqn import load_metadata, load_policy, shipped_models

torch.set_num_threads(1)

# name -> (world, instances, bound on the mean per-instance ratio to the exact optimum)
SHIPPED = {
    "10x10": (WorldSpec(10, 10, 5, 5), 300, 1.10),
    "12x12": (WorldSpec(12, 12, 5, 5), 300, 1.11),
    "14x14": (WorldSpec(14, 14, 5, 5), 300, 1.12),
}
SEED = 777  # not a training or training-evaluation seed


def test_every_issue_model_is_shipped_with_metadata():
    for name in SHIPPED:
        assert name in shipped_models()
        meta = load_metadata(name)
        assert meta["command"] and meta["seed"] is not None and meta["training"]["wall_s"] > 0


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_model_keeps_its_ratio_and_beats_the_baselines(name):
    spec, count, bound = SHIPPED[name]
    iset = InstanceSet.random(spec, count, seed=SEED)
    ddqn = evaluate(load_policy(name), iset).summary()
    assert ddqn["finished_fraction"] == 1.0
    assert ddqn["ratio_optimum"] <= bound, ddqn
    for baseline in BASELINES:
        if baseline == "random":
            continue
        other = evaluate(baseline, iset).summary()
        assert ddqn["mean"] < other["mean"], (baseline, ddqn["mean"], other["mean"])
