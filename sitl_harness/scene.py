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
    "water": 7,
}

#: How a damaged building can look (``SceneStyle.damage``; ``_finish_building``).
DAMAGE_KINDS: tuple[str, ...] = ("collapse", "partial", "debris", "burn", "flood")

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

#: More roofs for varied scenes (``SceneStyle``): asphalt shingles, metal, faded tiles.
VARIED_ROOF_PALETTE: tuple[tuple[int, int, int], ...] = ROOF_PALETTE + (
    (70, 72, 76),  # dark asphalt shingles
    (118, 120, 124),  # grey shingles
    (88, 100, 112),  # weathered brown shingles
    (178, 180, 182),  # light grey metal
    (60, 60, 140),  # red metal
    (120, 150, 170),  # tan
    (190, 196, 200),  # off-white membrane
    (40, 44, 48),  # tar
)


@dataclass(frozen=True)
class SceneStyle:
    """Opt-in variety of a scene (``generate_scene(style=...)``; None: the legacy look).

    ``damage``: weights of the damage kinds (DAMAGE_KINDS order) a damaged building is
    drawn with; ``flood``: share of the open ground under flood water (buildings damaged
    by ``flood`` stand in it whatever the share); ``trees``: tree density factor;
    ``roofs``: the roof palette; ``ground_tint``: per-scene random tint of soil and grass;
    ``area_per_building``: the density aimed at (m^2 per building).
    """

    damage: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0)
    flood: float = 0.0
    trees: float = 1.0
    roofs: tuple[tuple[int, int, int], ...] = VARIED_ROOF_PALETTE
    ground_tint: bool = True
    area_per_building: float = 1100.0  # m^2: the density aimed at when n_buildings is None

    def __post_init__(self) -> None:
        if len(self.damage) != len(DAMAGE_KINDS) or min(self.damage) < 0 or sum(self.damage) <= 0:
            raise HarnessError(f"scene style: damage needs {len(DAMAGE_KINDS)} weights >= 0")
        if not 0.0 <= self.flood < 1.0 or self.trees < 0 or not self.area_per_building > 0:
            raise HarnessError(
                "scene style: flood must be in [0, 1), trees >= 0, area_per_building > 0"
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


def _draw_ground(p: _Painter, tint: bool = False) -> None:
    """Bare soil, dry and green grass in large patches, with a fine grain (``tint``: the
    three colours shifted and scaled at random for the scene)."""
    rng, h, w, g = p.rng, p.h, p.w, p.gsd
    soil = np.array([96, 128, 158], np.float32)
    dry = np.array([92, 150, 160], np.float32)
    grass = np.array([64, 124, 96], np.float32)
    if tint:
        # one brightness for the scene, small hue shifts per colour: soils and grasses of
        # other places and seasons, never a colour the ground does not have
        bright = rng.uniform(0.7, 1.25)
        soil, dry, grass = (
            np.clip(c * bright * rng.uniform(0.92, 1.08, 3), 20, 235).astype(np.float32)
            for c in (soil, dry, grass)
        )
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
    p: _Painter,
    occupied: np.ndarray,
    occ_scale: float,
    shadow_dir: np.ndarray,
    tan_elev: float,
    density: float = 1.0,
) -> None:
    """Trees and bushes as lumpy dark-green crowns with soft shadows."""
    rng, h, w, g = p.rng, p.h, p.w, p.gsd
    w_m, h_m = w * g, h * g
    n_clusters = int(w_m * h_m / 2500 * density) + 2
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
    kind: str = "collapse",
) -> None:
    rng = p.rng
    damaged = b.cls == "damaged"
    centre = np.array(b.centre)
    if rng.random() < 0.35:  # as likely for either class: clutter is not a damage cue
        _draw_yard(p, b, theta)
    broken = damaged and kind in ("collapse", "burn")
    outline = _ragged(rng, b.footprint, 0.8, 0.45) if broken else b.footprint
    if damaged and kind == "burn":
        height = b.height * 0.08  # only wall stubs cast a shadow
    else:
        height = b.height * (rng.uniform(0.35, 0.8) if broken else 1.0)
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
    p.pending.append((roi, roof_col, roof_mask, b, outline, damaged, kind))


