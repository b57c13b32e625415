"""The local projection every grid and area uses: transverse Mercator centred on the area.

Choice and why
--------------
``+proj=tmerc +lat_0=<centre lat> +lon_0=<centre lon> +k_0=1`` on the WGS84 ellipsoid
(PROJ's exact Poder/Engsager algorithm):

* no zones: the central meridian is the area's own, so an area that straddles a UTM zone
  boundary is one continuous plane, and PROJ reduces ``lon - lon_0`` to [-180, 180), so an
  area across the antimeridian is too (longitudes 179.9 and -179.9 lie 0.2 degrees apart);
* conformal: a square cell is a square on the ground, whatever its position;
* fast: about 0.2 s per 10^6 points on one core, where PROJ's ellipsoidal azimuthal
  equidistant (which solves a geodesic per point) takes about 0.8 s. to_cells must do
  10^6 points in under 0.5 s, which decided it.

Size limit: the scale factor of tmerc at easting x is k = 1 + x^2 / (2 R^2) (R = 6371 km),
so distances measured on the plane differ from geodesic distances by at most k - 1. At
``MAX_RADIUS_M`` = 250 km that is 0.077 %, inside the 0.1 % the grid promises (0.1 % is
reached at 285 km). Every corner of a grid and every vertex of an area must lie within
``MAX_RADIUS_M`` of the projection centre, and within ``MAX_ABS_LAT_DEG`` of the equator:
near the poles "grid north" and a compass heading stop meaning the same thing and a few
kilometres span tens of degrees of longitude, so such areas are refused with a GeoError.
"""

from __future__ import annotations

import math

import numpy as np
from pyproj import Transformer

from geo.errors import GeoError

#: Largest distance (metres) of any grid corner or area vertex from the projection centre.
MAX_RADIUS_M = 250_000.0
#: Largest |latitude| (degrees) of any point of an area or grid.
MAX_ABS_LAT_DEG = 84.0


def normalize_lon(lon):
    """Longitude(s) reduced to [-180, 180) (values already there are returned unchanged):
    a float for a scalar, else an ndarray."""
    a = np.asarray(lon, dtype=float)
    out = np.where((a >= -180.0) & (a < 180.0), a, (a + 180.0) % 360.0 - 180.0)
    return float(out) if out.ndim == 0 else out


def unwrap_lons(lons: np.ndarray, ref: float) -> np.ndarray:
    """Longitudes shifted by whole turns to lie within 180 degrees of ``ref``."""
    lons = np.asarray(lons, dtype=float)
    return lons + 360.0 * np.round((ref - lons) / 360.0)


def check_latlon(lat: float, lon: float, what: str = "point") -> None:
    """Raise GeoError unless (lat, lon) is a finite WGS84 position away from the poles."""
    if not (math.isfinite(lat) and math.isfinite(lon)):
        raise GeoError(f"{what}: latitude/longitude must be finite numbers, got ({lat}, {lon})")
    if not -90.0 <= lat <= 90.0:
        raise GeoError(f"{what}: latitude must be within [-90, 90], got {lat}")
    if abs(lat) > MAX_ABS_LAT_DEG:
        raise GeoError(
            f"{what}: latitude {lat:.4f} is within {90 - MAX_ABS_LAT_DEG:.0f} degrees of a pole; "
            f"areas beyond +/-{MAX_ABS_LAT_DEG:.0f} degrees are not supported"
        )
    if not -360.0 <= lon <= 360.0:
        raise GeoError(f"{what}: longitude must be within [-360, 360], got {lon}")


class LocalProjection:
    """Transverse Mercator (k0 = 1) centred at (lat0, lon0): WGS84 <-> east/north metres.

    ``forward``/``inverse`` take scalars or arrays (numpy broadcasting) and are the only
    place geo converts between degrees and metres on a plane. One pyproj Transformer is
    built per projection and reused (thread-safe: pyproj >= 3.1 keeps a PROJ object per
    thread).
    """

    def __init__(self, lat0: float, lon0: float) -> None:
        check_latlon(lat0, lon0, "projection centre")
        self.lat0 = float(lat0)
        self.lon0 = float(normalize_lon(lon0))
        self.proj_string = f"+proj=tmerc +lat_0={self.lat0!r} +lon_0={self.lon0!r} +k_0=1 +x_0=0 +y_0=0 +ellps=WGS84"
        # A bare pipeline (degrees in, metres out; lon, lat order) builds in ~0.1 ms, where
        # going through CRS objects costs ~25 ms of database look-ups per projection.
        self._tr = Transformer.from_pipeline(
            f"+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step {self.proj_string}"
        )

    def __repr__(self) -> str:
        return f"LocalProjection(lat0={self.lat0}, lon0={self.lon0})"

    def __reduce__(self):
        return LocalProjection, (self.lat0, self.lon0)  # picklable (e.g. to worker processes)

    def forward(self, lat, lon):
        """(lat, lon) degrees -> (east, north) metres from the centre (arrays or floats)."""
        e, n = self._tr.transform(lon, lat, errcheck=False)
        return e, n

    def inverse(self, east, north):
        """(east, north) metres from the centre -> (lat, lon) degrees, lon in [-180, 180)."""
        lon, lat = self._tr.transform(east, north, direction="INVERSE", errcheck=False)
        return lat, normalize_lon(lon)

    def check_extent(self, east: np.ndarray, north: np.ndarray, what: str) -> None:
        """Raise GeoError if any of the plane points is farther than MAX_RADIUS_M."""
        r = np.hypot(np.asarray(east, dtype=float), np.asarray(north, dtype=float))
        if r.size and not np.all(np.isfinite(r)):
            raise GeoError(f"{what}: cannot be projected (non-finite coordinates)")
        if r.size and float(r.max()) > MAX_RADIUS_M:
            raise GeoError(
                f"{what}: extends {r.max() / 1000:.1f} km from its centre; at most "
                f"{MAX_RADIUS_M / 1000:.0f} km is supported (local projection distortion "
                "would exceed 0.1 %)"
            )
