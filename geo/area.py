"""Mission area: the polygon(s) the swarm must cover, from GeoJSON, KML or a QGC geofence.

Positions inside geo are (lat, lon) degrees; GeoJSON and KML write (lon, lat) and are
converted here, at the edge. An area is a set of inclusion rings minus a set of exclusion
rings (GeoJSON holes, QGC exclusion fences). Containment is tested on the area's local
plane (geo.projection), where the ring edges are straight lines; at the sizes geo accepts
that is the geodesic between the vertices to within centimetres per kilometre of edge.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np

from geo.errors import GeoError
from geo.projection import LocalProjection, check_latlon, normalize_lon, unwrap_lons

LatLon = tuple[float, float]


def _ring(points: Iterable[Sequence[float]], what: str) -> np.ndarray:
    """A (K, 2) float array of (lat, lon), closing vertex dropped, validated."""
    try:
        arr = np.array([(float(p[0]), float(p[1])) for p in points], dtype=float)
    except (TypeError, ValueError, IndexError) as exc:
        raise GeoError(f"{what}: vertices must be (lat, lon) number pairs") from exc
    if arr.ndim != 2 or len(arr) == 0:
        raise GeoError(f"{what}: a ring needs at least 3 vertices, got 0")
    if len(arr) > 1 and np.array_equal(arr[0], arr[-1]):
        arr = arr[:-1]
    for i, (lat, lon) in enumerate(arr):
        check_latlon(lat, lon, f"{what} vertex {i}")
    distinct = {(round(a, 12), round(b, 12)) for a, b in arr}
    if len(distinct) < 3:
        raise GeoError(f"{what}: a ring needs at least 3 distinct vertices, got {len(distinct)}")
    return arr


def _shoelace(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


#: Rings with more vertices than this are not checked for self-intersection (O(n^2)).
SELF_CROSSING_CHECK_MAX = 2000


def _self_crossing(xy: np.ndarray) -> tuple[int, int] | None:
    """First pair (i, j) of non-adjacent edges of a ring that properly cross, or None.
    Edge i runs from vertex i to vertex i + 1 (mod n)."""
    n = len(xy)
    if n < 4 or n > SELF_CROSSING_CHECK_MAX:
        return None
    a, b = xy, np.roll(xy, -1, axis=0)

    def orient(p, q, r):  # sign of the cross product (q - p) x (r - p), pairwise
        return np.sign(
            (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1])
            - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])
        )

    A, B = a[:, None, :], b[:, None, :]
    C, D = a[None, :, :], b[None, :, :]
    cross = (orient(A, B, C) * orient(A, B, D) < 0) & (orient(C, D, A) * orient(C, D, B) < 0)
    i, j = np.triu_indices(n, k=2)
    adjacent = (i == 0) & (j == n - 1)
    hits = np.flatnonzero(cross[i, j] & ~adjacent)
    return (int(i[hits[0]]), int(j[hits[0]])) if hits.size else None


def points_in_ring(x: np.ndarray, y: np.ndarray, ring_xy: np.ndarray) -> np.ndarray:
    """Even-odd (crossing number) test of plane points against one ring, vectorised."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    inside = np.zeros(np.broadcast(x, y).shape, dtype=bool)
    xs, ys = ring_xy[:, 0], ring_xy[:, 1]
    for xi, yi, xj, yj in zip(xs, ys, np.roll(xs, 1), np.roll(ys, 1), strict=True):
        if yi == yj:
            continue  # a horizontal edge never crosses the ray
        crosses = (yi > y) != (yj > y)
        x_cross = xi + (xj - xi) * (y - yi) / (yj - yi)
        inside ^= crosses & (x < x_cross)
    return inside