def _finish_building(
    p: _Painter, roi, roof_col, roof_mask, b: Building, outline, damaged, kind: str = "collapse"
) -> None:
    """Draw the roof (and for damaged buildings the damage of ``kind``, DAMAGE_KINDS) into
    the ROI. ``collapse`` (the earthquake look, the legacy scene's only kind): debris apron,
    ragged roof, collapsed voids, a tilted slab, cracks, rubble, dust. ``partial``: the
    roof stands with a hole or two (rafters showing), a few pieces, maybe a tarp.
    ``debris``: the roof stands, strewn with and surrounded by debris. ``burn``: no roof,
    an ash-grey floor with charred remains and a scorched ring. ``flood``: an intact roof
    standing in flood water (the water is drawn with the ground, ``_draw_water``)."""
    rng = p.rng
    x0, y0, x1, y1 = roi
    lab = p.labels[y0:y1, x0:x1]
    if kind == "burn" and damaged:
        _burn(p, roi, b, outline)
        return
    if not damaged or kind == "flood":
        p.blend(roi, roof_mask, roof_col)
        lab[roof_mask > 127] = LABELS["roof"]
        if damaged:  # a little drift around the walls
            d = _Damage(p, roi, roof_col, roof_mask, b)
            d.pieces(int(d.scale * rng.uniform(1, 4)), (0.1, 0.4), spread=3.0)
        return
    d = _Damage(p, roi, roof_col, roof_mask, b)
    if kind == "collapse":
        d.apron(rng.uniform(1.0, 3.0))
        p.blend(roi, roof_mask, roof_col)
        lab[roof_mask > 127] = LABELS["roof"]
        d.voids(rng.integers(1, 4), (0.3, 0.55), corners=0.5)
        if rng.random() < 0.6:
            d.slab()
        d.cracks()
        d.pieces(int(d.scale * rng.uniform(12, 22)), (0.15, 0.9))
        d.haze()
        return
    if kind == "debris" and rng.random() < 0.7:
        d.apron(rng.uniform(0.5, 2.0))
    p.blend(roi, roof_mask, roof_col)
    lab[roof_mask > 127] = LABELS["roof"]
    if rng.random() < 0.35:
        d.tarp()
    if kind == "partial":
        d.voids(rng.integers(1, 3), (0.18, 0.35), corners=0.3, rafters=True)
        d.pieces(int(d.scale * rng.uniform(3, 8)), (0.15, 0.6))
    else:  # debris
        if rng.random() < 0.5:
            d.slab()
        d.pieces(int(d.scale * rng.uniform(18, 34)), (0.1, 0.8), on_roof=0.35)


