"""Shared intents (issue 16): peers are planned where they have committed to go."""

from companion.planner import Planner, canonical_agents
from models.registry import make_policy


def test_a_peers_committed_target_stands_for_its_cell():
    cells = {"a": (0, 0), "b": (5, 5), "c": (9, 9)}
    targets = {"a": (0, 1), "b": (4, 4), "x": (3, 3)}  # x: no state known, ignored
    agents, me = canonical_agents(cells, "b", (5, 6), targets)
    # peers at their targets, the drone itself at its own fresh cell, sorted ids
    assert (agents, me) == ([(0, 1), (5, 6), (9, 9)], 1)
    assert canonical_agents(cells, "b", (5, 6)) == ([(0, 0), (5, 6), (9, 9)], 1)


def test_every_drone_plans_the_same_joint_plan_from_the_shared_intents():
    """Both drones build the same episode (each the other at its target): the insertion
    plan sends them to different points."""
    points = {(0, 0), (0, 9)}
    cells = {"a": (0, 3), "b": (0, 6)}
    targets = {"a": (0, 4), "b": (0, 5)}  # both committed towards the middle
    planner = Planner(10, 10, None, make_policy("insertion"))
    moves = {}
    for d in ("a", "b"):
        peer = {k: v for k, v in targets.items() if k != d}
        agents, me = canonical_agents(cells, d, targets[d], peer)
        assert agents == [(0, 4), (0, 5)]
        moves[d] = planner.decide(agents, me, points).cell
    assert moves == {"a": (0, 3), "b": (0, 6)}
