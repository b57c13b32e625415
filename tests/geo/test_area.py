"""Mission areas: GeoJSON / KML readers, containment, antimeridian, refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pyproj import Geod

from geo import GeoError, LocalProjection, MissionArea

GEOD = Geod(ellps="WGS84")


def local_ring(proj: LocalProjection, pts) -> list[tuple[float, float]]:
    lat, lon = proj.inverse(
        np.array([p[0] for p in pts], float), np.array([p[1] for p in pts], float)
    )
    return list(zip(lat.tolist(), lon.tolist(), strict=True))


def geojson_polygon(rings_latlon) -> dict:
    return {
        "type": "Polygon",
        "coordinates": [
            [[lon, lat] for lat, lon in r] + [[r[0][1], r[0][0]]] for r in rings_latlon
        ],
    }


PROJ = LocalProjection(-33.45, -70.66)
SQUARE = local_ring(PROJ, [(-100, -100), (100, -100), (100, 100), (-100, 100)])
HOLE = local_ring(PROJ, [(-20, -20), (20, -20), (20, 20), (-20, 20)])


def test_geojson_polygon_with_hole_is_lon_lat_and_excludes_the_hole() -> None:
    area = MissionArea.from_geojson(geojson_polygon([SQUARE, HOLE]))
    assert area.centre == pytest.approx((-33.45, -70.66), abs=1e-6)  # not swapped
    assert len(area.include) == 1 and len(area.exclude) == 1
    assert area.contains(*PROJ.inverse(50.0, 50.0))
    assert not area.contains(*PROJ.inverse(0.0, 0.0))  # in the hole
    assert not area.contains(*PROJ.inverse(150.0, 0.0))
    # area against an independent geodesic polygon area
    lats, lons = zip(*SQUARE, strict=True)
    geod_area, _ = GEOD.polygon_area_perimeter(lons, lats)
    assert area.area_m2 == pytest.approx(abs(geod_area) - 40 * 40, rel=1e-3)


@pytest.mark.parametrize(
    "wrap", ["feature", "collection", "multipolygon", "string", "geometrycollection"]
)
def test_geojson_containers(wrap: str) -> None:
    poly = geojson_polygon([SQUARE])
    doc: object = {
        "feature": {"type": "Feature", "properties": {}, "geometry": poly},
        "collection": {
            "type": "FeatureCollection",
            "features": [
                {"type": "Feature", "properties": {}, "geometry": poly},
                {
                    "type": "Feature",
                    "properties": {},
                    "geometry": {"type": "Point", "coordinates": [0, 0]},
                },
            ],
        },
        "multipolygon": {"type": "MultiPolygon", "coordinates": [poly["coordinates"]]},
        "string": json.dumps(poly),
        "geometrycollection": {"type": "GeometryCollection", "geometries": [poly]},
    }[wrap]
    area = MissionArea.from_geojson(doc)
    assert area.area_m2 == pytest.approx(40000.0, rel=1e-3)


def test_multipolygon_contains_either_part() -> None:
    east = local_ring(PROJ, [(200, 0), (300, 0), (300, 100), (200, 100)])
    area = MissionArea([SQUARE, east])
    pts = [PROJ.inverse(0.0, 0.0), PROJ.inverse(250.0, 50.0), PROJ.inverse(150.0, 50.0)]
    assert [area.contains(*p) for p in pts] == [True, True, False]
    out = area.to_geojson()
    assert out["geometry"]["type"] == "MultiPolygon"
    assert MissionArea.from_geojson(out).area_m2 == pytest.approx(area.area_m2)


def test_to_geojson_round_trip_is_rfc7946() -> None:
    area = MissionArea([SQUARE[::-1]], [HOLE], name="x")  # clockwise input
    doc = area.to_geojson()
    ext, hole = doc["geometry"]["coordinates"]
    assert ext[0] == ext[-1] and hole[0] == hole[-1]

    def signed(r):
        x, y = np.array(r).T
        return np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1])

    assert signed(ext) > 0 > signed(hole)  # exterior counter-clockwise, hole clockwise
    back = MissionArea.from_geojson(doc)
    assert back.area_m2 == pytest.approx(area.area_m2)
    assert json.dumps(doc, allow_nan=False)


KML = """<?xml version="1.0" encoding="UTF-8"?>
<kml xmlns="http://www.opengis.net/kml/2.2"><Document><Folder><Placemark><name>area</name>
<Polygon><outerBoundaryIs><LinearRing><coordinates>
{outer}
</coordinates></LinearRing></outerBoundaryIs>
<innerBoundaryIs><LinearRing><coordinates>{inner}</coordinates></LinearRing></innerBoundaryIs>
</Polygon></Placemark></Folder></Document></kml>"""


def kml_coords(ring) -> str:
    return " ".join(f"{lon},{lat},0" for lat, lon in ring + ring[:1])


def test_kml_polygon_with_inner_boundary() -> None:
    area = MissionArea.from_kml(KML.format(outer=kml_coords(SQUARE), inner=kml_coords(HOLE)))
    ref = MissionArea([SQUARE], [HOLE])
    assert area.area_m2 == pytest.approx(ref.area_m2)
    assert not area.contains(*PROJ.inverse(0.0, 0.0))
    assert area.contains(*PROJ.inverse(60.0, -60.0))


def test_kml_without_namespace_and_2d_coordinates() -> None:
    text = (
        "<kml><Placemark><Polygon><outerBoundaryIs><LinearRing><coordinates>"
        + " ".join(f"{lon},{lat}" for lat, lon in SQUARE)
        + "</coordinates></LinearRing></outerBoundaryIs></Polygon></Placemark></kml>"
    )
    assert MissionArea.from_kml(text).area_m2 == pytest.approx(40000.0, rel=1e-3)


def test_from_file_dispatches_on_suffix(tmp_path) -> None:
    (tmp_path / "a.geojson").write_text(json.dumps(geojson_polygon([SQUARE])))
    (tmp_path / "a.kml").write_text(KML.format(outer=kml_coords(SQUARE), inner=kml_coords(HOLE)))
    assert MissionArea.from_file(tmp_path / "a.geojson").name == "a"
    assert len(MissionArea.from_file(tmp_path / "a.kml").exclude) == 1
    (tmp_path / "a.shp").write_text("")
    with pytest.raises(GeoError, match="unknown area file type"):
        MissionArea.from_file(tmp_path / "a.shp")
    with pytest.raises(GeoError, match="cannot read"):
        MissionArea.from_file(tmp_path / "missing.geojson")


def test_antimeridian_area() -> None:
    ring = [(-16.80, 179.99), (-16.80, -179.99), (-16.79, -179.99), (-16.79, 179.99)]
    area = MissionArea([ring])
    assert abs(area.centre[1]) == pytest.approx(180.0)
    assert area.contains(-16.795, 180.0) and area.contains(-16.795, -179.995)
    assert area.contains(-16.795, 179.995)
    assert not area.contains(-16.795, 179.98) and not area.contains(-16.795, -179.98)
    _, _, w = GEOD.inv(179.99, -16.8, -179.99, -16.8)
    _, _, h = GEOD.inv(179.99, -16.8, 179.99, -16.79)
    assert area.area_m2 == pytest.approx(w * h, rel=1e-3)
    # the same ring written with longitude 180.01 instead of -179.99
    ring2 = [(-16.80, 179.99), (-16.80, 180.01), (-16.79, 180.01), (-16.79, 179.99)]
    assert MissionArea([ring2]).area_m2 == pytest.approx(area.area_m2)


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ("{not json", "not valid JSON"),
        ({"type": "Point", "coordinates": [0, 0]}, "no Polygon"),
        ({"coordinates": []}, "'type'"),
        ({"type": "Polygon"}, "coordinates"),
        ({"type": "Polygon", "coordinates": [[[0, 0], [1, 0]]]}, "3 distinct"),
        ({"type": "Polygon", "coordinates": [[[0, 0], ["a", 1], [1, 1]]]}, "position 1"),
        (
            {"type": "Polygon", "coordinates": [[[0, 0], [0, 0.001], [0, 0.002], [0, 0]]]},
            "zero area",
        ),
        ({"type": "Polygon", "coordinates": [[[0, 89], [1, 89], [1, 89.1]]]}, "pole"),
        ({"type": "Polygon", "coordinates": [[[0, 0], [6, 0], [6, 6]]]}, "km"),
        ({"type": "Polygon", "coordinates": [[[0, 95], [1, 0], [1, 1]]]}, "latitude"),
        ({"type": "FeatureCollection"}, "features"),
    ],
)
def test_malformed_geojson_is_refused_precisely(doc, message: str) -> None:
    with pytest.raises(GeoError, match=message):
        MissionArea.from_geojson(doc)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("<kml><Polygon>", "not well-formed"),
        ("<kml><Placemark/></kml>", "no Polygon"),
        (
            "<kml><Polygon><outerBoundaryIs><LinearRing><coordinates>1,2 x,y 3,4</coordinates>"
            "</LinearRing></outerBoundaryIs></Polygon></kml>",
            "bad coordinate",
        ),
    ],
)
def test_malformed_kml_is_refused_precisely(text: str, message: str) -> None:
    with pytest.raises(GeoError, match=message):
        MissionArea.from_kml(text)


def test_exclusions_covering_everything_are_refused() -> None:
    with pytest.raises(GeoError, match="exclusions"):
        MissionArea([HOLE], [SQUARE])


def test_contains_points_is_vectorised_and_matches_scalar() -> None:
    area = MissionArea([SQUARE], [HOLE])
    rng = np.random.default_rng(0)
    e, n = rng.uniform(-150, 150, (2, 400))
    lat, lon = PROJ.inverse(e, n)
    vec = area.contains_points(lat, lon)
    expected = (np.abs(e) < 100) & (np.abs(n) < 100) & ~((np.abs(e) < 20) & (np.abs(n) < 20))
    near_edge = (np.abs(np.abs(e) - 100) < 0.05) | (np.abs(np.abs(n) - 100) < 0.05)
    near_edge |= (np.abs(np.abs(e) - 20) < 0.05) | (np.abs(np.abs(n) - 20) < 0.05)
    assert np.array_equal(vec[~near_edge], expected[~near_edge])
    assert [area.contains(a, b) for a, b in zip(lat[:50], lon[:50], strict=True)] == vec[
        :50
    ].tolist()


def test_self_intersecting_ring_is_refused() -> None:
    bowtie = local_ring(PROJ, [(-100, -100), (100, 100), (100, -100), (-100, 100)])
    with pytest.raises(GeoError, match="edges 0 and 2 cross"):
        MissionArea([bowtie])
    bad_hole = local_ring(PROJ, [(-20, -20), (20, 20), (20, -20), (-20, 20)])
    with pytest.raises(GeoError, match="exclusion 0: edges 0 and 2 cross"):
        MissionArea([SQUARE], [bad_hole])
    # a concave (but simple) ring is fine, including touching-free spikes
    comb = local_ring(
        PROJ, [(0, 0), (100, 0), (100, 50), (60, 50), (60, 10), (40, 10), (40, 50), (0, 50)]
    )
    assert MissionArea([comb]).area_m2 == pytest.approx(100 * 50 - 20 * 40, rel=1e-3)