class _Damage:
    """The steps of drawing a damaged building into its window (``_finish_building``)."""

    def __init__(self, p: _Painter, roi, roof_col, roof_mask, b: Building):
        self.p, self.roi, self.roof_col, self.roof_mask, self.b = p, roi, roof_col, roof_mask, b
        rng, g = p.rng, p.gsd
        x0, y0, x1, y1 = roi
        self.hh, self.ww = roof_mask.shape
        self.lab = p.labels[y0:y1, x0:x1]
        self.fp = b.footprint
        self.centre = np.array(b.centre)
        self.scale = math.sqrt(abs(_polygon_area(self.fp)))
        self.rubble_tex = _noise(rng, (self.hh, self.ww), 0.25 / g, 2)
        self.debris_cols = np.array(
            [
                roof_col[roof_mask > 127].mean(axis=0)
                if (roof_mask > 127).any()
                else (120, 120, 120),
                (140, 140, 138),
                (150, 160, 168),
                (62, 64, 68),
                (100, 115, 130),
            ],
            np.float32,
        )
        self.fp_mask = None
        self.dil = None
        self.apron_mask = np.zeros((self.hh, self.ww), np.uint8)
        self.under_trees = self.lab == LABELS["vegetation"]  # debris lies under the crowns
        self.void_mask = np.zeros((self.hh, self.ww), np.uint8)

    def footprint_mask(self) -> np.ndarray:
        if self.fp_mask is None:
            self.fp_mask = self.p.mask([self.p.poly(self.fp)], self.roi)
        return self.fp_mask

    def apron(self, apron_r: float) -> None:
        """An irregular rubble field hugging the footprint, outside and under it (the
        window reaches 10 m out: debris up to 7 m, the dust veil's tail)."""
        p, rng, g = self.p, self.p.rng, self.p.gsd
        k = max(1, int(round(apron_r / g)))
        self.dil = cv2.dilate(
            p.mask([p.poly(self.fp)], self.roi),
            cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1)),
        )
        irregular = (_noise(rng, (self.hh, self.ww), 1.2 / g, 2) > rng.uniform(-0.25, 0.05)).astype(
            np.uint8
        ) * 255
        apron = cv2.bitwise_and(self.dil, irregular)
        apron = cv2.GaussianBlur(apron, (0, 0), 0.15 / g)
        apron[self.under_trees] = 0
        apron_col = self.debris_cols[1] * 0.5 + self.debris_cols[4] * 0.5
        p.blend(self.roi, apron, apron_col, 0.85, self.rubble_tex * 0.35)
        self.lab[apron > 127] = LABELS["rubble"]
        self.apron_mask = apron

    def voids(
        self, n_voids: int, radius: tuple[float, float], corners: float, rafters: bool = False
    ) -> None:
        """Collapsed sections: dark voids full of rubble (or with rafters showing), clipped
        to the footprint; a share ``corners`` of them eats a corner (breaks the outline)."""
        p, rng = self.p, self.p.rng
        fp, centre = self.fp, self.centre
        fp_mask = self.footprint_mask()
        voids = np.zeros((self.hh, self.ww), np.uint8)
        for _ in range(n_voids):
            corner = fp[rng.integers(len(fp))]
            anchor = (
                corner
                if rng.random() < corners
                else centre + (corner - centre) * rng.uniform(0.1, 0.7)
            )
            blob = _blob(rng, anchor, self.scale * rng.uniform(*radius))
            voids = cv2.bitwise_or(voids, p.mask([p.poly(blob)], self.roi))
        voids = cv2.bitwise_and(voids, fp_mask)
        void_col = np.array([52, 56, 62], np.float32) * rng.uniform(0.8, 1.2)
        p.blend(self.roi, voids, void_col, 1.0, self.rubble_tex * 0.6)
        self.lab[voids > 127] = LABELS["collapse"]
        if rafters:  # the roof's timbers across the hole
            lines = np.zeros_like(voids)
            step = max(2, int(round(rng.uniform(0.5, 0.9) / p.gsd)))
            width = max(1, int(round(0.12 / p.gsd)))
            vert = rng.random() < 0.5
            for k in range(0, self.ww if vert else self.hh, step):
                a, b = ((k, 0), (k, self.hh)) if vert else ((0, k), (self.ww, k))
                cv2.line(lines, a, b, 255, width)
            p.blend(self.roi, cv2.bitwise_and(lines, voids), self.debris_cols[0] * 0.8, 0.9)
        self.void_mask = cv2.bitwise_or(self.void_mask, voids)

    def slab(self) -> None:
        """A tilted slab: part of the roof shaded differently."""
        p, rng = self.p, self.p.rng
        cut = _blob(rng, self.fp[rng.integers(len(self.fp))], self.scale * 0.5, 8)
        slab = cv2.bitwise_and(p.mask([p.poly(cut)], self.roi), self.roof_mask)
        slab = cv2.bitwise_and(slab, cv2.bitwise_not(self.void_mask))
        x_sl = self.roof_col * rng.choice([0.7, 1.25])
        p.blend(self.roi, slab, np.clip(x_sl, 0, 255))

    def cracks(self) -> None:
        p, rng, g = self.p, self.p.rng, self.p.gsd
        x0, y0 = self.roi[0], self.roi[1]
        cracks = np.zeros((self.hh, self.ww), np.uint8)
        for _ in range(rng.integers(2, 6)):
            q = self.centre + rng.normal(0, self.scale * 0.25, 2)
            ang = rng.uniform(0, 2 * np.pi)
            pts = [q]
            for _ in range(rng.integers(4, 10)):
                ang += rng.normal(0, 0.5)
                q = q + np.array([math.cos(ang), math.sin(ang)]) * rng.uniform(0.5, 1.5)
                pts.append(q)
            poly = p.poly(np.array(pts)) - np.array([x0, y0]) * _ONE
            cv2.polylines(
                cracks, [poly], False, 255, max(1, int(round(0.12 / g))), cv2.LINE_AA, _SHIFT
            )
        cracks = cv2.bitwise_and(cracks, self.roof_mask)
        p.blend(self.roi, cracks, (35, 35, 38), 0.9)

    def tarp(self) -> None:
        """A blue tarpaulin over part of the roof (the usual emergency repair)."""
        p, rng = self.p, self.p.rng
        blob = _blob(rng, self.centre + rng.normal(0, self.scale * 0.15, 2), self.scale * 0.3, 6)
        m = cv2.bitwise_and(p.mask([p.poly(blob)], self.roi), self.roof_mask)
        col = np.array([175, 115, 40], np.float32) * rng.uniform(0.75, 1.15)
        p.blend(self.roi, m, col, 0.95, self.rubble_tex * 0.1)

    def pieces(
        self,
        n_pieces: int,
        size_m: tuple[float, float],
        on_roof: float = 0.0,
        spread: float = 1.6,
    ) -> None:
        """Rubble pieces strewn around (and on) the footprint, densest at the walls; a share
        ``on_roof`` of them lies on the roof."""
        p, rng, g = self.p, self.p.rng, self.p.gsd
        x0, y0, x1, y1 = self.roi
        fp, hh, ww, lab = self.fp, self.hh, self.ww, self.lab
        n_pieces = max(1, n_pieces)
        idx = rng.integers(len(fp), size=n_pieces)
        t = rng.random(n_pieces)[:, None]
        on_edge = fp[idx] + (fp[(idx + 1) % len(fp)] - fp[idx]) * t
        outward = on_edge - self.centre
        outward /= np.linalg.norm(outward, axis=1, keepdims=True) + 1e-9
        dist = rng.exponential(spread, n_pieces) - 0.6
        dist = np.clip(dist, -2.0, 7.0)
        if on_roof:
            inside = rng.random(n_pieces) < on_roof
            dist[inside] = -rng.uniform(0.3, 0.5, int(inside.sum())) * self.scale
        pos = on_edge + outward * dist[:, None] + rng.normal(0, 0.4, (n_pieces, 2))
        pieces = np.zeros((hh, ww), np.uint8)
        piece_img = np.zeros((hh, ww, 3), np.float32)
        # compact six-sided chunks, all drawn from the generator at once
        size = rng.uniform(*size_m, n_pieces) * np.where(dist < 1, 1.3, 1.0)
        ang = np.sort(rng.uniform(0, 2 * np.pi, (n_pieces, 6)), axis=1)
        rad = size[:, None] * rng.uniform(0.6, 1.1, (n_pieces, 6))
        pts = pos[:, None, :] + np.stack([np.cos(ang) * rad, np.sin(ang) * rad], axis=2)
        polys = p.poly(pts.reshape(-1, 2)).reshape(n_pieces, 6, 2) - np.array([x0, y0]) * _ONE
        cols = self.debris_cols[rng.integers(len(self.debris_cols), size=n_pieces)] * rng.uniform(
            0.65, 1.05, (n_pieces, 1)
        )
        for poly, col in zip(polys, cols.tolist(), strict=True):
            cv2.fillPoly(piece_img, [poly], col, cv2.LINE_AA, _SHIFT)
            cv2.fillPoly(pieces, [poly], 255, cv2.LINE_AA, _SHIFT)
        # every chunk casts a small shadow: the piece mask shifted along the sun's shadow
        sd = p.shadow_dir * 0.15 / g
        cast = cv2.warpAffine(pieces, np.float32([[1, 0, sd[0]], [0, 1, -sd[1]]]), (ww, hh))
        p.blend(self.roi, cv2.subtract(cast, pieces), (0, 0, 0), 0.45)  # darken by up to 45 %
        pieces[self.under_trees] = 0
        p.blend(self.roi, pieces, piece_img, 1.0, self.rubble_tex * 0.15)
        lab[(pieces > 127) & (lab != LABELS["roof"]) & (lab != LABELS["collapse"])] = LABELS[
            "rubble"
        ]
        # debris on the ground lies in the shadows cast there (the ground got them already)
        on_ground = (
            ((self.apron_mask > 0) | (pieces > 0))
            & (self.roof_mask == 0)
            & (self.footprint_mask() == 0)
        )
        shade = p.soft_shadow[y0:y1, x0:x1][on_ground]
        view = p.img[y0:y1, x0:x1]
        view[on_ground] *= (1.0 - 0.55 * shade)[:, None]

    def haze(self) -> None:
        """A soft light dust veil over and around the building (blurred at quarter
        resolution: it is smooth, and a 3 m blur at full size is costly)."""
        p, rng, g = self.p, self.p.rng, self.p.gsd
        hh, ww = self.hh, self.ww
        small = cv2.resize(
            self.dil, (max(1, ww // 4), max(1, hh // 4)), interpolation=cv2.INTER_AREA
        )
        small = cv2.GaussianBlur(
            small.astype(np.float32) / 255.0, (0, 0), rng.uniform(1.5, 3.5) / g / 4
        )
        small *= rng.uniform(0.15, 0.35) * (0.7 + 0.3 * (_noise(rng, small.shape, 0.5 / g, 2) + 1))
        haze = cv2.resize(np.clip(small, 0, 0.5) * 255, (ww, hh), interpolation=cv2.INTER_LINEAR)
        p.blend(self.roi, haze.astype(np.uint8), (172, 186, 198))


def _burn(p: _Painter, roi, b: Building, outline: np.ndarray) -> None:
    """A burnt-out building: no roof; an ash floor, grey to white, mottled with charred
    black remains, inside a ragged outline, and a scorched ring on the ground around it."""
    rng, g = p.rng, p.gsd
    x0, y0, x1, y1 = roi
    lab = p.labels[y0:y1, x0:x1]
    floor = p.mask([p.poly(outline)], roi)
    hh, ww = floor.shape
    k = max(1, int(round(rng.uniform(0.8, 2.5) / g)))
    ring = cv2.dilate(floor, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1)))
    ring = cv2.GaussianBlur(ring, (0, 0), max(0.5, k / 2))
    mottle = _noise(rng, (hh, ww), 0.8 / g, 3)
    p.blend(roi, ring, (38, 40, 44), rng.uniform(0.35, 0.7), mottle * 0.3)
    ash = np.array([168, 172, 176], np.float32) * rng.uniform(0.7, 1.15)
    p.blend(roi, floor, ash, 1.0, mottle * 0.45)
    char = ((_noise(rng, (hh, ww), 0.5 / g, 2) > rng.uniform(0.2, 0.45)) * 255).astype(np.uint8)
    p.blend(roi, cv2.bitwise_and(char, floor), (30, 30, 32), 0.85)
    lab[floor > 127] = LABELS["collapse"]
    lab[(ring > 127) & (floor <= 127) & (lab == LABELS["ground"])] = LABELS["rubble"]


