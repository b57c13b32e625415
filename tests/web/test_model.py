"""The page's view model: what a frame carries, the log, progress against the optimum."""

from __future__ import annotations

import math

from companion.bus.codec import Status
from companion.bus.shared_map import PointInfo, VisitInfo
from geo.mission import loads_mission
from swarm_companion.web.model import LiveView, mission_geometry, progress_of
from tests.web.test_server import MISSION


def clock():
    clock.t += 1.0
    return clock.t


clock.t = 1000.0


def test_frames_carry_points_and_log_only_when_they_changed():
    view = LiveView(clock=clock)
    view.set_mission(loads_mission(MISSION, source="m.toml", files=False))
    since: dict = {}
    first = view.frame(since)
    assert first["mission"]["id"] == "web-test" and first["points"] == []
    assert [e["text"] for e in first["log"]] == ["mission web-test: 2 drones"]
    again = view.frame(since)
    assert "mission" not in again and "points" not in again and "log" not in again
    view.on_status("d1", 5.0, Status("cover:survey", cell=(0, 1), lat=42.6282, lon=13.2892))
    view.on_records("d1", [((1, 1), PointInfo(0.7, "d1", 6.0))], [])
    view.on_records("d2", [((1, 1), PointInfo(0.6, "d2", 6.5))], [])  # lower confidence: kept
    view.on_records("d2", [], [((1, 1), VisitInfo("d2", 7.0))])
    frame = view.frame(since)
    assert frame["points"] == [
        {"cell": [1, 1], "by": "d1", "t": 6.0, "conf": 0.7, "visited_by": "d2", "visited_t": 7.0}
    ]
    assert [e["level"] for e in frame["log"]] == ["info", "find", "visit"]
    d1 = next(d for d in frame["drones"] if d["id"] == "d1")
    assert d1["state"] == "cover:survey" and d1["heading"] is None  # NaN -> null
    assert math.isclose(d1["lat"], 42.6282) and d1["battery"] is None
    assert frame["progress"]["found"] == 1 and frame["progress"]["visited"] == 1
    assert list(view.tracks["d1"])[0][1:3] == (42.6282, 13.2892)


def test_progress_uses_the_cells_at_coverage_entry_and_the_points_known():
    view = LiveView(clock=clock)
    view.set_mission(loads_mission(MISSION, source="m.toml", files=False))
    assert view.progress_instance() is None  # nobody covering yet
    view.on_status("d1", 1.0, Status("takeoff", cell=(0, 0)))
    view.on_status("d1", 2.0, Status("cover:cover", cell=(0, 1)))
    view.on_status("d1", 3.0, Status("cover:cover", cell=(3, 3)))  # entry cell stays
    view.on_records("d1", [((0, 4), PointInfo(0.9, "d1", 2.5))], [])
    view.update_progress()
    assert view.progress == {"bound": 3, "optimum": 3}
    bad = progress_of(6, 6, ((0, 0),), ((9, 9),))  # a point off the grid: said, not raised
    assert list(bad) == ["error"] and "outside the 6 x 6 grid" in bad["error"]


def test_geometry_places_cells_on_the_map():
    mission = loads_mission(MISSION, source="m.toml", files=False)
    geo = mission_geometry(mission)
    g = mission.grid()
    lat, lon = g.cell_center(2, 3)
    # the page computes a cell centre as origin + (c + .5) col_step + (r + .5) row_step
    est = [geo["origin"][k] + 3.5 * geo["col_step"][k] + 2.5 * geo["row_step"][k] for k in (0, 1)]
    assert abs(est[0] - lat) < 1e-7 and abs(est[1] - lon) < 1e-7  # ~1 cm
    assert len(geo["rings"]) == 1 and geo["drones"] == ["d1", "d2"]
