"""The survey barrier (companion.service.Companion._survey_barrier): a drone begins the
coverage once every live peer has flown its survey route. A peer that finished first and
moved on must still count: seen at its route's end is enough (a drone once hovered at the
end of its own route until the mission ended, waiting for peers that had left theirs)."""

from companion.bus import SharedMap
from companion.bus.shared_map import AgentState
from companion.config import ServiceConfig
from companion.service import Companion


def companion() -> Companion:
    comp = Companion(ServiceConfig())  # drone d1
    comp.routes = {"d1": [(0, 1), (9, 1)], "d2": [(0, 3), (9, 3)], "d3": [(9, 5), (0, 5)]}
    comp.smap = SharedMap(10, 10, owner="d1")
    return comp


def state(comp: Companion, drone: str, cell, target=None, dt: float = 0.0) -> None:
    comp.smap.merge_agent(drone, AgentState(cell, target, comp.smap.clock.physical() + dt))


def test_a_peer_seen_at_its_route_end_counts_after_it_moved_on():
    comp = companion()
    state(comp, "d2", (9, 3))
    state(comp, "d3", (4, 5), (0, 5))
    comp._note_survey_ends()  # what the planner loop does on each wake and tick
    state(comp, "d2", (9, 4), (9, 4), dt=0.001)  # d2 began its coverage
    assert not comp._survey_barrier()  # d3 still flying its lanes
    state(comp, "d3", (0, 5), dt=0.002)
    assert comp._survey_barrier()


def test_a_peer_never_seen_at_its_route_end_is_waited_for():
    comp = companion()
    state(comp, "d2", (5, 3), (9, 3))
    state(comp, "d3", (0, 5))
    assert not comp._survey_barrier()
    assert "d2" not in comp.survey_finished and "d3" in comp.survey_finished