def _draw_water(p: _Painter, share: float, around: list[np.ndarray], dry: list[np.ndarray]) -> None:
    """Flood water: a share ``share`` of the open ground (smooth noise above a quantile) and
    a pool around each flooded building (``around``: footprints), never reaching the
    buildings in ``dry`` (footprints plus 2 m). Muddy brown to green-grey, nearly flat."""
    rng, h, w, g = p.rng, p.h, p.w, p.gsd
    qh, qw = max(2, h // 4), max(2, w // 4)
    water = np.zeros((qh, qw), np.uint8)
    if share > 0:
        n = _noise(rng, (qh, qw), 30 / g / 4, 3)
        water[n > np.quantile(n, 1.0 - share)] = 255
    q = 0.25

    def qpoly(pts):
        x, y = p.px(pts[:, 0], pts[:, 1])
        return np.round(np.stack([(x + 0.5) * q - 0.5, (y + 0.5) * q - 0.5], 1) * _ONE).astype(
            np.int32
        )

    for fp in around:
        c = fp.mean(axis=0)
        r = math.sqrt(abs(_polygon_area(fp))) * rng.uniform(1.0, 2.2)
        cv2.fillPoly(water, [qpoly(_blob(rng, c, r, 14, (0.7, 1.3)))], 255, cv2.LINE_AA, _SHIFT)
    keep_dry = np.zeros_like(water)
    for fp in dry:
        cv2.fillPoly(keep_dry, [qpoly(fp)], 255, cv2.LINE_AA, _SHIFT)
    keep_dry = cv2.dilate(keep_dry, np.ones((3, 3), np.uint8), iterations=max(1, int(2.0 / g * q)))
    water[keep_dry > 0] = 0
    water = cv2.resize(cv2.GaussianBlur(water, (0, 0), 1.0), (w, h), interpolation=cv2.INTER_LINEAR)
    col = np.array([(70, 104, 126), (84, 112, 110), (64, 86, 96)][rng.integers(3)], np.float32)
    tex = _noise(rng, (h, w), 6 / g, 2) * 0.08
    p.blend((0, 0, w, h), water, col * rng.uniform(0.8, 1.15), 0.95, tex)
    p.labels[water > 127] = LABELS["water"]


def generate_scene(
    seed: int,
    size_m: tuple[float, float] = (200.0, 200.0),
    gsd: float = 0.1,
    centre: tuple[float, float] = DEFAULT_CENTRE,
    n_buildings: int | None = None,
    damaged_fraction: float = 0.4,
    style: SceneStyle | None = None,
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
        style: None draws the legacy earthquake town (the same scene per seed as ever);
            a :class:`SceneStyle` adds damage kinds, flood water, more roofs and trees, a
            ground tint (the sim and the MOT sequences keep None).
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

    per_building = 1100.0 if style is None else style.area_per_building
    target = n_buildings if n_buildings is not None else int(w_m * h_m / per_building)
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

    kinds = ["collapse"] * len(buildings)
    if style is not None:
        weights = np.array(style.damage, np.float64) / sum(style.damage)
        kinds = [
            str(rng.choice(DAMAGE_KINDS, p=weights)) if b.cls == "damaged" else "healthy"
            for b in buildings
        ]
    _draw_ground(p, tint=style is not None and style.ground_tint)
    _draw_roads(p, roads)
    if style is not None and (style.flood > 0 or "flood" in kinds):
        flooded = [b.footprint for b, k in zip(buildings, kinds, strict=True) if k == "flood"]
        dry = [b.footprint for b, k in zip(buildings, kinds, strict=True) if k != "flood"]
        _draw_water(p, style.flood, flooded, dry)
    _draw_vegetation(
        p, occupied, occ_scale, shadow_dir, tan_elev, 1.0 if style is None else style.trees
    )
    palette = np.array(ROOF_PALETTE if style is None else style.roofs, np.float32)
    spread = (0.85, 1.15) if style is None else (0.7, 1.3)
    for b, theta, kind in zip(buildings, thetas, kinds, strict=True):
        colour = palette[rng.integers(len(palette))] * rng.uniform(*spread)
        if style is not None:  # per-roof hue drift: no two roofs of a palette colour alike
            colour = np.clip(colour + rng.normal(0, 8, 3), 15, 245)
        _draw_building(p, b, theta, colour, shadow_dir, tan_elev, sun_dir, kind)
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


@dataclass(frozen=True)
class SensorEffects:
    """What a real camera or satellite does to an orthophoto (``apply_sensor``): exposure
    (gain) and gamma, a colour cast (per-channel gains), haze (a veil towards light grey),
    Gaussian blur (sigma in pixels), Gaussian noise (sigma in grey levels), JPEG quality
    (None: none)."""

    gain: float = 1.0
    gamma: float = 1.0
    cast: tuple[float, float, float] = (1.0, 1.0, 1.0)
    haze: float = 0.0
    blur: float = 0.0
    noise: float = 0.0
    jpeg: int | None = None

    @staticmethod
    def random(rng: np.random.Generator) -> SensorEffects:
        """Effects drawn at random within what real imagery shows."""
        return SensorEffects(
            gain=float(rng.uniform(0.7, 1.3)),
            gamma=float(rng.uniform(0.8, 1.25)),
            cast=tuple(float(v) for v in rng.uniform(0.88, 1.12, 3)),
            haze=float(rng.uniform(0.0, 0.25) if rng.random() < 0.5 else 0.0),
            blur=float(rng.uniform(0.0, 1.2)),
            noise=float(rng.uniform(0.0, 6.0)),
            jpeg=int(rng.integers(35, 95)) if rng.random() < 0.7 else None,
        )


def apply_sensor(image: np.ndarray, fx: SensorEffects, rng: np.random.Generator) -> np.ndarray:
    """The BGR uint8 image as the sensor ``fx`` delivers it (a new array)."""
    img = image.astype(np.float32) / 255.0
    img = np.clip(img * np.float32(fx.gain) * np.asarray(fx.cast, np.float32), 0, 1)
    img = img ** np.float32(fx.gamma)
    if fx.haze:
        img = img * np.float32(1 - fx.haze) + np.float32(0.75 * fx.haze)
    if fx.blur > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), fx.blur)
    img = img * 255.0
    if fx.noise:
        img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(fx.noise)
    out = cv2.convertScaleAbs(img)
    if fx.jpeg is not None:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(fx.jpeg)])
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out
