"""The policy registry: one reference parsed once, checked against the mission's grid."""

import pytest

from companion.config import ServiceConfig, load_mission_for, parse_config
from companion.errors import ConfigError
from companion.service import Companion
from geo.mission import load_mission
from models.errors import ModelError
from models.registry import PolicyRef, make_policy, parse_policy
from world.policies import BASELINES

MISSION = "examples/missions/amatrice.toml"


def test_parse_baselines_models_and_symmetry_counts():
    for name in BASELINES:
        assert parse_policy(name) == PolicyRef(name, "baseline", name)
    assert parse_policy("ddqn:any32@8") == PolicyRef("ddqn:any32@8", "ddqn", "ddqn:any32", 8)
    assert parse_policy(" ddqn:10x10 ").symmetries is None


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "non-empty"),
        ("bogus", "unknown policy 'bogus'"),
        ("ddqn:nope", "no DDQN model 'nope'"),
        ("ddqn:10x10@3", "symmetry count"),
        ("greedy@x", "symmetry count"),
    ],
)
def test_bad_references_are_refused_when_parsed(text, message):
    with pytest.raises(ModelError, match=message):
        parse_policy(text)


def test_a_model_is_checked_against_the_grid_before_flight():
    ref = parse_policy("ddqn:10x10")
    assert ref.for_grid(10, 10).name == "ddqn:10x10"
    with pytest.raises(ModelError, match="serves 10 x 10 grids only, not 12 x 12"):
        ref.for_grid(12, 12)
    assert make_policy("bottleneck").name == "bottleneck"


def test_the_service_refuses_a_policy_that_does_not_serve_the_mission_grid():
    mission = load_mission(MISSION)
    rows, cols = mission.grid().rows, mission.grid().cols
    assert (rows, cols) != (12, 12)
    cfg = parse_config(
        f'[drone]\nid = "{mission.drone_ids[0]}"\n[planner]\npolicy = "ddqn:12x12"\n'
    )
    with pytest.raises(ConfigError, match=f"planner.policy: .*not {rows} x {cols}"):
        Companion(cfg)._use_mission(mission)
    with pytest.raises(ConfigError, match=f"planner.policy: .*not {rows} x {cols}"):
        load_mission_for(cfg, MISSION)  # what `run`, `mission start` and `mission-file check` share
    Companion(ServiceConfig(drone=cfg.drone))._use_mission(mission)  # the default policy flies it
    assert load_mission_for(ServiceConfig(drone=cfg.drone), MISSION).drone_ids == mission.drone_ids