class MissionArea:
    """Polygon(s) to cover: inclusion rings minus exclusion rings, in WGS84 (lat, lon).

    ``MissionArea([[(lat, lon), ...]], exclude=[[...]])``; or the readers
    ``from_geojson``, ``from_kml``, ``from_file`` (.geojson/.json, .kml, .plan geofence).
    ``centre`` is the centre of the bounding box and the origin of ``projection``.
    Raises GeoError for malformed rings, areas near the poles or wider than the
    projection's size limit (geo.projection.MAX_RADIUS_M).
    """

    def __init__(
        self,
        include: Sequence[Iterable[Sequence[float]]],
        exclude: Sequence[Iterable[Sequence[float]]] = (),
        name: str = "",
    ) -> None:
        if _is_single_ring(include):
            include = [include]
        rings = [_ring(r, f"area ring {i}") for i, r in enumerate(include)]
        if not rings:
            raise GeoError("area: needs at least one polygon")
        holes = [_ring(r, f"area exclusion {i}") for i, r in enumerate(exclude)]
        ref = float(rings[0][0, 1])
        for r in rings + holes:  # keep longitudes continuous across the antimeridian
            r[:, 1] = unwrap_lons(r[:, 1], ref)
        allpts = np.concatenate(rings)
        lat0 = 0.5 * (allpts[:, 0].min() + allpts[:, 0].max())
        lon0 = 0.5 * (allpts[:, 1].min() + allpts[:, 1].max())
        self.name = name
        self.projection = LocalProjection(lat0, lon0)
        for r in rings + holes:
            r[:, 1] = normalize_lon(r[:, 1])
            r.setflags(write=False)
        self._include = tuple(rings)
        self._exclude = tuple(holes)
        self._inc_xy = tuple(self._to_xy(r) for r in rings)
        self._exc_xy = tuple(self._to_xy(r) for r in holes)
        for kind, xys in (("ring", self._inc_xy), ("exclusion", self._exc_xy)):
            for i, xy in enumerate(xys):
                self.projection.check_extent(xy[:, 0], xy[:, 1], f"area {kind} {i}")
                crossing = _self_crossing(xy)
                if crossing is not None:
                    raise GeoError(
                        f"area {kind} {i}: edges {crossing[0]} and {crossing[1]} cross "
                        "(the polygon must not intersect itself)"
                    )
                if abs(_shoelace(xy)) < 1e-6:
                    raise GeoError(f"area {kind} {i}: has zero area")
        self.area_m2 = sum(abs(_shoelace(xy)) for xy in self._inc_xy) - sum(
            abs(_shoelace(xy)) for xy in self._exc_xy
        )
        if self.area_m2 <= 0:
            raise GeoError("area: the exclusions cover the whole area")

    def _to_xy(self, ring: np.ndarray) -> np.ndarray:
        e, n = self.projection.forward(ring[:, 0], ring[:, 1])
        xy = np.column_stack([e, n])
        xy.setflags(write=False)
        return xy

    # -- geometry ---------------------------------------------------------------------

    @property
    def centre(self) -> LatLon:
        """(lat, lon) of the bounding-box centre: the origin of ``projection``."""
        return self.projection.lat0, self.projection.lon0

    @property
    def include(self) -> tuple[np.ndarray, ...]:
        """Inclusion rings, each a read-only (K, 2) array of (lat, lon), not closed."""
        return self._include

    @property
    def exclude(self) -> tuple[np.ndarray, ...]:
        """Exclusion rings (holes, no-fly polygons), same form as ``include``."""
        return self._exclude

    def local_rings(self) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
        """(include, exclude) rings as (K, 2) east/north metres on ``projection``."""
        return self._inc_xy, self._exc_xy

    def contains_local(self, east: np.ndarray, north: np.ndarray) -> np.ndarray:
        """Vectorised containment of points given on ``projection`` (metres)."""
        east = np.asarray(east, dtype=float)
        north = np.asarray(north, dtype=float)
        inside = np.zeros(np.broadcast(east, north).shape, dtype=bool)
        for xy in self._inc_xy:
            inside |= points_in_ring(east, north, xy)
        for xy in self._exc_xy:
            inside &= ~points_in_ring(east, north, xy)
        return inside

    def contains_points(self, lats: np.ndarray, lons: np.ndarray) -> np.ndarray:
        """Vectorised containment of (lat, lon) arrays: a bool array."""
        e, n = self.projection.forward(np.asarray(lats, float), np.asarray(lons, float))
        return self.contains_local(e, n)

    def contains(self, lat: float, lon: float) -> bool:
        """True when (lat, lon) is inside an inclusion ring and outside every exclusion."""
        return bool(self.contains_points(np.array([lat]), np.array([lon]))[0])

    def __repr__(self) -> str:
        return (
            f"MissionArea(name={self.name!r}, rings={len(self._include)}, "
            f"exclusions={len(self._exclude)}, centre={self.centre}, area_m2={self.area_m2:.0f})"
        )

    # -- readers and writers ----------------------------------------------------------

    @classmethod
    def from_geojson(cls, doc: dict[str, Any] | str, name: str = "") -> MissionArea:
        """Area from a GeoJSON Polygon, MultiPolygon, Feature, FeatureCollection or
        GeometryCollection (dict or JSON text). Positions are [lon, lat(, alt)]; polygon
        holes become exclusions; other geometry types are ignored."""
        if isinstance(doc, str):
            try:
                doc = json.loads(doc)
            except json.JSONDecodeError as exc:
                raise GeoError(f"GeoJSON: not valid JSON ({exc.msg}, line {exc.lineno})") from exc
        include: list[list[LatLon]] = []
        exclude: list[list[LatLon]] = []
        _collect_geojson(doc, include, exclude, "GeoJSON")
        if not include:
            raise GeoError("GeoJSON: contains no Polygon or MultiPolygon")
        return cls(include, exclude, name=name)

    def to_geojson(self) -> dict[str, Any]:
        """A GeoJSON Feature (Polygon, or MultiPolygon for several rings), [lon, lat]
        positions, closed rings, exterior counter-clockwise (RFC 7946)."""

        def ring(r: np.ndarray, ccw: bool) -> list[list[float]]:
            xy = self._to_xy(r)
            pts = r if (_shoelace(xy) > 0) == ccw else r[::-1]
            coords = [[float(lon), float(lat)] for lat, lon in pts]
            return coords + [coords[0]]

        polys: list[list[list[list[float]]]] = [[ring(r, True)] for r in self._include]
        for hole, hxy in zip(self._exclude, self._exc_xy, strict=True):
            owner = next(
                (
                    i
                    for i, xy in enumerate(self._inc_xy)
                    if points_in_ring(hxy[:1, 0], hxy[:1, 1], xy)[0]
                ),
                0,
            )
            polys[owner].append(ring(hole, False))
        geom: dict[str, Any] = (
            {"type": "Polygon", "coordinates": polys[0]}
            if len(polys) == 1
            else {"type": "MultiPolygon", "coordinates": polys}
        )
        return {"type": "Feature", "properties": {"name": self.name}, "geometry": geom}

    @classmethod
    def from_kml(cls, text: str | bytes, name: str = "") -> MissionArea:
        """Area from the Polygon elements of a KML document (any namespace, any depth).
        outerBoundaryIs rings are included, innerBoundaryIs rings excluded."""
        try:
            root = ET.fromstring(text)
        except ET.ParseError as exc:
            raise GeoError(f"KML: not well-formed XML ({exc})") from exc
        include: list[list[LatLon]] = []
        exclude: list[list[LatLon]] = []
        for poly in (e for e in root.iter() if _local(e.tag) == "Polygon"):
            for boundary in poly:
                kind = _local(boundary.tag)
                if kind not in ("outerBoundaryIs", "innerBoundaryIs"):
                    continue
                for coords in (e for e in boundary.iter() if _local(e.tag) == "coordinates"):
                    pts = _kml_coords(coords.text or "", len(include) + len(exclude))
                    (include if kind == "outerBoundaryIs" else exclude).append(pts)
        if not include:
            raise GeoError("KML: contains no Polygon with an outerBoundaryIs ring")
        return cls(include, exclude, name=name)

    @classmethod
    def from_file(cls, path: str | Path) -> MissionArea:
        """Read an area file, by suffix: .geojson/.json, .kml, or .plan (QGC geofence)."""
        from geo import schema
        from geo.limits import MAX_AREA_FILE_BYTES

        p = Path(path)
        suffix = p.suffix.lower()
        # a regular UTF-8 file of bounded size, read once (not a FIFO, not /dev/zero)
        text = schema.read_text(
            p, where=schema.Where(str(p), None, GeoError), max_bytes=MAX_AREA_FILE_BYTES
        )
        try:
            if suffix in (".geojson", ".json"):
                return cls.from_geojson(
                    schema.loads_json(text, where=schema.Where(error=GeoError), what="GeoJSON"),
                    name=p.stem,
                )
            if suffix == ".kml":
                return cls.from_kml(text.encode("utf-8"), name=p.stem)
            if suffix == ".plan":
                from geo.qgc import read_plan_geofence

                return read_plan_geofence(text, name=p.stem)
        except GeoError as exc:
            raise GeoError(f"{p}: {exc}") from exc
        raise GeoError(
            f"{p}: unknown area file type {suffix!r} (use .geojson, .json, .kml or .plan)"
        )


