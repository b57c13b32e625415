"""Mission files: the example loads, round-trips through to_toml, and every malformed
file gives an error that names the file and the field."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from geo import Camera, CoverageGrid, GeoError, MissionFileError
from geo.mission import Mission, load_mission, loads_mission

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "missions" / "amatrice.toml"

# A minimal valid mission, inline polygon (lat, lon) 200 m x 200 m, 20 m cells.
BASE = """
[mission]
id = "t1"

[area]
polygon = [[42.6284998, 13.2880809], [42.6284998, 13.2905191], [42.6303002, 13.2905191], [42.6303002, 13.2880809]]

[grid]
cell_size = 20.0

[[drones]]
id = "a"

[[drones]]
id = "b"
"""


def test_example_mission_loads_and_builds_the_papers_grid() -> None:
    m = load_mission(EXAMPLE)
    assert isinstance(m, Mission)
    assert m.id == "amatrice-demo"
    g = m.grid()
    assert isinstance(g, CoverageGrid) and g.shape == (10, 10) and not g.nogo.any()
    assert g is m.grid()  # built once
    assert m.drone_ids == ("uav1", "uav2", "uav3", "uav4", "uav5")
    assert [d.cover_alt for d in m.drones] == [30.0, 35.0, 40.0, 45.0, 50.0]
    assert [d.transit_alt for d in m.drones] == [40.0, 45.0, 50.0, 55.0, 60.0]
    assert [d.sysid for d in m.drones] == [1, 2, 3, 4, 5]
    assert m.home is not None and m.home.alt_amsl == 955.0
    assert isinstance(m.camera, Camera) and m.camera.hfov_deg == pytest.approx(90.0)
    assert len(m.interest_points) == 1 and m.interest_points[0].label == "collapsed church"
    (cell,) = m.interest_cells()
    assert g.to_cell(m.interest_points[0].lat, m.interest_points[0].lon) == cell
    assert m.speeds.cover == 5.0 and m.acceptance_radius == 2.0
    assert m.area.centre == pytest.approx((42.6294, 13.2893), abs=1e-6)


def test_to_toml_is_self_contained_and_round_trips(tmp_path) -> None:
    m = load_mission(EXAMPLE)
    text = m.to_toml()
    assert "amatrice.geojson" not in text  # the area is inlined
    m2 = loads_mission(text, base_dir=tmp_path)  # nowhere near the GeoJSON file
    for f in (
        "id",
        "cell_size",
        "rotation_deg",
        "altitudes",
        "speeds",
        "acceptance_radius",
        "drones",
        "interest_points",
        "home",
        "description",
    ):
        assert getattr(m2, f) == getattr(m, f), f
    assert m2.grid().shape == m.grid().shape
    assert m2.grid().origin == pytest.approx(m.grid().origin, abs=1e-9)
    assert (m2.grid().nogo == m.grid().nogo).all()
    assert m2.camera is not None and m2.camera.hfov_deg == pytest.approx(90.0)


def test_defaults_work_for_a_minimal_file() -> None:
    m = loads_mission(BASE)
    assert m.grid().shape == (10, 10)
    assert m.altitudes.cover == 30.0 and m.altitudes.transit == 40.0
    assert [d.cover_alt for d in m.drones] == [30.0, 35.0]
    assert m.home is None and m.camera is None and m.interest_points == ()
    assert m.acceptance_radius == 2.0 and m.rotation_deg == 0.0


def test_per_drone_layers_endpoints_and_extra_tables() -> None:
    text = BASE.replace(
        'id = "a"',
        'id = "a"\nsysid = 7\nendpoint = "udpout:127.0.0.1:14550"\ncover_altitude = 60.0',
    )
    text += "\n[sim]\nseed = 3\nspeedup = 4.0\n"
    m = loads_mission(text)
    a = m.drone("a")
    assert (a.sysid, a.endpoint, a.cover_alt) == (7, "udpout:127.0.0.1:14550", 60.0)
    assert m.drone("b").cover_alt == 35.0
    assert m.extra == {"sim": {"seed": 3, "speedup": 4.0}}
    assert loads_mission(m.to_toml()).extra == m.extra
    with pytest.raises(GeoError, match="no drone 'zz'"):
        m.drone("zz")


def test_area_from_kml_and_plan_files(tmp_path) -> None:
    ring = [
        (42.6284998, 13.2880809),
        (42.6284998, 13.2905191),
        (42.6303002, 13.2905191),
        (42.6303002, 13.2880809),
    ]
    coords = " ".join(f"{lon},{lat},0" for lat, lon in ring + ring[:1])
    (tmp_path / "a.kml").write_text(
        '<kml xmlns="http://www.opengis.net/kml/2.2"><Placemark><Polygon><outerBoundaryIs><LinearRing>'
        f"<coordinates>{coords}</coordinates></LinearRing></outerBoundaryIs></Polygon></Placemark></kml>"
    )
    plan = {
        "fileType": "Plan",
        "version": 1,
        "geoFence": {
            "version": 2,
            "circles": [],
            "polygons": [{"inclusion": True, "version": 1, "polygon": [list(p) for p in ring]}],
        },
    }
    (tmp_path / "fence.plan").write_text(json.dumps(plan))
    poly = BASE.split("polygon = ")[1].split("\n")[0]
    for name in ("a.kml", "fence.plan"):
        text = BASE.replace(f"polygon = {poly}", f'file = "{name}"')
        (tmp_path / "m.toml").write_text(text)
        m = load_mission(tmp_path / "m.toml")
        assert m.grid().shape == (10, 10), name


def mutate(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


POLY = BASE.split("polygon = ")[1].split("\n")[0]

MALFORMED = [
    # (name, text, expected message: exact prefix "mission.toml: field: ...")
    ("toml syntax", BASE + "\n[grid\n", "mission.toml: not valid TOML"),
    (
        "negative cover",
        BASE + "\n[altitudes]\ncover = -5\n",
        "mission.toml: altitudes.cover: must be > 0, got -5",
    ),
    (
        "no mission table",
        BASE.replace('[mission]\nid = "t1"\n', ""),
        "mission.toml: mission: missing table",
    ),
    (
        "bad id",
        mutate(BASE, 'id = "t1"', 'id = "t 1/x"'),
        "mission.toml: mission.id: 't 1/x' must match",
    ),
    (
        "id not a string",
        mutate(BASE, 'id = "t1"', "id = 5"),
        "mission.toml: mission.id: must be a string, got int 5",
    ),
    (
        "unknown key",
        mutate(BASE, "cell_size = 20.0", "cell_size = 20.0\ncellsize = 3"),
        "mission.toml: grid.cellsize: unknown key",
    ),
    (
        "missing cell size",
        mutate(BASE, "cell_size = 20.0", ""),
        "mission.toml: grid.cell_size: missing",
    ),
    (
        "zero cell size",
        mutate(BASE, "cell_size = 20.0", "cell_size = 0"),
        "mission.toml: grid.cell_size: must be > 0, got 0",
    ),
    (
        "string cell size",
        mutate(BASE, "cell_size = 20.0", 'cell_size = "20"'),
        "mission.toml: grid.cell_size: must be a number, got a string '20'",
    ),
    (
        "bool speed",
        BASE + "\n[speeds]\ncover = true\n",
        "mission.toml: speeds.cover: must be a number, got a boolean",
    ),
    (
        "rotation range",
        mutate(BASE, "cell_size = 20.0", "cell_size = 20.0\nrotation = 400"),
        "mission.toml: grid.rotation: must be < 360, got 400",
    ),
    (
        "cells larger than area",
        mutate(
            mutate(BASE, "cell_size = 20.0", "cell_size = 500.0"),
            f"polygon = {POLY}",
            "polygon = [[42.6285, 13.2880], [42.6285, 13.2905], [42.62855, 13.2905], [42.62855, 13.28805], "
            "[42.6303, 13.28805], [42.6303, 13.2880]]",
        ),
        "mission.toml: grid: no cell centre of 500 m cells falls inside the area; use smaller cells",
    ),
    (
        "no area",
        mutate(BASE, f"[area]\npolygon = {POLY}\n", ""),
        "mission.toml: area: missing table",
    ),
    (
        "two area sources",
        mutate(BASE, "polygon = ", 'file = "x.geojson"\npolygon = '),
        "mission.toml: area: give exactly one of file, geojson, polygon (got file, polygon)",
    ),
    (
        "missing area file",
        mutate(BASE, f"polygon = {POLY}", 'file = "nope.geojson"'),
        "mission.toml: area.file: ",
    ),
    (
        "bad inline geojson",
        mutate(BASE, f"polygon = {POLY}", 'geojson = \'{"type": "Polygon"}\''),
        "mission.toml: area.geojson: GeoJSON: Polygon needs non-empty 'coordinates'",
    ),
    (
        "polygon not pairs",
        mutate(BASE, f"polygon = {POLY}", "polygon = [[1, 2, 3]]"),
        "mission.toml: area.polygon: must be a list of [lat, lon] number pairs",
    ),
    (
        "polygon at the pole",
        mutate(BASE, f"polygon = {POLY}", "polygon = [[88, 0], [88, 1], [88.1, 1]]"),
        "mission.toml: area.polygon: area ring 0 vertex 0: latitude 88.0000 is within 6 degrees of a pole",
    ),
    ("no drones", BASE.split("[[drones]]")[0], "mission.toml: drones: missing"),
    (
        "duplicate drone",
        mutate(BASE, 'id = "b"', 'id = "a"'),
        "mission.toml: drones[1].id: duplicate 'a' (also drones[0])",
    ),
    (
        "drone id with slash",
        mutate(BASE, 'id = "b"', 'id = "b/c"'),
        "mission.toml: drones[1].id: 'b/c' must match",
    ),
    (
        "sysid range",
        mutate(BASE, 'id = "b"', 'id = "b"\nsysid = 300'),
        "mission.toml: drones[1].sysid: must be an integer in 1..255, got 300",
    ),
    (
        "duplicate sysid",
        mutate(mutate(BASE, 'id = "a"', 'id = "a"\nsysid = 2'), 'id = "b"', 'id = "b"\nsysid = 2'),
        "mission.toml: drones[1].sysid: duplicate 2 (also drones[0])",
    ),
    (
        "shared layer",
        BASE + "\n[altitudes]\nlayer_spacing = 0.0\n",
        "mission.toml: drones[1].cover_altitude: 30 m is drones[0]'s layer too",
    ),
    (
        "endpoint with spaces",
        mutate(BASE, 'id = "b"', 'id = "b"\nendpoint = "udp 1"'),
        "mission.toml: drones[1].endpoint: must be a MAVLink connection string",
    ),
    (
        "drone unknown key",
        mutate(BASE, 'id = "b"', 'id = "b"\naltitude = 3'),
        "mission.toml: drones[1].altitude: unknown key",
    ),
    (
        "acceptance radius",
        BASE + "\n[navigation]\nacceptance_radius = 10.0\n",
        "mission.toml: navigation.acceptance_radius: must be < half the cell size (10), got 10",
    ),
    (
        "home far away",
        BASE + "\n[home]\nlat = -42.6294\nlon = 13.2893\n",
        "mission.toml: home: is 9",
    ),
    (
        "home latitude",
        BASE + "\n[home]\nlat = 142.6\nlon = 13.2893\n",
        "mission.toml: home.lat: must be <= 90, got 142.6",
    ),
    (
        "point outside",
        BASE + "\n[[interest_points]]\nlat = 42.64\nlon = 13.2893\n",
        "mission.toml: interest_points[0]: (42.64, 13.2893) is outside the mission area",
    ),
    (
        "point confidence",
        BASE + "\n[[interest_points]]\nlat = 42.6294\nlon = 13.2893\nconfidence = 1.5\n",
        "mission.toml: interest_points[0].confidence: must be <= 1, got 1.5",
    ),
    (
        "camera both",
        BASE
        + "\n[camera]\nwidth = 640\nheight = 480\nhfov_deg = 90\nK = [[1,0,0],[0,1,0],[0,0,1]]\n",
        "mission.toml: camera: give exactly one of hfov_deg or K",
    ),
    (
        "camera width",
        BASE + "\n[camera]\nwidth = 0\nheight = 480\nhfov_deg = 90\n",
        "mission.toml: camera.width: must be >= 1, got 0",
    ),
    (
        "camera dist",
        BASE
        + "\n[camera]\nwidth = 640\nheight = 480\nK = [[500,0,320],[0,500,240],[0,0,1]]\ndist = [0.1]\n",
        "mission.toml: camera: distortion must have 0, 4, 5 or 8",
    ),
    ("unknown top-level key", "speed = 3\n" + BASE, "mission.toml: speed: unknown key"),
    (
        "table expected",
        "altitudes = 3\n" + BASE,
        "mission.toml: altitudes: must be a table, got int",
    ),
]


@pytest.mark.parametrize(
    ("text", "message"), [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED]
)
def test_malformed_mission_gives_a_precise_error(text: str, message: str) -> None:
    with pytest.raises(MissionFileError) as err:
        loads_mission(text)
    assert str(err.value).startswith(message), str(err.value)
    assert isinstance(err.value, ValueError)
    assert "\n" not in str(err.value)


def test_error_carries_the_field_and_file_name(tmp_path) -> None:
    p = tmp_path / "quake.toml"
    p.write_text(BASE + "\n[altitudes]\ncover = -5\n")
    with pytest.raises(MissionFileError) as err:
        load_mission(p)
    assert err.value.field == "altitudes.cover"
    assert str(err.value) == "quake.toml: altitudes.cover: must be > 0, got -5"
    with pytest.raises(MissionFileError, match="cannot read"):
        load_mission(tmp_path / "missing.toml")


def test_layers_keep_drones_apart_vertically() -> None:
    m = loads_mission(BASE + "\n[altitudes]\ncover = 25\ntransit = 50\nlayer_spacing = 7.5\n")
    assert [d.cover_alt for d in m.drones] == [25.0, 32.5]
    assert [d.transit_alt for d in m.drones] == [50.0, 57.5]
    assert all(math.isfinite(d.cover_alt) for d in m.drones)


def test_byte_order_mark_and_dates_in_extra_tables(tmp_path) -> None:
    p = tmp_path / "bom.toml"
    p.write_bytes(
        b"\xef\xbb\xbf"
        + (BASE + "\n[sim]\nstart = 2026-12-13T20:00:00Z\nday = 2026-12-13\n").encode()
    )
    m = load_mission(p)
    assert str(m.extra["sim"]["day"]) == "2026-12-13"
    assert loads_mission(m.to_toml()).extra == m.extra


def test_mission_and_grid_pickle_for_worker_processes() -> None:
    import pickle

    m = load_mission(EXAMPLE)
    m2 = pickle.loads(pickle.dumps(m))
    assert m2.grid().cell_center(3, 4) == m.grid().cell_center(3, 4)
    assert m2.grid().to_cell(*m.grid().cell_center(9, 9)) == (9, 9)
