"""QGroundControl interchange: .plan and QGC WPL 110 export, .plan geofence import.
The WPL output is read back with pymavlink's own loader (an independent parser)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from pymavlink import mavwp
from pyproj import Geod

from geo import GeoError, MissionArea
from geo.mission import load_mission
from geo.qgc import (
    MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_NAV_WAYPOINT,
    Waypoint,
    mission_items,
    mission_plan,
    plan_document,
    read_plan_geofence,
    read_wpl,
    route_from_cells,
    wpl_text,
    write_route,
)

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "missions" / "amatrice.toml"
GEOD = Geod(ellps="WGS84")
CELLS = [(0, 0), (0, 1), (1, 1), (2, 1), (2, 2)]


@pytest.fixture(scope="module")
def mission():
    return load_mission(EXAMPLE)


def test_route_from_cells_uses_the_cell_centres(mission) -> None:
    g = mission.grid()
    route = route_from_cells(g, CELLS, 35.0)
    assert [(w.lat, w.lon) for w in route] == [g.cell_center(*c) for c in CELLS]
    assert {w.alt for w in route} == {35.0}
    assert route_from_cells(g, [], 35.0) == []


def test_plan_document_structure(mission) -> None:
    route = route_from_cells(mission.grid(), CELLS, mission.drone("uav2").cover_alt)
    items, home = mission_plan(mission, "uav2", route)
    doc = plan_document(
        items,
        home,
        fence=mission.area,
        cruise_speed=mission.speeds.transit,
        hover_speed=mission.speeds.cover,
    )
    text = json.dumps(doc, allow_nan=False)  # strict JSON, as QGC writes it
    doc = json.loads(text)
    assert doc["fileType"] == "Plan" and doc["groundStation"] == "QGroundControl"
    m = doc["mission"]
    assert m["firmwareType"] == 3 and m["plannedHomePosition"] == [42.6283, 13.2893, 955.0]
    cmds = [it["command"] for it in m["items"]]
    assert cmds == [MAV_CMD_NAV_TAKEOFF] + [MAV_CMD_NAV_WAYPOINT] * 5 + [
        MAV_CMD_NAV_RETURN_TO_LAUNCH
    ]
    assert [it["doJumpId"] for it in m["items"]] == list(range(1, 8))
    take = m["items"][0]
    assert take["frame"] == 3 and take["params"][6] == 45.0  # uav2's transit layer
    for it, w in zip(m["items"][1:6], route, strict=True):
        assert it["frame"] == 3 and it["AltitudeMode"] == 1
        assert it["params"][4:] == [w.lat, w.lon, 35.0] and it["Altitude"] == 35.0
        assert it["params"][1] == mission.acceptance_radius
    fence = doc["geoFence"]["polygons"]
    assert len(fence) == 1 and fence[0]["inclusion"] is True
    # the exported fence is the mission area again
    back = read_plan_geofence(text)
    assert back.area_m2 == pytest.approx(mission.area.area_m2, rel=1e-9)


def test_px4_yaw_is_null_in_plan_and_nan_in_wpl() -> None:
    items = mission_items(
        [Waypoint(10.0, 20.0, 30.0)], (10.0, 20.0, 5.0), firmware="px4", rtl=False
    )
    doc = plan_document(items, (10.0, 20.0, 5.0), firmware="px4")
    assert doc["mission"]["firmwareType"] == 12
    assert doc["mission"]["items"][0]["params"][3] is None
    json.dumps(doc, allow_nan=False)
    assert "\tnan\t" in wpl_text(items, (10.0, 20.0, 5.0))


def test_wpl_round_trip_and_pymavlink_reads_it(mission, tmp_path) -> None:
    route = route_from_cells(mission.grid(), CELLS, 30.0)
    items, home = mission_plan(mission, "uav1", route)
    text = wpl_text(items, home)
    lines = text.splitlines()
    assert lines[0] == "QGC WPL 110"
    assert all(len(ln.split("\t")) == 12 for ln in lines[1:])
    assert lines[1].split("\t")[:4] == ["0", "1", "0", "16"]  # home: current, absolute frame
    home2, items2 = read_wpl(text)
    assert home2 == home and items2 == items

    path = write_route(tmp_path / "uav1.waypoints", items, home)
    loader = mavwp.MAVWPLoader()
    n = loader.load(str(path))
    assert n == len(items) + 1
    wp = [loader.wp(i) for i in range(n)]
    assert (wp[0].x, wp[0].y, wp[0].z) == pytest.approx(home)
    assert [w.command for w in wp[1:]] == [it.command for it in items]
    for w, r in zip(wp[2:7], route, strict=True):
        assert (w.x, w.y, w.z, w.frame) == pytest.approx((r.lat, r.lon, 30.0, 3))


def test_write_route_plan_file_and_unknown_suffix(mission, tmp_path) -> None:
    items, home = mission_plan(mission, "uav1", route_from_cells(mission.grid(), CELLS, 30.0))
    p = write_route(tmp_path / "r.plan", items, home, fence=mission.area)
    assert json.loads(p.read_text())["mission"]["items"][1]["command"] == 16
    assert MissionArea.from_file(p).area_m2 == pytest.approx(mission.area.area_m2, rel=1e-9)
    with pytest.raises(GeoError, match="unknown route file type"):
        write_route(tmp_path / "r.kml", items, home)


def plan(fence: dict) -> str:
    return json.dumps(
        {"fileType": "Plan", "version": 1, "geoFence": fence, "mission": {"items": []}}
    )


SQ = [[-35.36, 149.16], [-35.36, 149.17], [-35.35, 149.17], [-35.35, 149.16]]
HOLE = [[-35.357, 149.163], [-35.357, 149.167], [-35.353, 149.167], [-35.353, 149.163]]


def test_geofence_import_inclusion_exclusion_and_circle() -> None:
    area = read_plan_geofence(
        plan(
            {
                "version": 2,
                "polygons": [
                    {"inclusion": True, "polygon": SQ, "version": 1},
                    {"inclusion": False, "polygon": HOLE, "version": 1},
                ],
                "circles": [
                    {
                        "circle": {"center": [-35.30, 149.16], "radius": 300.0},
                        "inclusion": True,
                        "version": 1,
                    }
                ],
            }
        )
    )
    assert len(area.include) == 2 and len(area.exclude) == 1
    assert area.contains(-35.358, 149.161) and not area.contains(-35.355, 149.165)
    assert area.contains(-35.30, 149.16)
    lon, lat, _ = GEOD.fwd(149.16, -35.30, 90.0, 290.0)
    assert area.contains(lat, lon)
    lon, lat, _ = GEOD.fwd(149.16, -35.30, 90.0, 310.0)
    assert not area.contains(lat, lon)
    circle_area = math.pi * 300.0**2
    sq_only = read_plan_geofence(
        plan({"polygons": [{"polygon": SQ}, {"inclusion": False, "polygon": HOLE}]})
    )
    assert area.area_m2 - sq_only.area_m2 == pytest.approx(circle_area, rel=0.01)


def test_geofence_import_old_single_polygon_form() -> None:
    area = read_plan_geofence(plan({"version": 1, "polygon": SQ}))
    assert len(area.include) == 1


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{", "not valid JSON"),
        (json.dumps({"fileType": "Mission"}), "fileType"),
        (json.dumps({"fileType": "Plan"}), "no geoFence"),
        (plan({"polygons": [], "circles": []}), "no inclusion"),
        (plan({"polygons": [{"inclusion": False, "polygon": SQ}]}), "no inclusion"),
        (plan({"polygons": [{"polygon": [[1, "x"], [2, 3], [3, 4]]}]}), "polygons\\[0\\]"),
        (plan({"polygons": [{"inclusion": True}]}), "polygons\\[0\\]"),
        (plan({"circles": [{"circle": {"center": [0, 0]}}]}), "circles\\[0\\]"),
        (plan({"circles": [{"circle": {"center": [0, 0], "radius": -3}}]}), "radius"),
    ],
)
def test_bad_plan_files_are_refused_precisely(text: str, message: str) -> None:
    with pytest.raises(GeoError, match=message):
        read_plan_geofence(text)


def test_bad_route_parameters_are_refused() -> None:
    with pytest.raises(GeoError, match="firmware"):
        mission_items([], (0.0, 0.0, 0.0), firmware="inav")
    with pytest.raises(GeoError, match="not finite"):
        mission_items([Waypoint(float("nan"), 0.0, 10.0)], (0.0, 0.0, 0.0))
    with pytest.raises(GeoError, match="WPL"):
        read_wpl("QGC WPL 100\n")
    with pytest.raises(GeoError, match="line 2"):
        read_wpl("QGC WPL 110\n0\t1\t0\t16\n")
