"""Coverage grid: round trips, distances against pyproj.Geod, hemispheres, UTM zone
boundaries, the antimeridian, rotation, no-go cells and refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pyproj import Geod

from geo import MAX_RADIUS_M, CoverageGrid, GeoError, LocalProjection, MissionArea

GEOD = Geod(ellps="WGS84")

# (name, lat, lon): places a grid must handle; each grid is 40 x 50 cells of 25 m.
PLACES = [
    ("amatrice", 42.6294, 13.2893),
    ("sydney (south, east)", -33.8688, 151.2093),
    ("santiago (south, west)", -33.4489, -70.6693),
    ("null island (equator, prime meridian)", -0.0005, -0.0006),
    ("UTM 31/32 boundary at 6E", 48.0, 5.9940),
    ("UTM 59/60 boundary at 174E", -41.29, 173.9940),
    ("antimeridian, Fiji", -16.80, 179.9940),
    ("antimeridian, Chukotka", 65.0, -179.9970),
    ("svalbard (far north)", 78.22, 15.65),
]


def all_cells(grid: CoverageGrid) -> tuple[np.ndarray, np.ndarray]:
    r, c = np.indices(grid.shape)
    return r.ravel(), c.ravel()


@pytest.mark.parametrize(("name", "lat", "lon"), PLACES, ids=[p[0] for p in PLACES])
@pytest.mark.parametrize("rotation", [0.0, 33.0, -120.0])
def test_round_trip_and_geodesic_distances(
    name: str, lat: float, lon: float, rotation: float
) -> None:
    grid = CoverageGrid.from_origin(lat, lon, 40, 50, 25.0, rotation_deg=rotation)
    rows, cols = all_cells(grid)
    lats, lons = grid.cell_centers(rows, cols)

    # every cell centre maps back to its own cell
    r2, c2, inside = grid.to_cells(lats, lons)
    assert inside.all() and np.array_equal(r2, rows) and np.array_equal(c2, cols)

    # local plane round trip < 1 cm at every centre
    e, n = grid.to_local(lats, lons)
    lat2, lon2 = grid.from_local(e, n)
    _, _, d = GEOD.inv(lons, lats, lon2, lat2)
    assert np.max(d) < 0.01

    # the cell centre lies exactly where the grid geometry puts it: distance from the
    # origin corner (computed independently with Geod) equals the plane distance
    olat, olon = grid.origin
    assert (olat, olon) == pytest.approx((lat, lon if lon < 180 else lon - 360), abs=1e-9)
    plane = np.hypot((cols + 0.5) * 25.0, (rows + 0.5) * 25.0)
    _, _, geo_d = GEOD.inv(np.full(lats.shape, olon), np.full(lats.shape, olat), lons, lats)
    assert np.max(np.abs(geo_d - plane) / plane) < 1e-3

    # distances between random pairs of centres agree with Geod to < 0.1 %
    rng = np.random.default_rng(7)
    i, j = rng.integers(0, rows.size, (2, 500))
    keep = i != j
    i, j = i[keep], j[keep]
    plane = 25.0 * np.hypot(rows[i] - rows[j], cols[i] - cols[j])
    _, _, geo_d = GEOD.inv(lons[i], lats[i], lons[j], lats[j])
    assert np.max(np.abs(geo_d - plane) / plane) < 1e-3


def test_rotation_is_clockwise_from_true_north() -> None:
    # 41 x 41 cells: the middle row and column pass through the projection centre
    for rotation in (0.0, 30.0, 90.0, -45.0, 200.0):
        g = CoverageGrid.from_origin(-20.0, 47.5, 41, 41, 10.0, rotation_deg=rotation)
        a = g.cell_center(0, 20)
        b = g.cell_center(40, 20)
        az, _, dist = GEOD.inv(a[1], a[0], b[1], b[0])
        assert dist == pytest.approx(400.0, rel=1e-4)
        assert (az - rotation + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-3)  # rows: grid north
        c = g.cell_center(20, 0)
        d = g.cell_center(20, 40)
        az2, _, _ = GEOD.inv(c[1], c[0], d[1], d[0])
        assert (az2 - rotation - 90 + 180) % 360 - 180 == pytest.approx(
            0.0, abs=1e-3
        )  # cols: grid east


def test_row_zero_is_south_and_col_zero_west_without_rotation() -> None:
    g = CoverageGrid.from_origin(10.0, 20.0, 5, 5, 100.0)
    assert g.cell_center(0, 0)[0] < g.cell_center(4, 0)[0]
    assert g.cell_center(0, 0)[1] < g.cell_center(0, 4)[1]
    just_inside = GEOD.fwd(20.0, 10.0, 45.0, 1.0)
    assert g.to_cell(just_inside[1], just_inside[0]) == (0, 0)
    just_outside = GEOD.fwd(20.0, 10.0, 225.0, 1.0)
    assert g.to_cell(just_outside[1], just_outside[0]) is None


def test_antimeridian_cells_are_continuous() -> None:
    g = CoverageGrid.from_origin(-16.8, 179.99, 4, 40, 50.0)  # 2 km wide, across 180
    lats, lons = g.cell_centers(np.zeros(40, int), np.arange(40))
    assert (lons > 0).any() and (lons < 0).any()
    assert np.all((lons >= -180) & (lons < 180))
    _, _, d = GEOD.inv(lons[:-1], lats[:-1], lons[1:], lats[1:])
    assert np.allclose(d, 50.0, rtol=1e-4)
    for lon in (179.9999, -179.9999, 180.0, -180.0):
        cell = g.to_cell(-16.799, lon)
        assert cell is not None and cell[0] == 2
    assert g.to_cell(-16.799, 180.0) == g.to_cell(-16.799, -180.0)


def test_utm_zone_boundary_needs_no_special_case() -> None:
    # 6 E separates UTM zones 31 and 32; a 4 km grid across it is one continuous plane
    g = CoverageGrid.from_origin(48.0, 5.98, 2, 200, 20.0)
    lats, lons = g.cell_centers(np.zeros(200, int), np.arange(200))
    assert lons.min() < 6.0 < lons.max()
    _, _, d = GEOD.inv(lons[:-1], lats[:-1], lons[1:], lats[1:])
    assert np.allclose(d, 20.0, rtol=1e-4)


def test_large_grid_near_the_size_limit_keeps_distances_within_0_1_percent() -> None:
    # 340 km x 340 km of 2 km cells at 60 N across the antimeridian: corners ~240 km out
    g = CoverageGrid.from_origin(58.5, 177.0, 170, 170, 2000.0, rotation_deg=15.0)
    rows, cols = all_cells(g)
    lats, lons = g.cell_centers(rows, cols)
    rng = np.random.default_rng(1)
    i, j = rng.integers(0, rows.size, (2, 3000))
    keep = i != j
    plane = 2000.0 * np.hypot(rows[i] - rows[j], cols[i] - cols[j])[keep]
    _, _, geo_d = GEOD.inv(lons[i][keep], lats[i][keep], lons[j][keep], lats[j][keep])
    assert np.max(np.abs(geo_d - plane) / plane) < 1e-3
    r2, c2, inside = g.to_cells(lats, lons)
    assert inside.all() and np.array_equal(r2, rows) and np.array_equal(c2, cols)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"lat": 85.0, "lon": 0.0}, "pole"),
        ({"lat": -84.5, "lon": 0.0}, "pole"),
        ({"lat": 91.0, "lon": 0.0}, "latitude"),
        ({"lat": float("nan"), "lon": 0.0}, "finite"),
        ({"rows": 0}, "rows"),
        ({"cols": 2.5}, "cols"),
        ({"cell_size_m": 0.0}, "cell size"),
        ({"cell_size_m": float("inf")}, "cell size"),
        ({"rotation_deg": float("nan")}, "rotation"),
        ({"rows": 600, "cols": 10, "cell_size_m": 1000.0}, "km"),
        ({"rows": 5000, "cols": 5000, "cell_size_m": 1.0}, "cells"),
    ],
)
def test_refused_grids_name_the_problem(kwargs: dict, message: str) -> None:
    args = {
        "lat": 40.0,
        "lon": 10.0,
        "rows": 10,
        "cols": 10,
        "cell_size_m": 10.0,
        "rotation_deg": 0.0,
    }
    args.update(kwargs)
    with pytest.raises(GeoError, match=message) as err:
        CoverageGrid.from_origin(**args)
    assert isinstance(err.value, ValueError)


def test_size_limit_matches_documented_distortion() -> None:
    # tmerc scale error at easting x is ~x^2 / 2R^2: at the limit it is below 0.1 %
    proj = LocalProjection(45.0, 0.0)
    lat, lon = proj.inverse(MAX_RADIUS_M, 0.0)
    lat2, lon2 = proj.inverse(MAX_RADIUS_M, 1000.0)
    _, _, d = GEOD.inv(lon, lat, lon2, lat2)
    assert abs(d - 1000.0) / 1000.0 < 1e-3
    assert abs(d - 1000.0) / 1000.0 > 5e-4  # and the limit is not absurdly conservative


def test_off_grid_points_and_cells() -> None:
    g = CoverageGrid.from_origin(40.0, 10.0, 3, 4, 10.0)
    far = GEOD.fwd(10.0, 40.0, 225.0, 5000.0)
    assert g.to_cell(far[1], far[0]) is None
    r, c, inside = g.to_cells(
        np.array([far[1], np.nan, 40.0001]), np.array([far[0], 10.0, 10.0001])
    )
    assert inside.tolist() == [False, False, True]
    assert r[0] == -1 and c[0] == -1 and r[1] == -1
    with pytest.raises(GeoError):
        g.cell_center(3, 0)
    with pytest.raises(GeoError):
        g.cell_centers(np.array([0, 1]), np.array([0, -1]))
    assert not g.contains(far[1], far[0])
    assert g.contains(*g.cell_center(1, 1))


def test_scalar_and_vector_forms_agree() -> None:
    g = CoverageGrid.from_origin(-33.0, 18.4, 20, 30, 15.0, rotation_deg=12.0)
    rng = np.random.default_rng(3)
    lats = -33.0 + rng.uniform(-0.001, 0.005, 300)
    lons = 18.4 + rng.uniform(-0.001, 0.006, 300)
    r, c, inside = g.to_cells(lats, lons)
    for k in range(300):
        cell = g.to_cell(lats[k], lons[k])
        assert cell == ((int(r[k]), int(c[k])) if inside[k] else None)
        assert g.contains(lats[k], lons[k]) == bool(inside[k])


def test_cell_corners_bound_the_cell() -> None:
    g = CoverageGrid.from_origin(51.5, -0.12, 6, 6, 30.0, rotation_deg=20.0)
    corners = g.cell_corners(2, 3)
    assert len(corners) == 4
    centre = g.cell_center(2, 3)
    for lat, lon in corners:
        _, _, d = GEOD.inv(centre[1], centre[0], lon, lat)
        assert d == pytest.approx(30.0 / math.sqrt(2), rel=1e-5)
    outline = g.outline()
    assert outline[0] == pytest.approx(g.origin)


# -- areas -----------------------------------------------------------------------------


def square_area(proj: LocalProjection, pts_m: list[tuple[float, float]], holes=()) -> MissionArea:
    def ring(pts):
        lat, lon = proj.inverse(np.array([p[0] for p in pts]), np.array([p[1] for p in pts]))
        return list(zip(lat.tolist(), lon.tolist(), strict=True))

    return MissionArea([ring(pts_m)], [ring(h) for h in holes])


def test_from_area_marks_cells_outside_the_polygon_no_go() -> None:
    proj = LocalProjection(42.6294, 13.2893)
    # an L: a 200 m square without its north-east 100 m quadrant, and a 40 m hole
    L = [(-100, -100), (100, -100), (100, 0), (0, 0), (0, 100), (-100, 100)]
    hole = [(-60, -60), (-20, -60), (-20, -20), (-60, -20)]
    area = square_area(proj, L, holes=[hole])
    g = CoverageGrid.from_area(area, 20.0)
    assert g.shape == (10, 10)
    assert int(g.nogo.sum()) == 25 + 4
    assert g.nogo[5:, 5:].all() and not g.nogo[:5, :5][[0, 1, 4], :].any()
    assert g.nogo[2:4, 2:4].all()  # the hole
    # no-go cells are still cells; contains() says whether the point is in the area
    lat, lon = g.cell_center(7, 7)
    assert g.to_cell(lat, lon) == (7, 7) and not g.contains(lat, lon)
    assert g.contains(*g.cell_center(1, 1))
    assert not g.contains(*g.cell_center(2, 2))
    with pytest.raises(ValueError):
        g.nogo[0, 0] = True  # read-only


def test_from_area_rotated_grid_covers_the_polygon() -> None:
    proj = LocalProjection(-12.05, -77.03)
    area = square_area(proj, [(-150, -80), (150, -80), (150, 80), (-150, 80)])
    for rotation in (0.0, 30.0, 90.0, 135.0):
        g = CoverageGrid.from_area(area, 10.0, rotation)
        # every vertex of the area, moved 1 m inwards, lies on the grid
        inner = square_area(proj, [(-149, -79), (149, -79), (149, 79), (-149, 79)]).include[0]
        r, c, inside = g.to_cells(inner[:, 0], inner[:, 1])
        assert inside.all()
        # the free cells cover the area: their count times the cell area ~ the polygon area
        free = int((~g.nogo).sum())
        assert free * 100.0 == pytest.approx(300 * 160, rel=0.06)
    assert CoverageGrid.from_area(area, 10.0, 90.0).shape == (30, 16)


def test_from_area_refuses_cells_larger_than_the_area() -> None:
    proj = LocalProjection(0.5, 0.5)
    thin_l = [
        (0, 0),
        (100, 0),
        (100, 5),
        (5, 5),
        (5, 100),
        (0, 100),
    ]  # one 200 m cell, centre outside
    with pytest.raises(GeoError, match="smaller cells"):
        CoverageGrid.from_area(square_area(proj, thin_l), 200.0)


def test_grid_corners_near_a_pole_are_refused() -> None:
    with pytest.raises(GeoError, match="pole"):
        CoverageGrid.from_origin(83.7, 0.0, 100, 10, 1000.0)  # reaches 84.6 N


# -- properties --------------------------------------------------------------------------

grid_args = st.tuples(
    st.floats(-83.0, 83.0),
    st.floats(-180.0, 180.0, exclude_max=True),
    st.integers(1, 120),
    st.integers(1, 120),
    st.floats(0.5, 400.0),
    st.floats(-180.0, 180.0),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(args=grid_args, data=st.data())
def test_property_cell_center_maps_back_to_its_cell(args, data) -> None:
    lat, lon, rows, cols, size, rot = args
    g = CoverageGrid.from_origin(lat, lon, rows, cols, size, rotation_deg=rot)
    r = data.draw(st.integers(0, rows - 1))
    c = data.draw(st.integers(0, cols - 1))
    assert g.to_cell(*g.cell_center(r, c)) == (r, c)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(args=grid_args, data=st.data(), az=st.floats(0.0, 360.0), frac=st.floats(0.0, 0.49))
def test_property_points_near_a_centre_map_to_its_cell(args, data, az, frac) -> None:
    lat, lon, rows, cols, size, rot = args
    g = CoverageGrid.from_origin(lat, lon, rows, cols, size, rotation_deg=rot)
    r = data.draw(st.integers(0, rows - 1))
    c = data.draw(st.integers(0, cols - 1))
    clat, clon = g.cell_center(r, c)
    plon, plat, _ = GEOD.fwd(clon, clat, az, frac * size)
    assert g.to_cell(plat, plon) == (r, c)


def test_grid_xy_frame() -> None:
    g = CoverageGrid.from_origin(35.0, 139.0, 8, 12, 25.0, rotation_deg=-35.0)
    x, y = g.to_grid_xy(*g.cell_center(3, 7))
    assert (float(x), float(y)) == pytest.approx((7.5 * 25.0, 3.5 * 25.0), abs=1e-6)
    lat, lon = g.from_grid_xy(0.0, 0.0)
    assert (float(lat), float(lon)) == pytest.approx(g.origin, abs=1e-12)
    lat, lon = g.from_grid_xy(np.array([10.0, 290.0]), np.array([190.0, 5.0]))
    r, c, inside = g.to_cells(lat, lon)
    assert r.tolist() == [7, 0] and c.tolist() == [0, 11] and inside.all()


def test_to_geojson_cells_match_cell_corners() -> None:
    proj = LocalProjection(42.6294, 13.2893)
    L = [(-100, -100), (100, -100), (100, 0), (0, 0), (0, 100), (-100, 100)]
    g = CoverageGrid.from_area(square_area(proj, L), 20.0, 10.0)
    doc = g.to_geojson()
    assert len(doc["features"]) == g.rows * g.cols
    f = next(
        f for f in doc["features"] if (f["properties"]["row"], f["properties"]["col"]) == (3, 4)
    )
    ring = f["geometry"]["coordinates"][0]
    assert ring[0] == ring[-1] and len(ring) == 5
    np.testing.assert_allclose(
        [(lat, lon) for lon, lat in ring[:4]], g.cell_corners(3, 4), rtol=1e-9
    )
    assert sum(f["properties"]["nogo"] for f in doc["features"]) == int(g.nogo.sum())
    # the polygons are valid areas (counter-clockwise, the cell's size)
    assert MissionArea.from_geojson(f["geometry"]).area_m2 == pytest.approx(400.0, rel=1e-4)


def test_from_area_across_the_antimeridian() -> None:
    ring = [(-16.80, 179.995), (-16.80, -179.995), (-16.79, -179.995), (-16.79, 179.995)]
    g = CoverageGrid.from_area(MissionArea([ring]), 25.0, rotation_deg=20.0)
    rows, cols = all_cells(g)
    lats, lons = g.cell_centers(rows, cols)
    free = ~g.nogo.ravel()
    assert (lons[free] > 179).any() and (lons[free] < -179).any()
    r2, c2, inside = g.to_cells(lats, lons)
    assert inside.all() and np.array_equal(r2, rows) and np.array_equal(c2, cols)
    _, _, w = GEOD.inv(179.995, -16.795, -179.995, -16.795)
    _, _, h = GEOD.inv(180.0, -16.80, 180.0, -16.79)
    assert free.sum() * 625.0 == pytest.approx(w * h, rel=0.08)
