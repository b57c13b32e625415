"""Procedural post-earthquake scene: an orthophoto-like ground image with ground truth.

``generate_scene(seed, ...)`` draws, with numpy + OpenCV, a top-down image of a small
town after an earthquake: bare soil and grass, trees and bushes, asphalt roads and dirt
tracks with cars, and buildings of varied size and shape (rectangles, L-shapes, rotated)
with flat, gable or hip roofs and cast shadows. A fraction of the buildings is damaged.
Damage is drawn the way it looks from above, not as a colour switch: healthy and damaged
buildings draw from the very same shapes and roof palette; a damaged one gets a ragged,
broken outline, collapsed roof sections (dark voids full of rubble), cracks, rubble and
debris strewn around its footprint, a shorter irregular shadow and a dust haze.

Coordinates. The scene is a local east/north plane in metres centred on ``scene.centre``
(lat, lon); ``scene.to_local`` / ``scene.to_latlon`` convert with an azimuthal-equidistant
projection at the centre. ``scene.image`` is BGR uint8, row 0 at the north edge, column 0
at the west edge, ``scene.gsd`` metres per pixel; pixel (row r, col c) covers east in
[c*gsd, (c+1)*gsd) and north in (H_m - (r+1)*gsd, H_m - r*gsd] measured from the south-west
corner. Ground truth: ``scene.buildings`` (id, class, footprint polygon, centre, height)
and ``scene.labels``, a per-pixel semantic map (see ``LABELS``).

Everything is drawn from ``numpy.random.default_rng(seed)``: the same arguments always
give the same scene, bit for bit.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from typing import Literal

import cv2
import numpy as np

from sitl_harness.errors import HarnessError

log = logging.getLogger(__name__)

#: Semantic classes of ``Scene.labels``.
LABELS: dict[str, int] = {
    "ground": 0,
    "road": 1,
    "vegetation": 2,
    "roof": 3,
    "collapse": 4,
    "rubble": 5,
    "car": 6,
}

#: Roof colours (BGR), shared by healthy and damaged buildings.
ROOF_PALETTE: tuple[tuple[int, int, int], ...] = (
    (62, 84, 172),  # terracotta tiles
    (52, 62, 128),  # dark red-brown tiles
    (150, 150, 148),  # grey concrete
    (96, 96, 100),  # dark grey
    (150, 176, 196),  # beige
    (206, 206, 200),  # white
    (142, 124, 104),  # blue-grey metal
    (92, 122, 96),  # green metal
    (78, 110, 140),  # brown
)

#: Bumped whenever the same seed draws a different scene (recorded in sequence metadata).
GENERATOR_VERSION = 8

DEFAULT_CENTRE = (37.1700, 37.0300)  # somewhere plausible for earthquake damage
_SHIFT = 3  # cv2 fixed-point bits: sub-pixel polygon drawing
_ONE = 1 << _SHIFT


@dataclass(frozen=True, eq=False)
class Building:
    """One building of the scene's ground truth.

    ``footprint`` is the (K, 2) outline, east/north metres from the scene centre,
    counter-clockwise; ``centre`` its centroid. Damaged buildings keep their intact
    (pre-event) footprint as ground truth; their debris lies outside it.
    """

    id: int
    cls: Literal["healthy", "damaged"]
    footprint: np.ndarray
    centre: tuple[float, float]
    height: float = 6.0
    shape: str = "rect"
    roof: str = "flat"


@dataclass(eq=False)
class Scene:
    """A generated orthophoto with its ground truth (see the module docstring)."""

    image: np.ndarray
    gsd: float
    centre: tuple[float, float]
    buildings: list[Building]
    labels: np.ndarray
    seed: int = 0
    sun_azimuth: float = 0.0  # radians, clockwise from north, towards the sun
    sun_elevation: float = 0.8  # radians
    _levels: dict[int, np.ndarray] = field(default_factory=dict, repr=False)
    _proj: object | None = field(default=None, repr=False)

    @property
    def size_m(self) -> tuple[float, float]:
        """(east extent, north extent) in metres."""
        h, w = self.image.shape[:2]
        return w * self.gsd, h * self.gsd

    def local_to_pixel(self, east, north):
        """East/north metres -> (x, y) image coordinates, pixel centres at integers."""
        w_m, h_m = self.size_m
        x = (np.asarray(east, dtype=np.float64) + w_m / 2) / self.gsd - 0.5
        y = (h_m / 2 - np.asarray(north, dtype=np.float64)) / self.gsd - 0.5
        return x, y

    def pixel_to_local(self, x, y):
        """Inverse of ``local_to_pixel``."""
        w_m, h_m = self.size_m
        east = (np.asarray(x, dtype=np.float64) + 0.5) * self.gsd - w_m / 2
        north = h_m / 2 - (np.asarray(y, dtype=np.float64) + 0.5) * self.gsd
        return east, north

    def pixel_from_local_matrix(self) -> np.ndarray:
        """3x3 affine matrix mapping homogeneous (east, north, 1) to (x, y, 1)."""
        w_m, h_m = self.size_m
        g = self.gsd
        return np.array([[1 / g, 0, w_m / 2 / g - 0.5], [0, -1 / g, h_m / 2 / g - 0.5], [0, 0, 1]])

    def _transformer(self):
        if self._proj is None:
            from pyproj import CRS, Transformer

            lat0, lon0 = self.centre
            aeqd = CRS.from_proj4(f"+proj=aeqd +lat_0={lat0} +lon_0={lon0} +datum=WGS84 +units=m")
            self._proj = (
                Transformer.from_crs("EPSG:4326", aeqd, always_xy=True),
                Transformer.from_crs(aeqd, "EPSG:4326", always_xy=True),
            )
        return self._proj

    def to_local(self, lat, lon):
        """WGS84 degrees -> (east, north) metres from the scene centre (scalars or arrays)."""
        east, north = self._transformer()[0].transform(lon, lat)
        return east, north

    def to_latlon(self, east, north):
        """(east, north) metres from the scene centre -> (lat, lon) degrees."""
        lon, lat = self._transformer()[1].transform(east, north)
        return lat, lon

    def level(self, n: int) -> np.ndarray:
        """The image downsampled by 2**n (area averaging), cached; level 0 is ``image``.

        Pixel centres of level n relate to level 0 by ``x_n = (x_0 + 0.5) / 2**n - 0.5``.
        """
        if n <= 0:
            return self.image
        if n not in self._levels:
            prev = self.level(n - 1)
            h, w = prev.shape[:2]
            self._levels[n] = cv2.resize(
                prev, (max(1, w // 2), max(1, h // 2)), interpolation=cv2.INTER_AREA
            )
        return self._levels[n]

    def building(self, building_id: int) -> Building:
        """The building with this id (KeyError when there is none)."""
        for b in self.buildings:
            if b.id == building_id:
                return b
        raise KeyError(building_id)


# ----------------------------------------------------------------------------- textures


def _noise(
    rng: np.random.Generator, shape: tuple[int, int], cell_px: float, octaves: int = 3
) -> np.ndarray:
    """Smooth value noise in about [-1, 1] with cells of ``cell_px`` pixels and finer octaves.

    Summed coarse to fine on the grids themselves (each level upsampled onto the next,
    finer grid), so only the last, finest grid is resized to the full size.
    """
    h, w = shape
    acc = None
    amp, total = 1.0, 0.0
    for _ in range(octaves):
        gh, gw = max(2, int(h / cell_px) + 2), max(2, int(w / cell_px) + 2)
        grid = rng.standard_normal((gh, gw), dtype=np.float32) * np.float32(amp)
        if acc is not None:
            grid += cv2.resize(acc, (gw, gh), interpolation=cv2.INTER_CUBIC)
        acc = grid
        total += amp
        amp *= 0.5
        cell_px = max(1.0, cell_px / 2)
    acc *= np.float32(1.0 / (total * 1.2))
    return cv2.resize(acc, (w, h), interpolation=cv2.INTER_CUBIC)


def _poly_px(scene_px, pts_local: np.ndarray) -> np.ndarray:
    """Local metres (K, 2) -> fixed-point int32 pixel polygon for cv2 drawing."""
    x, y = scene_px(pts_local[:, 0], pts_local[:, 1])
    return np.round(np.stack([x, y], axis=1) * _ONE).astype(np.int32)


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


# ----------------------------------------------------------------------------- layout


def _footprint(
    rng: np.random.Generator, centre: np.ndarray, theta: float, big: bool
) -> tuple[np.ndarray, str]:
    """A building outline (K, 2) in local metres, counter-clockwise, and its shape name."""
    if big:
        w, d = rng.uniform(18, 30), rng.uniform(12, 20)
    else:
        w, d = rng.uniform(7, 18), rng.uniform(6, 13)
    shape = "L" if rng.random() < 0.3 else "rect"
    if shape == "rect":
        pts = np.array([[-w / 2, -d / 2], [w / 2, -d / 2], [w / 2, d / 2], [-w / 2, d / 2]])
    else:
        cw, cd = w * rng.uniform(0.35, 0.6), d * rng.uniform(0.35, 0.6)
        pts = np.array(
            [
                [-w / 2, -d / 2],
                [w / 2, -d / 2],
                [w / 2, d / 2 - cd],
                [w / 2 - cw, d / 2 - cd],
                [w / 2 - cw, d / 2],
                [-w / 2, d / 2],
            ]
        )
        pts = pts * np.array([rng.choice([-1, 1]), 1.0])  # mirror half the time
        if _polygon_area(pts) < 0:
            pts = pts[::-1]
    pts = pts @ _rot(theta).T + centre
    return pts, shape


@dataclass
class _Road:
    a: np.ndarray
    b: np.ndarray
    width: float
    paved: bool


def _roads(rng: np.random.Generator, w_m: float, h_m: float, theta: float) -> list[_Road]:
    """A loose, rotated street grid with a dirt track or two."""
    d = np.array([math.cos(theta), math.sin(theta)])
    n = np.array([-d[1], d[0]])
    reach = math.hypot(w_m, h_m)
    roads: list[_Road] = []
    for axis, normal, spacing in ((d, n, (55, 85)), (n, d, (65, 110))):
        off = -reach / 2 + rng.uniform(0, spacing[1])
        while off < reach / 2:
            c = normal * off
            width = rng.uniform(6, 9)
            paved = rng.random() < 0.8
            if not paved:
                width = rng.uniform(3.5, 5)
            if rng.random() < 0.85:
                roads.append(_Road(c - axis * reach, c + axis * reach, width, paved))
            off += rng.uniform(*spacing)
    return roads


# ----------------------------------------------------------------------------- drawing


class _Painter:
    """Holds the float32 canvas, the label map and the pixel mapping while drawing."""

    def __init__(
        self, rng: np.random.Generator, h: int, w: int, gsd: float, shadow_dir: np.ndarray
    ):
        self.rng, self.h, self.w, self.gsd = rng, h, w, gsd
        self.shadow_dir = shadow_dir  # unit (east, north) vector away from the sun
        self.img = np.zeros((h, w, 3), np.float32)
        self.labels = np.zeros((h, w), np.uint8)
        self.shadow = np.zeros((h, w), np.float32)
        self.soft_shadow = self.shadow  # the blurred shadow, once the shadows are cast
        self.pending: list[tuple] = []  # roofs and damage, drawn after the shadows
        w_m, h_m = w * gsd, h * gsd

        def px(east, north):
            return (np.asarray(east) + w_m / 2) / gsd - 0.5, (
                h_m / 2 - np.asarray(north)
            ) / gsd - 0.5

        self.px = px

    def poly(self, pts_local: np.ndarray) -> np.ndarray:
        return _poly_px(self.px, pts_local)

    def roi(self, pts_local: np.ndarray, margin_m: float) -> tuple[int, int, int, int]:
        """Pixel bounding box (x0, y0, x1, y1) of points plus a margin, clipped to the image."""
        x, y = self.px(pts_local[:, 0], pts_local[:, 1])
        m = margin_m / self.gsd
        x0, x1 = int(max(0, np.floor(x.min() - m))), int(min(self.w, np.ceil(x.max() + m) + 1))
        y0, y1 = int(max(0, np.floor(y.min() - m))), int(min(self.h, np.ceil(y.max() + m) + 1))
        return x0, y0, x1, y1

    def mask(self, polys: list[np.ndarray], roi: tuple[int, int, int, int]) -> np.ndarray:
        """uint8 mask of the ROI with the (fixed-point) polygons filled."""
        x0, y0, x1, y1 = roi
        m = np.zeros((y1 - y0, x1 - x0), np.uint8)
        off = np.array([x0, y0]) * _ONE
        for poly in polys:  # one call each: a multi-polygon fillPoly would XOR the overlaps
            cv2.fillPoly(m, [poly - off], 255, cv2.LINE_AA, _SHIFT)
        return m

    def blend(
        self, roi, mask: np.ndarray, colour, alpha: float = 1.0, texture: np.ndarray | None = None
    ) -> None:
        """Paint ``colour`` (BGR, or an (h, w, 3) array) over the ROI where mask is set.

        ``texture`` (h, w) modulates the colour by ``1 + texture``. Only the masked pixels
        are touched (flat fancy indexing), so sparse masks over large ROIs stay cheap.
        """
        x0, y0 = roi[0], roi[1]
        local = np.flatnonzero(mask)
        if local.size == 0:
            return
        ww = mask.shape[1]
        full = (local // ww + y0) * self.w + (local % ww + x0)
        a = (mask.reshape(-1)[local].astype(np.float32) * (alpha / 255.0))[:, None]
        col = np.asarray(colour, np.float32)
        col = col.reshape(-1, 3)[local] if col.ndim == 3 else col[None, :]
        if texture is not None:
            col = col * (1.0 + texture.reshape(-1)[local][:, None])
        flat = self.img.reshape(-1, 3)
        px = flat[full]
        flat[full] = px + a * (col - px)


def _draw_ground(p: _Painter) -> None:
    """Bare soil, dry and green grass in large patches, with a fine grain."""
    rng, h, w, g = p.rng, p.h, p.w, p.gsd
    soil = np.array([96, 128, 158], np.float32)
    dry = np.array([92, 150, 160], np.float32)
    grass = np.array([64, 124, 96], np.float32)
    # the colour patches are smooth: mix them at quarter resolution, then upsample
    qh, qw = max(2, h // 4), max(2, w // 4)
    m1 = np.clip(_noise(rng, (qh, qw), 10 / g, 3) * 1.6 + 0.5, 0, 1)[..., None]
    m2 = np.clip(_noise(rng, (qh, qw), 3.75 / g, 3) * 2.0 + rng.uniform(-0.4, 0.2), 0, 1)[..., None]
    base = soil * (1 - m1) + dry * m1
    base = base * (1 - m2) + grass * m2
    base = cv2.resize(base, (w, h), interpolation=cv2.INTER_LINEAR)
    grain = _noise(rng, (h, w), 0.6 / g, 2) * 0.10
    grain += rng.standard_normal((h, w), dtype=np.float32) * 0.03
    grain += 1.0
    np.multiply(base, grain[..., None], out=p.img)


def _draw_roads(p: _Painter, roads: list[_Road]) -> None:
    rng, h, w, g = p.rng, p.h, p.w, p.gsd
    asphalt = np.zeros((h, w), np.uint8)
    dirt = np.zeros((h, w), np.uint8)
    for r in roads:
        a = tuple(int(v) for v in np.round(np.array(p.px(*r.a)) * _ONE))
        b = tuple(int(v) for v in np.round(np.array(p.px(*r.b)) * _ONE))
        cv2.line(dirt, a, b, 255, max(1, int(round((r.width + 2.0) / g))), cv2.LINE_AA, _SHIFT)
        if r.paved:
            cv2.line(asphalt, a, b, 255, max(1, int(round(r.width / g))), cv2.LINE_AA, _SHIFT)
    full = (0, 0, w, h)
    tex = _noise(rng, (h, w), 3 / g, 3) * 0.12
    p.blend(full, dirt, (110, 140, 165), 0.9, tex)
    p.blend(full, asphalt, (78, 78, 82), 1.0, tex * 0.6)
    p.labels[asphalt > 127] = LABELS["road"]
    p.labels[(dirt > 127) & (asphalt <= 127)] = LABELS["road"]
    # centre-line dashes on paved roads
    marks = np.zeros((h, w), np.uint8)
    for r in roads:
        if not r.paved:
            continue
        d = r.b - r.a
        length = float(np.linalg.norm(d))
        d = d / length
        for s in np.arange(0, length, 9.0):
            a = tuple(int(v) for v in np.round(np.array(p.px(*(r.a + d * s))) * _ONE))
            b = tuple(int(v) for v in np.round(np.array(p.px(*(r.a + d * (s + 3.0)))) * _ONE))
            cv2.line(marks, a, b, 255, max(1, int(round(0.15 / g))), cv2.LINE_AA, _SHIFT)
    p.blend(full, marks, (200, 205, 210), 0.8)


def _draw_cars(p: _Painter, roads: list[_Road]) -> None:
    """Cars along the paved roads, in their lanes."""
    rng = p.rng
    colours = [
        (40, 40, 40),
        (200, 200, 200),
        (220, 220, 225),
        (40, 40, 160),
        (150, 90, 40),
        (120, 120, 120),
        (60, 120, 190),
    ]
    for r in roads:
        if not r.paved:
            continue
        d = r.b - r.a
        length = float(np.linalg.norm(d))
        d = d / length
        nrm = np.array([-d[1], d[0]])
        for s in rng.uniform(0, length, size=int(length / 35)):
            c = r.a + d * s + nrm * rng.choice([-1, 1]) * r.width * 0.25
            x, y = p.px(*c)
            if not (0 <= x < p.w and 0 <= y < p.h):
                continue
            car = np.array([[-2.2, -0.9], [2.2, -0.9], [2.2, 0.9], [-2.2, 0.9]])
            ang = math.atan2(d[1], d[0]) + rng.normal(0, 0.05)
            pts = car @ _rot(ang).T + c
            roi = p.roi(pts, 1.0)
            m = p.mask([p.poly(pts)], roi)
            col = colours[rng.integers(len(colours))]
            p.blend(roi, m, col)
            glass = (
                np.array([[-0.4, -0.75], [1.1, -0.75], [1.1, 0.75], [-0.4, 0.75]]) @ _rot(ang).T + c
            )
            p.blend(roi, p.mask([p.poly(glass)], roi), (50, 45, 40), 0.85)
            x0, y0, x1, y1 = roi
            p.labels[y0:y1, x0:x1][m > 127] = LABELS["car"]


def _draw_vegetation(
    p: _Painter, occupied: np.ndarray, occ_scale: float, shadow_dir: np.ndarray, tan_elev: float
) -> None:
    """Trees and bushes as lumpy dark-green crowns with soft shadows."""
    rng, h, w, g = p.rng, p.h, p.w, p.gsd
    w_m, h_m = w * g, h * g
    n_clusters = int(w_m * h_m / 2500) + 2
    crowns = np.zeros((h, w), np.uint8)
    shadows = np.zeros((h, w), np.uint8)
    tone = np.zeros((h, w), np.float32)
    for _ in range(n_clusters):
        cx, cy = rng.uniform(-w_m / 2, w_m / 2), rng.uniform(-h_m / 2, h_m / 2)
        for _ in range(rng.integers(3, 14)):
            tx, ty = cx + rng.normal(0, 7), cy + rng.normal(0, 7)
            oy, ox = int((h_m / 2 - ty) / occ_scale), int((tx + w_m / 2) / occ_scale)
            if (
                not (0 <= oy < occupied.shape[0] and 0 <= ox < occupied.shape[1])
                or occupied[oy, ox]
            ):
                continue
            rad = rng.uniform(1.2, 4.0)
            tree_h = rad * rng.uniform(1.5, 3.0)
            x, y = p.px(tx, ty)
            sx, sy = p.px(
                tx + shadow_dir[0] * tree_h / tan_elev, ty + shadow_dir[1] * tree_h / tan_elev
            )
            # the crown's shadow, swept from the trunk along the sun direction
            cv2.line(
                shadows,
                (int(x * _ONE), int(y * _ONE)),
                (int(sx * _ONE), int(sy * _ONE)),
                255,
                max(1, int(round(1.6 * rad / g))),
                cv2.LINE_AA,
                _SHIFT,
            )
            for _ in range(4):  # lumpy crown
                jx, jy = rng.normal(0, rad * 0.3, 2)
                rr = int(round(rad * rng.uniform(0.55, 0.8) / g * _ONE))
                ctr = (int((x + jx / g) * _ONE), int((y - jy / g) * _ONE))
                cv2.circle(crowns, ctr, rr, 255, -1, cv2.LINE_AA, _SHIFT)
                cv2.circle(tone, ctr, rr, float(rng.uniform(-0.15, 0.15)), -1, cv2.LINE_AA, _SHIFT)
    full = (0, 0, w, h)
    p.shadow = np.maximum(p.shadow, shadows.astype(np.float32) / 255.0 * 0.8)
    leaf = _noise(rng, (h, w), 0.5 / g, 2) * 0.35 + tone
    p.blend(full, crowns, (44, 92, 58), 1.0, leaf)
    p.labels[crowns > 127] = LABELS["vegetation"]


def _shadow_polys(p: _Painter, outline: np.ndarray, offset: np.ndarray) -> list[np.ndarray]:
    """Polygons whose union is the shadow an extruded outline casts along ``offset``."""
    shifted = outline + offset
    polys = [p.poly(shifted)]
    k = len(outline)
    for i in range(k):
        j = (i + 1) % k
        polys.append(p.poly(np.array([outline[i], outline[j], shifted[j], shifted[i]])))
    return polys


def _roof(
    p: _Painter,
    b_pts: np.ndarray,
    theta: float,
    centre: np.ndarray,
    roof: str,
    colour: np.ndarray,
    roi,
    sun_dir: np.ndarray,
) -> np.ndarray:
    """Roof colour image over the ROI (before any damage): sun-shaded faces, tiles or
    sheets, parapets and rooftop units."""
    rng, g = p.rng, p.gsd
    x0, y0, x1, y1 = roi
    mask = p.mask([p.poly(b_pts)], roi)
    hh, ww = mask.shape
    # roof-aligned coordinates of every ROI pixel
    xs, ys = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1))
    w_m, h_m = p.w * g, p.h * g
    east = (xs + 0.5) * g - w_m / 2 - centre[0]
    north = h_m / 2 - (ys + 0.5) * g - centre[1]
    c, s = math.cos(theta), math.sin(theta)
    u = east * c + north * s  # along the ridge
    v = -east * s + north * c  # across the ridge
    shade = np.ones((hh, ww), np.float32)
    loc = (b_pts - centre) @ _rot(-theta).T
    half_d = (loc[:, 1].max() - loc[:, 1].min()) / 2
    half_w = (loc[:, 0].max() - loc[:, 0].min()) / 2
    vc = (loc[:, 1].max() + loc[:, 1].min()) / 2
    uc = (loc[:, 0].max() + loc[:, 0].min()) / 2
    sun_v = float(-sun_dir[0] * s + sun_dir[1] * c)
    sun_u = float(sun_dir[0] * c + sun_dir[1] * s)
    if roof in ("gable", "hip"):
        side_v = np.sign(v - vc)
        face = side_v * sun_v
        if roof == "hip":
            du = np.abs(u - uc) - (half_w - half_d)
            end = du > np.abs(v - vc)
            face = np.where(end, np.sign(u - uc) * sun_u, face)
        shade = (1.0 + 0.22 * face).astype(np.float32)
        ridge = (np.abs(v - vc) < 0.15) & ~((roof == "hip") & (np.abs(u - uc) > half_w - half_d))
        shade[ridge] *= 0.85
        # tile / sheet rows
        shade *= (1.0 + 0.05 * np.sin(2 * np.pi * (v - vc) / rng.uniform(0.3, 0.6))).astype(
            np.float32
        )
    else:
        # flat roof: a parapet rim and some rooftop clutter
        edge = cv2.erode(mask, np.ones((3, 3), np.uint8), iterations=max(1, int(0.3 / g)))
        shade[(mask > 0) & (edge == 0)] = 1.12
        shade[(edge > 0) & (cv2.erode(edge, np.ones((3, 3), np.uint8)) == 0)] = 0.82
    tex = 1.0 + _noise(rng, (hh, ww), 1.5 / g, 2) * 0.06
    col = colour[None, None, :] * (shade * tex)[..., None]
    if roof == "flat":
        for _ in range(rng.integers(0, 4)):  # AC units, water tanks, skylights
            sz = rng.uniform(0.6, 1.8, 2)
            pos = (
                centre
                + (
                    np.array([rng.uniform(-0.6, 0.6) * half_w, rng.uniform(-0.6, 0.6) * half_d])
                    + np.array([uc, vc])
                )
                @ _rot(theta).T
            )
            box = np.array([[-sz[0], -sz[1]], [sz[0], -sz[1]], [sz[0], sz[1]], [-sz[0], sz[1]]]) / 2
            m = p.mask([p.poly(box @ _rot(theta).T + pos)], roi)
            val = rng.uniform(0.6, 1.4)
            col = np.where(m[..., None] > 127, np.clip(colour * val, 0, 255), col)
    return col.astype(np.float32)


def _ragged(rng: np.random.Generator, pts: np.ndarray, step: float, depth: float) -> np.ndarray:
    """Subdivide a polygon and push its vertices inwards at random: a broken outline."""
    out = []
    centre = pts.mean(axis=0)
    for i in range(len(pts)):
        a, b = pts[i], pts[(i + 1) % len(pts)]
        n = max(2, int(np.linalg.norm(b - a) / step))
        for t in np.arange(n) / n:
            q = a + (b - a) * t
            inward = centre - q
            inward /= np.linalg.norm(inward) + 1e-9
            out.append(q + inward * abs(rng.normal(0, depth)))
    return np.array(out)


def _blob(
    rng: np.random.Generator,
    centre: np.ndarray,
    radius: float,
    k: int = 12,
    spread: tuple[float, float] = (0.5, 1.2),
) -> np.ndarray:
    """An irregular star-shaped polygon (k vertices) around ``centre``."""
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    rad = radius * rng.uniform(*spread, k)
    return centre + np.stack([np.cos(ang) * rad, np.sin(ang) * rad], axis=1)


def _draw_yard(p: _Painter, b: Building, theta: float) -> None:
    """A paved or gravel yard along one side of the building, with pallets, bins, a car."""
    rng, g = p.rng, p.gsd
    loc = (b.footprint - np.array(b.centre)) @ _rot(-theta).T
    (u0, v0), (u1, v1) = loc.min(axis=0), loc.max(axis=0)
    depth = rng.uniform(2.0, 3.8)
    side = rng.integers(4)
    box = {
        0: (u0, v1, u1, v1 + depth),
        1: (u0, v0 - depth, u1, v0),
        2: (u1, v0, u1 + depth, v1),
        3: (u0 - depth, v0, u0, v1),
    }[int(side)]
    ua, va, ub, vb = box

    def to_local(pts):
        return np.asarray(pts, float) @ _rot(theta).T + np.array(b.centre)

    yard = to_local([[ua, va], [ub, va], [ub, vb], [ua, vb]])
    roi = p.roi(yard, 0.5)
    m = p.mask([p.poly(yard)], roi)
    hh, ww = m.shape
    gravel = rng.random() < 0.5
    colour = (150, 158, 164) if gravel else (128, 128, 126)
    tex = _noise(rng, (hh, ww), (0.2 if gravel else 1.5) / g, 2) * (0.25 if gravel else 0.08)
    p.blend(roi, m, np.array(colour) * rng.uniform(0.85, 1.1), 0.95, tex)
    for _ in range(rng.integers(0, 5)):
        kind = rng.integers(3)
        size = {0: (1.2, 1.0), 1: (0.6, 0.6), 2: (4.4, 1.8)}[int(kind)]
        if size[0] > ub - ua or size[1] > vb - va:
            continue
        cu = rng.uniform(ua + size[0] / 2, ub - size[0] / 2)
        cv = rng.uniform(va + size[1] / 2, vb - size[1] / 2)
        obj = to_local(
            [
                [cu - size[0] / 2, cv - size[1] / 2],
                [cu + size[0] / 2, cv - size[1] / 2],
                [cu + size[0] / 2, cv + size[1] / 2],
                [cu - size[0] / 2, cv + size[1] / 2],
            ]
        )
        col = {0: (60, 100, 140), 1: (60, 90, 50), 2: (200, 200, 205)}[int(kind)]
        p.blend(roi, p.mask([p.poly(obj)], roi), np.array(col) * rng.uniform(0.6, 1.2))


def _draw_building(
    p: _Painter,
    b: Building,
    theta: float,
    colour: np.ndarray,
    shadow_dir: np.ndarray,
    tan_elev: float,
    sun_dir: np.ndarray,
) -> None:
    rng = p.rng
    damaged = b.cls == "damaged"
    centre = np.array(b.centre)
    if rng.random() < 0.35:  # as likely for either class: clutter is not a damage cue
        _draw_yard(p, b, theta)
    outline = _ragged(rng, b.footprint, 0.8, 0.45) if damaged else b.footprint
    height = b.height * (rng.uniform(0.35, 0.8) if damaged else 1.0)
    # cast shadow (accumulated; applied to the ground before the roofs are drawn)
    shadow = _shadow_polys(p, outline, shadow_dir * height / tan_elev)
    sx0, sy0, sx1, sy1 = sroi = p.roi(b.footprint, 1.0 + height / tan_elev)
    sh = p.mask(shadow, sroi).astype(np.float32) / 255.0
    np.maximum(p.shadow[sy0:sy1, sx0:sx1], sh, out=p.shadow[sy0:sy1, sx0:sx1])

    # the building's window: room for debris (7 m) and dust (damaged), or the roof alone
    roi = p.roi(b.footprint, 10.0 if damaged else 0.5)
    x0, y0, x1, y1 = roi

    # the roof is shaded in its own tight window, then placed in the building's window
    tight = p.roi(b.footprint, 0.5)
    tight_col = _roof(p, b.footprint, theta, centre, b.roof, colour, tight, sun_dir)
    roof_col = np.zeros((y1 - y0, x1 - x0, 3), np.float32)
    roof_col[tight[1] - y0 : tight[3] - y0, tight[0] - x0 : tight[2] - x0] = tight_col
    roof_mask = p.mask([p.poly(outline)], roi)
    p.pending.append((roi, roof_col, roof_mask, b, outline, damaged))


def _finish_building(p: _Painter, roi, roof_col, roof_mask, b: Building, outline, damaged) -> None:
    """Draw the roof (and for damaged buildings: collapse, cracks, rubble, dust) into the ROI."""
    rng, g = p.rng, p.gsd
    x0, y0, x1, y1 = roi
    hh, ww = roof_mask.shape
    lab = p.labels[y0:y1, x0:x1]
    if not damaged:
        p.blend(roi, roof_mask, roof_col)
        lab[roof_mask > 127] = LABELS["roof"]
        return

    fp = b.footprint
    centre = np.array(b.centre)
    area = abs(_polygon_area(fp))
    scale = math.sqrt(area)
    rubble_tex = _noise(rng, (hh, ww), 0.25 / g, 2)
    debris_cols = np.array(
        [
            roof_col[roof_mask > 127].mean(axis=0) if (roof_mask > 127).any() else (120, 120, 120),
            (140, 140, 138),
            (150, 160, 168),
            (62, 64, 68),
            (100, 115, 130),
        ],
        np.float32,
    )

    # 1) debris apron: an irregular rubble field hugging the footprint, outside and under it
    # (the window reaches 10 m out: debris up to 7 m, the dust veil's tail)
    apron_r = rng.uniform(1.0, 3.0)
    k = max(1, int(round(apron_r / g)))
    dil = cv2.dilate(
        p.mask([p.poly(fp)], roi),
        cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1)),
    )
    irregular = (_noise(rng, (hh, ww), 1.2 / g, 2) > rng.uniform(-0.25, 0.05)).astype(
        np.uint8
    ) * 255
    apron = cv2.bitwise_and(dil, irregular)
    apron = cv2.GaussianBlur(apron, (0, 0), 0.15 / g)
    under_trees = lab == LABELS["vegetation"]  # debris lies under the crowns, unseen
    apron[under_trees] = 0
    apron_col = debris_cols[1] * 0.5 + debris_cols[4] * 0.5
    p.blend(roi, apron, apron_col, 0.85, rubble_tex * 0.35)
    lab[apron > 127] = LABELS["rubble"]

    # 2) the remaining roof, ragged outline, possibly with a collapsed wing cut away
    p.blend(roi, roof_mask, roof_col)
    lab[roof_mask > 127] = LABELS["roof"]

    # 3) collapsed sections: dark voids filled with rubble, clipped to the footprint
    fp_mask = p.mask([p.poly(fp)], roi)
    n_voids = rng.integers(1, 4)
    voids = np.zeros((hh, ww), np.uint8)
    for _ in range(n_voids):
        corner = fp[rng.integers(len(fp))]
        # half the voids eat a corner (breaking the outline), half open up inside
        anchor = (
            corner if rng.random() < 0.5 else centre + (corner - centre) * rng.uniform(0.1, 0.7)
        )
        blob = _blob(rng, anchor, scale * rng.uniform(0.3, 0.55))
        voids = cv2.bitwise_or(voids, p.mask([p.poly(blob)], roi))
    voids = cv2.bitwise_and(voids, fp_mask)
    void_col = np.array([52, 56, 62], np.float32) * rng.uniform(0.8, 1.2)
    p.blend(roi, voids, void_col, 1.0, rubble_tex * 0.6)
    lab[voids > 127] = LABELS["collapse"]

    # 4) a tilted slab: part of the roof shaded differently, split by a crack
    if rng.random() < 0.6:
        cut = _blob(rng, fp[rng.integers(len(fp))], scale * 0.5, 8)
        slab = cv2.bitwise_and(p.mask([p.poly(cut)], roi), roof_mask)
        slab = cv2.bitwise_and(slab, cv2.bitwise_not(voids))
        x_sl = roof_col * rng.choice([0.7, 1.25])
        p.blend(roi, slab, np.clip(x_sl, 0, 255))

    # 5) cracks
    cracks = np.zeros((hh, ww), np.uint8)
    for _ in range(rng.integers(2, 6)):
        q = np.array(b.centre) + rng.normal(0, scale * 0.25, 2)
        ang = rng.uniform(0, 2 * np.pi)
        pts = [q]
        for _ in range(rng.integers(4, 10)):
            ang += rng.normal(0, 0.5)
            q = q + np.array([math.cos(ang), math.sin(ang)]) * rng.uniform(0.5, 1.5)
            pts.append(q)
        poly = p.poly(np.array(pts)) - np.array([x0, y0]) * _ONE
        cv2.polylines(cracks, [poly], False, 255, max(1, int(round(0.12 / g))), cv2.LINE_AA, _SHIFT)
    cracks = cv2.bitwise_and(cracks, roof_mask)
    p.blend(roi, cracks, (35, 35, 38), 0.9)

    # 6) rubble pieces strewn around (and on) the footprint, densest at the walls
    n_pieces = int(scale * rng.uniform(12, 22))
    idx = rng.integers(len(fp), size=n_pieces)
    t = rng.random(n_pieces)[:, None]
    on_edge = fp[idx] + (fp[(idx + 1) % len(fp)] - fp[idx]) * t
    outward = on_edge - np.array(b.centre)
    outward /= np.linalg.norm(outward, axis=1, keepdims=True) + 1e-9
    dist = rng.exponential(1.6, n_pieces) - 0.6
    dist = np.clip(dist, -2.0, 7.0)
    pos = on_edge + outward * dist[:, None] + rng.normal(0, 0.4, (n_pieces, 2))
    pieces = np.zeros((hh, ww), np.uint8)
    piece_img = np.zeros((hh, ww, 3), np.float32)
    # compact six-sided chunks, all drawn from the generator at once
    size = rng.uniform(0.15, 0.9, n_pieces) * np.where(dist < 1, 1.3, 1.0)
    ang = np.sort(rng.uniform(0, 2 * np.pi, (n_pieces, 6)), axis=1)
    rad = size[:, None] * rng.uniform(0.6, 1.1, (n_pieces, 6))
    pts = pos[:, None, :] + np.stack([np.cos(ang) * rad, np.sin(ang) * rad], axis=2)
    polys = p.poly(pts.reshape(-1, 2)).reshape(n_pieces, 6, 2) - np.array([x0, y0]) * _ONE
    cols = debris_cols[rng.integers(len(debris_cols), size=n_pieces)] * rng.uniform(
        0.65, 1.05, (n_pieces, 1)
    )
    for poly, col in zip(polys, cols.tolist(), strict=True):
        cv2.fillPoly(piece_img, [poly], col, cv2.LINE_AA, _SHIFT)
        cv2.fillPoly(pieces, [poly], 255, cv2.LINE_AA, _SHIFT)
    # every chunk casts a small shadow: the piece mask shifted along the sun's shadow
    sd = p.shadow_dir * 0.15 / g
    cast = cv2.warpAffine(pieces, np.float32([[1, 0, sd[0]], [0, 1, -sd[1]]]), (ww, hh))
    p.blend(roi, cv2.subtract(cast, pieces), (0, 0, 0), 0.45)  # darken by up to 45 %
    pieces[under_trees] = 0
    p.blend(roi, pieces, piece_img, 1.0, rubble_tex * 0.15)
    lab[(pieces > 127) & (lab != LABELS["roof"]) & (lab != LABELS["collapse"])] = LABELS["rubble"]
    # debris on the ground lies in the shadows cast there (the ground got them already)
    on_ground = ((apron > 0) | (pieces > 0)) & (roof_mask == 0) & (fp_mask == 0)
    shade = p.soft_shadow[y0:y1, x0:x1][on_ground]
    view = p.img[y0:y1, x0:x1]
    view[on_ground] *= (1.0 - 0.55 * shade)[:, None]

    # 7) dust haze: a soft light veil over and around the building
    # (blurred at quarter resolution: it is smooth, and a 3 m blur at full size is costly)
    small = cv2.resize(dil, (max(1, ww // 4), max(1, hh // 4)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(
        small.astype(np.float32) / 255.0, (0, 0), rng.uniform(1.5, 3.5) / g / 4
    )
    small *= rng.uniform(0.15, 0.35) * (0.7 + 0.3 * (_noise(rng, small.shape, 0.5 / g, 2) + 1))
    haze = cv2.resize(np.clip(small, 0, 0.5) * 255, (ww, hh), interpolation=cv2.INTER_LINEAR)
    p.blend(roi, haze.astype(np.uint8), (172, 186, 198))


def generate_scene(
    seed: int,
    size_m: tuple[float, float] = (200.0, 200.0),
    gsd: float = 0.1,
    centre: tuple[float, float] = DEFAULT_CENTRE,
    n_buildings: int | None = None,
    damaged_fraction: float = 0.4,
) -> Scene:
    """Draw a post-earthquake scene (see the module docstring).

    Args:
        seed: random seed; the same arguments always give the same scene.
        size_m: (east extent, north extent) of the scene in metres.
        gsd: ground sampling distance, metres per pixel.
        centre: (lat, lon) of the scene centre in degrees.
        n_buildings: how many buildings to place; None aims at a town-like density
            (one per ~1100 m^2). Fewer are placed when they do not fit (with a warning
            when ``n_buildings`` was given).
        damaged_fraction: share of buildings that are damaged (rounded to a count).
    """
    w_m, h_m = float(size_m[0]), float(size_m[1])
    if not (gsd > 0 and w_m > 0 and h_m > 0):
        raise HarnessError(f"scene: size_m and gsd must be positive, got size_m={size_m} gsd={gsd}")
    if not 0.0 <= damaged_fraction <= 1.0:
        raise HarnessError(f"scene: damaged_fraction must be in [0, 1], got {damaged_fraction}")
    if n_buildings is not None and n_buildings < 0:
        raise HarnessError(f"scene: n_buildings must be >= 0, got {n_buildings}")
    w, h = int(round(w_m / gsd)), int(round(h_m / gsd))
    if w * h > 12000 * 12000:
        raise HarnessError(f"scene: {w}x{h} pixels is too large; raise gsd or shrink size_m")
    w_m, h_m = w * gsd, h * gsd
    rng = np.random.default_rng(seed)

    sun_az = rng.uniform(0, 2 * np.pi)
    sun_el = rng.uniform(math.radians(35), math.radians(65))
    sun_dir = np.array([math.sin(sun_az), math.cos(sun_az)])  # east, north towards the sun
    shadow_dir = -sun_dir
    p = _Painter(rng, h, w, gsd, shadow_dir)
    tan_elev = math.tan(sun_el)

    grid_theta = rng.uniform(0, np.pi / 2)
    roads = _roads(rng, w_m, h_m, grid_theta)

    # occupancy at 0.5 m: roads (with kerb) and placed buildings with their margins
    occ_scale = 0.5
    oh, ow = int(math.ceil(h_m / occ_scale)), int(math.ceil(w_m / occ_scale))
    occupied = np.zeros((oh, ow), np.uint8)

    def occ_px(pts):
        return np.round(
            np.stack([(pts[:, 0] + w_m / 2) / occ_scale, (h_m / 2 - pts[:, 1]) / occ_scale], 1)
        ).astype(np.int32)

    for r in roads:
        a, b = occ_px(np.array([r.a]))[0], occ_px(np.array([r.b]))[0]
        cv2.line(
            occupied,
            tuple(int(v) for v in a),
            tuple(int(v) for v in b),
            1,
            int(round((r.width + 4.0) / occ_scale)),
        )

    target = n_buildings if n_buildings is not None else int(w_m * h_m / 1100)
    n_damaged = int(round(target * damaged_fraction))
    # damaged buildings (they need more room) are placed first, so their count holds
    # whenever they fit; ids are shuffled afterwards
    classes = ["damaged"] * n_damaged + ["healthy"] * (target - n_damaged)
    buildings: list[Building] = []
    thetas: list[float] = []
    dist = None
    for _ in range(target * 40):
        if len(buildings) >= target:
            break
        cls = classes[len(buildings)]
        theta = float(
            grid_theta + rng.integers(4) * np.pi / 2 + rng.normal(0, 0.03)
            if rng.random() < 0.75
            else rng.uniform(0, np.pi)
        )
        fp, shape = _footprint(rng, np.zeros(2), theta, big=rng.random() < 0.12)
        margin = 4.5 if cls == "damaged" else 2.5  # debris needs room
        edge = 1.0 + (2.0 if cls == "damaged" else 0.0)  # whole buildings only, debris too
        # candidate centres: free cells at least the building's smaller half-size away from
        # anything (distance transform), then the exact test on the footprint's window
        if dist is None:
            dist = (
                cv2.distanceTransform((occupied == 0).astype(np.uint8), cv2.DIST_L2, 3) * occ_scale
            )
        loc = fp @ _rot(-theta).T
        need = 0.5 * min(np.ptp(loc[:, 0]), np.ptp(loc[:, 1])) + margin
        ys, xs = rng.integers(oh, size=64), rng.integers(ow, size=64)
        ok = np.flatnonzero(dist[ys, xs] >= need)
        if len(ok) == 0:
            ys, xs = np.nonzero(dist >= need)
            if len(xs) == 0:
                continue
            ok = rng.integers(len(xs), size=1)
        j = ok[0]
        c = np.array([(xs[j] + 0.5) * occ_scale - w_m / 2, h_m / 2 - (ys[j] + 0.5) * occ_scale])
        fp = fp + c
        if np.any(np.abs(fp[:, 0]) > w_m / 2 - edge) or np.any(np.abs(fp[:, 1]) > h_m / 2 - edge):
            continue
        pts = occ_px(fp)
        k = int(2 * margin / occ_scale) + 1
        x0, y0 = np.maximum(pts.min(axis=0) - k, 0)
        x1, y1 = np.minimum(pts.max(axis=0) + k + 1, [ow, oh])
        test = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillPoly(test, [pts - [x0, y0]], 1)
        test = cv2.dilate(test, np.ones((k, k), np.uint8))
        if (test & occupied[y0:y1, x0:x1]).any():
            continue
        occupied[y0:y1, x0:x1] |= test
        dist = None
        roof = (
            "flat"
            if shape == "L"
            else str(rng.choice(["flat", "gable", "hip"], p=[0.45, 0.35, 0.2]))
        )
        buildings.append(
            Building(
                id=len(buildings) + 1,
                cls=cls,
                footprint=fp,
                centre=tuple(fp.mean(axis=0)),
                height=float(rng.uniform(3.0, 11.0)),
                shape=shape,
                roof=roof,
            )
        )
        thetas.append(theta)
    if len(buildings) < target and n_buildings is not None:  # the default density is an aim
        log.warning(
            "scene: placed fewer buildings than asked",
            extra={"asked": target, "placed": len(buildings)},
        )
    order = rng.permutation(len(buildings))
    buildings = [replace(buildings[k], id=i + 1) for i, k in enumerate(order)]
    thetas = [thetas[k] for k in order]

    _draw_ground(p)
    _draw_roads(p, roads)
    _draw_vegetation(p, occupied, occ_scale, shadow_dir, tan_elev)
    palette = np.array(ROOF_PALETTE, np.float32)
    for b, theta in zip(buildings, thetas, strict=True):
        colour = palette[rng.integers(len(palette))] * rng.uniform(0.85, 1.15)
        _draw_building(p, b, theta, colour, shadow_dir, tan_elev, sun_dir)
    _draw_cars(p, roads)
    # shadows darken everything drawn so far (ground, roads, trees); roofs come after
    p.soft_shadow = cv2.GaussianBlur(p.shadow, (0, 0), max(0.5, 0.12 / gsd))
    soft = p.soft_shadow.reshape(-1)
    shaded = np.flatnonzero(soft > 1e-3)  # only the shaded pixels: a fraction of the scene
    s = soft[shaded][:, None]
    flat = p.img.reshape(-1, 3)
    # darker, and blue-ish from the skylight, in the shade
    factor = np.repeat(1.0 - 0.55 * s, 3, axis=1)
    factor[:, 0] *= 1.0 + 0.12 * s[:, 0]
    flat[shaded] *= factor
    for item in p.pending:
        _finish_building(p, *item)

    np.maximum(p.img, 0.0, out=p.img)
    image = cv2.convertScaleAbs(p.img)  # round and saturate to uint8
    return Scene(
        image=image,
        gsd=gsd,
        centre=(float(centre[0]), float(centre[1])),
        buildings=buildings,
        labels=p.labels,
        seed=seed,
        sun_azimuth=float(sun_az),
        sun_elevation=float(sun_el),
    )