def _is_single_ring(rings: Any) -> TypeGuard[Iterable[Sequence[float]]]:
    """True for one ring of (lat, lon) pairs rather than a list of rings."""
    try:
        first = rings[0][0]
    except (TypeError, IndexError, KeyError):
        return False
    return isinstance(first, int | float | np.floating | np.integer)


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _kml_coords(text: str, index: int) -> list[LatLon]:
    pts: list[LatLon] = []
    for tup in text.split():
        parts = tup.split(",")
        try:
            lon, lat = float(parts[0]), float(parts[1])
        except (ValueError, IndexError) as exc:
            raise GeoError(
                f"KML: ring {index}: bad coordinate tuple {tup!r} (want lon,lat[,alt])"
            ) from exc
        pts.append((lat, lon))
    return pts


def _positions(ring: Any, what: str) -> list[LatLon]:
    if not isinstance(ring, list):
        raise GeoError(f"{what}: a ring must be a list of [lon, lat] positions")
    out: list[LatLon] = []
    for i, pos in enumerate(ring):
        if (
            not isinstance(pos, list | tuple)
            or len(pos) < 2
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in pos[:2])
            or not all(math.isfinite(v) for v in pos[:2])
        ):
            raise GeoError(f"{what}: position {i}: must be [lon, lat] numbers, got {pos!r}")
        out.append((float(pos[1]), float(pos[0])))
    return out


