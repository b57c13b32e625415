"""The coverage grid: the (row, col) world the policy plans in, tied to WGS84.

A grid is ``rows x cols`` square cells of ``cell_size`` metres on the local plane of
geo.projection (transverse Mercator centred on the area). Its axes are rotated by
``rotation_deg`` clockwise from true north (at the projection centre): rows grow along the
grid's north axis (bearing ``rotation_deg``), cols along its east axis (bearing
``rotation_deg + 90``). Cell (0, 0) has the grid origin as its corner; cell (r, c) spans
``[c, c+1) x [r, r+1)`` cell sizes from it. With rotation 0, row 0 is the southern row and
col 0 the western column.

Cells whose centre lies outside the mission area polygon are no-go (``grid.nogo``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from geo.area import MissionArea
from geo.errors import GeoError
from geo.limits import MAX_GRID_CELLS
from geo.projection import MAX_ABS_LAT_DEG, LocalProjection

#: A grid cell, ``(row, col)`` integers, row 0 at the grid origin: the one cell type of the
#: project (the coverage world, the planner, the bus and the service use it).
Cell = tuple[int, int]

#: Largest number of cells a grid may have: the one limit in geo.limits (what the service
#: and the bus can carry), checked before any per-cell array is built.
MAX_CELLS = MAX_GRID_CELLS
# An extent within 1 % of a cell of a whole number of cells gets that number (a 200.02 m wide
# area of 20 m cells, e.g. from vertices rounded to 1e-7 degrees, is 10 cells, not 11).
_CEIL_TOL = 0.01


def _check_size(rows: int, cols: int, cell_size: float, rotation_deg: float) -> None:
    for name, v in (("rows", rows), ("cols", cols)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise GeoError(f"grid: {name} must be an integer >= 1, got {v!r}")
    if not (isinstance(cell_size, int | float) and math.isfinite(cell_size) and cell_size > 0):
        raise GeoError(f"grid: cell size must be a finite number > 0 metres, got {cell_size!r}")
    if not (isinstance(rotation_deg, int | float) and math.isfinite(rotation_deg)):
        raise GeoError(f"grid: rotation must be a finite number of degrees, got {rotation_deg!r}")
    if rows * cols > MAX_CELLS:
        raise GeoError(
            f"grid: {rows} x {cols} = {rows * cols} cells is more than {MAX_CELLS}; use larger cells"
        )


class CoverageGrid:
    """Square cells on the area's local plane, (row, col) <-> WGS84 (lat, lon).

    Build one with ``from_origin`` or ``from_area``. Scalar methods (``to_cell``,
    ``cell_center``, ``contains``) and their vectorised forms (``to_cells``,
    ``cell_centers``, ``contains_points``) share one implementation.
    """

    def __init__(
        self,
        projection: LocalProjection,
        rows: int,
        cols: int,
        cell_size: float,
        rotation_deg: float,
        origin_local: tuple[float, float],
        area: MissionArea | None = None,
    ) -> None:
        """Low-level constructor: ``origin_local`` is the (east, north) of the corner of
        cell (0, 0) on ``projection``. Prefer ``from_origin`` / ``from_area``."""
        _check_size(rows, cols, cell_size, rotation_deg)
        self.projection = projection
        self.rows = int(rows)
        self.cols = int(cols)
        self.cell_size = float(cell_size)
        self.rotation_deg = float(rotation_deg)
        self.area = area
        th = math.radians(self.rotation_deg)
        self._cos, self._sin = math.cos(th), math.sin(th)
        self._e0, self._n0 = float(origin_local[0]), float(origin_local[1])
        ce, cn = self._grid_to_plane(
            np.array([0.0, self.cols, self.cols, 0.0]) * self.cell_size,
            np.array([0.0, 0.0, self.rows, self.rows]) * self.cell_size,
        )
        projection.check_extent(ce, cn, "grid")
        corner_lat, _ = projection.inverse(ce, cn)
        if np.abs(corner_lat).max() > MAX_ABS_LAT_DEG:
            raise GeoError(
                f"grid: reaches latitude {corner_lat[np.abs(corner_lat).argmax()]:.3f}, within "
                f"{90 - MAX_ABS_LAT_DEG:.0f} degrees of a pole (beyond +/-{MAX_ABS_LAT_DEG:.0f} "
                "is not supported)"
            )
        if area is None:
            nogo = np.zeros((self.rows, self.cols), dtype=bool)
        else:
            r, c = np.indices((self.rows, self.cols))
            e, n = self._grid_to_plane((c + 0.5) * self.cell_size, (r + 0.5) * self.cell_size)
            if area.projection is projection:
                nogo = ~area.contains_local(e, n)
            else:
                nogo = ~area.contains_points(*projection.inverse(e, n))
            if nogo.all():
                raise GeoError(
                    f"grid: no cell centre of {self.cell_size:g} m cells falls inside the area; "
                    "use smaller cells"
                )
        nogo.setflags(write=False)
        self.nogo = nogo

    # -- constructors -----------------------------------------------------------------

    @classmethod
    def from_origin(
        cls,
        lat: float,
        lon: float,
        rows: int,
        cols: int,
        cell_size_m: float,
        rotation_deg: float = 0.0,
    ) -> CoverageGrid:
        """Grid whose cell (0, 0) has its corner at (lat, lon); no cell is no-go.

        The projection is centred on the grid's centre (and ``rotation_deg`` measured from
        true north there), found by walking half the grid from the origin along the rotated
        axes, repeated until the centre moves less than 0.1 mm."""
        _check_size(rows, cols, cell_size_m, rotation_deg)
        th = math.radians(rotation_deg)
        hx, hy = 0.5 * cols * cell_size_m, 0.5 * rows * cell_size_m
        proj = LocalProjection(lat, lon)
        for _ in range(8):
            e0, n0 = proj.forward(lat, lon)
            ce = e0 + hx * math.cos(th) + hy * math.sin(th)
            cn = n0 - hx * math.sin(th) + hy * math.cos(th)
            if math.hypot(ce, cn) < 1e-4:
                break
            clat, clon = proj.inverse(ce, cn)
            proj = LocalProjection(float(clat), float(clon))
        e0, n0 = proj.forward(lat, lon)
        return cls(proj, rows, cols, cell_size_m, rotation_deg, (float(e0), float(n0)))

    @classmethod
    def from_area(
        cls, area: MissionArea, cell_size_m: float, rotation_deg: float = 0.0
    ) -> CoverageGrid:
        """Smallest grid of ``cell_size_m`` cells, rotated by ``rotation_deg``, that covers
        the area's bounding box (centred on it); cells whose centre is outside the area
        polygon are no-go. Uses the area's projection."""
        if not isinstance(area, MissionArea):
            raise GeoError(f"grid: from_area needs a MissionArea, got {type(area).__name__}")
        _check_size(1, 1, cell_size_m, rotation_deg)
        th = math.radians(rotation_deg)
        cos, sin = math.cos(th), math.sin(th)
        pts = np.concatenate(area.local_rings()[0])
        x = pts[:, 0] * cos - pts[:, 1] * sin
        y = pts[:, 0] * sin + pts[:, 1] * cos
        w, h = float(x.max() - x.min()), float(y.max() - y.min())
        cols = max(1, math.ceil(w / cell_size_m - _CEIL_TOL))
        rows = max(1, math.ceil(h / cell_size_m - _CEIL_TOL))
        _check_size(rows, cols, cell_size_m, rotation_deg)
        x0 = 0.5 * (x.max() + x.min()) - 0.5 * cols * cell_size_m
        y0 = 0.5 * (y.max() + y.min()) - 0.5 * rows * cell_size_m
        origin = (x0 * cos + y0 * sin, -x0 * sin + y0 * cos)
        return cls(area.projection, rows, cols, cell_size_m, rotation_deg, origin, area=area)

    # -- plane <-> grid ---------------------------------------------------------------

    def _plane_to_grid(self, e: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        de, dn = e - self._e0, n - self._n0
        return de * self._cos - dn * self._sin, de * self._sin + dn * self._cos

    def _grid_to_plane(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._e0 + x * self._cos + y * self._sin, self._n0 - x * self._sin + y * self._cos

    # -- public API -------------------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols)."""
        return self.rows, self.cols

    @property
    def centre(self) -> tuple[float, float]:
        """(lat, lon) of the projection centre (the origin of ``to_local``)."""
        return self.projection.lat0, self.projection.lon0

    @property
    def origin(self) -> tuple[float, float]:
        """(lat, lon) of the corner of cell (0, 0)."""
        lat, lon = self.projection.inverse(self._e0, self._n0)
        return float(lat), float(lon)

    def to_local(self, lat, lon):
        """(lat, lon) -> (east, north) metres from ``centre`` on the grid's local plane
        (transverse Mercator, see geo.projection). Scalars or arrays."""
        return self.projection.forward(lat, lon)

    def from_local(self, east, north):
        """Inverse of ``to_local``: (east, north) metres -> (lat, lon)."""
        return self.projection.inverse(east, north)

    def to_grid_xy(self, lat, lon):
        """(lat, lon) -> (x, y) metres from the origin corner along the grid's east (cols)
        and north (rows) axes: cell (r, c) spans x in [c, c+1) and y in [r, r+1) cell sizes."""
        e, n = self.projection.forward(np.asarray(lat, dtype=float), np.asarray(lon, dtype=float))
        return self._plane_to_grid(np.asarray(e), np.asarray(n))

    def from_grid_xy(self, x, y):
        """Inverse of ``to_grid_xy``: grid-frame metres -> (lat, lon)."""
        return self.projection.inverse(
            *self._grid_to_plane(np.asarray(x, float), np.asarray(y, float))
        )

    def to_cells(self, lats, lons) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised (lat, lon) -> (rows, cols, inside) int64/int64/bool arrays.

        ``inside`` is False for points off the grid (or non-finite); their row/col are the
        cell they would fall in, clipped to [-1, rows] / [-1, cols]."""
        x, y = self.to_grid_xy(lats, lons)
        s = self.cell_size
        c = np.clip(np.nan_to_num(np.floor(x / s), nan=-1.0), -1, self.cols).astype(np.int64)
        r = np.clip(np.nan_to_num(np.floor(y / s), nan=-1.0), -1, self.rows).astype(np.int64)
        inside = (r >= 0) & (r < self.rows) & (c >= 0) & (c < self.cols)
        return r, c, inside

    def to_cell(self, lat: float, lon: float) -> Cell | None:
        """The (row, col) containing (lat, lon), or None off the grid (no-go cells count)."""
        r, c, inside = self.to_cells(np.array([lat], float), np.array([lon], float))
        return (int(r[0]), int(c[0])) if inside[0] else None

    def cell_centers(self, rows, cols) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised (rows, cols) -> (lats, lons) of the cell centres. Raises GeoError
        for cells off the grid."""
        r = np.asarray(rows)
        c = np.asarray(cols)
        if r.size and (r.min() < 0 or r.max() >= self.rows or c.min() < 0 or c.max() >= self.cols):
            raise GeoError(f"grid: cell(s) off the {self.rows} x {self.cols} grid")
        e, n = self._grid_to_plane((c + 0.5) * self.cell_size, (r + 0.5) * self.cell_size)
        lat, lon = self.projection.inverse(e, n)
        return np.asarray(lat), np.asarray(lon)

    def cell_center(self, row: int, col: int) -> tuple[float, float]:
        """(lat, lon) of the centre of cell (row, col); GeoError off the grid."""
        lat, lon = self.cell_centers(np.array([row]), np.array([col]))
        return float(lat[0]), float(lon[0])

    def cell_corners(self, row: int, col: int) -> list[tuple[float, float]]:
        """The cell's four corners as (lat, lon), counter-clockwise from its origin corner."""
        self.cell_center(row, col)  # validates
        x = (col + np.array([0.0, 1.0, 1.0, 0.0])) * self.cell_size
        y = (row + np.array([0.0, 0.0, 1.0, 1.0])) * self.cell_size
        lat, lon = self.projection.inverse(*self._grid_to_plane(x, y))
        return [(float(a), float(b)) for a, b in zip(lat, lon, strict=True)]

    def outline(self) -> list[tuple[float, float]]:
        """The grid's four outer corners as (lat, lon), counter-clockwise from the origin."""
        x = np.array([0.0, self.cols, self.cols, 0.0]) * self.cell_size
        y = np.array([0.0, 0.0, self.rows, self.rows]) * self.cell_size
        lat, lon = self.projection.inverse(*self._grid_to_plane(x, y))
        return [(float(a), float(b)) for a, b in zip(lat, lon, strict=True)]

    def contains_points(self, lats, lons) -> np.ndarray:
        """Vectorised ``contains``: on the grid and inside the mission area polygon."""
        lats = np.asarray(lats, dtype=float)
        lons = np.asarray(lons, dtype=float)
        _, _, inside = self.to_cells(lats, lons)
        if self.area is not None:
            inside &= self.area.contains_points(lats, lons)
        return inside

    def contains(self, lat: float, lon: float) -> bool:
        """True when (lat, lon) is on the grid and inside the mission area polygon."""
        return bool(self.contains_points(np.array([lat]), np.array([lon]))[0])

    def to_geojson(self) -> dict[str, Any]:
        """The cells as a GeoJSON FeatureCollection of polygons ([lon, lat], closed,
        counter-clockwise) with ``row``, ``col`` and ``nogo`` properties: to look at the
        grid in QGIS, geojson.io or Google Earth."""
        r, c = np.indices(self.shape)
        r, c = r.ravel(), c.ravel()
        dx = np.array([0.0, 1.0, 1.0, 0.0, 0.0])
        dy = np.array([0.0, 0.0, 1.0, 1.0, 0.0])
        x = (c[:, None] + dx) * self.cell_size
        y = (r[:, None] + dy) * self.cell_size
        lat, lon = self.projection.inverse(*self._grid_to_plane(x, y))
        feats = [
            {
                "type": "Feature",
                "properties": {
                    "row": int(r[k]),
                    "col": int(c[k]),
                    "nogo": bool(self.nogo[r[k], c[k]]),
                },
                "geometry": {
                    "type": "Polygon",
                    "coordinates": [np.column_stack([lon[k], lat[k]]).tolist()],
                },
            }
            for k in range(r.size)
        ]
        return {"type": "FeatureCollection", "features": feats}

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able description (for status messages and logs)."""
        lat, lon = self.origin
        return {
            "origin": [lat, lon],
            "centre": list(self.centre),
            "rows": self.rows,
            "cols": self.cols,
            "cell_size": self.cell_size,
            "rotation_deg": self.rotation_deg,
            "nogo_cells": int(self.nogo.sum()),
        }

    def __repr__(self) -> str:
        return (
            f"CoverageGrid(rows={self.rows}, cols={self.cols}, cell_size={self.cell_size:g}, "
            f"rotation_deg={self.rotation_deg:g}, origin={self.origin}, nogo={int(self.nogo.sum())})"
        )