def _collect_geojson(doc: Any, include: list, exclude: list, what: str) -> None:
    if not isinstance(doc, dict) or "type" not in doc:
        raise GeoError(f"{what}: must be a GeoJSON object with a 'type'")
    kind = doc["type"]
    if kind == "FeatureCollection":
        feats = doc.get("features")
        if not isinstance(feats, list):
            raise GeoError(f"{what}: FeatureCollection needs a 'features' list")
        for i, f in enumerate(feats):
            _collect_geojson(f, include, exclude, f"{what} features[{i}]")
    elif kind == "Feature":
        if doc.get("geometry") is not None:
            _collect_geojson(doc["geometry"], include, exclude, f"{what} geometry")
    elif kind == "GeometryCollection":
        for i, g in enumerate(doc.get("geometries") or []):
            _collect_geojson(g, include, exclude, f"{what} geometries[{i}]")
    elif kind in ("Polygon", "MultiPolygon"):
        coords = doc.get("coordinates")
        if not isinstance(coords, list) or not coords:
            raise GeoError(f"{what}: {kind} needs non-empty 'coordinates'")
        polys = [coords] if kind == "Polygon" else coords
        if not isinstance(polys, list) or not polys:
            raise GeoError(f"{what}: {kind} needs non-empty 'coordinates'")
        for j, poly in enumerate(polys):
            if not isinstance(poly, list) or not poly:
                raise GeoError(f"{what}: polygon {j}: needs at least an exterior ring")
            include.append(_positions(poly[0], f"{what} polygon {j} exterior"))
            for k, hole in enumerate(poly[1:]):
                exclude.append(_positions(hole, f"{what} polygon {j} hole {k}"))
