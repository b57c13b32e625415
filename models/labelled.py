"""Labelled real images for the detector: VIA 2/3 projects, COCO JSON, xView2/xBD labels.

``load_labelled("FORMAT:PATH", images=DIR)`` parses one data set into a
:class:`LabelledSet`: per image its file, building outlines (polygons, pixel coordinates,
x right, y down from the top-left corner), their boxes and classes, and its metres per
pixel when the labels carry it. ``LabelledSet.frames()`` reads the images (OpenCV, BGR
uint8) and yields :class:`LabelledFrame` s shaped like the generated sequences' frames
(``image``, ``gt`` :class:`~models.labels.GtBox` es), plus ``polygons`` and ``mpp``, so
``models.perception_train`` trains on and scores them like generated frames.

Formats (``FORMAT`` in :data:`FORMATS`):

* ``via``: a VIA 2 or VIA 3 project or annotation export (:mod:`models.via`); the class is
  the region attribute ``class``. Images default to the JSON file's folder.
* ``coco``: a COCO detection/instance JSON (``images``: id, file_name[, width, height];
  ``annotations``: image_id, category_id, bbox [x, y, w, h][, segmentation polygons,
  iscrowd]; ``categories``: id, name). The class is the category name. A polygon
  segmentation is the outline, else the bbox; ``iscrowd`` 1 is an ignore region. An image
  entry may carry its metres per pixel as ``gsd`` or ``mpp`` (not part of COCO). Images
  default to an ``images`` folder beside the JSON file, else its folder.
* ``xbd``: xView2 / xBD label JSON, one file per image, or a folder of them
  (``features.xy``: ``wkt`` ``POLYGON ((x y, ...))`` or ``MULTIPOLYGON`` in pixels,
  ``properties.feature_type`` (only ``building`` is kept) and ``properties.subtype``;
  ``metadata``: ``img_name``, ``width``, ``height``; the image's scale is
  ``pan_resolution``, else ``gsd``, in metres per pixel: xBD's RGB tiles are pan-sharpened
  and its ``gsd`` is the 4x coarser multispectral one). Images default to the ``images`` folder beside the ``labels``
  folder (the xBD layout), else the labels' folder.

Classes. A label (lower-cased) maps through :data:`DEFAULT_CLASSES` (VIA's aliases and the
xBD subtypes) and the user's ``class_map`` onto ``healthy``, ``damaged``, ``ignore`` (an
ignore region: neither taught nor scored; stored as a ground-truth box of visibility 0)
or ``skip`` (dropped). xBD: ``no-damage`` -> healthy; ``minor-damage``, ``major-damage``,
``destroyed`` -> damaged (xBD's own split of "any damage" from none; map
``minor-damage=healthy`` to look only for heavy damage); ``un-classified`` -> ignore; a
building without a subtype (pre-disaster labels) -> healthy. COCO and xBD refuse a class
they cannot map (one line naming it and the ``--class-map`` that would map it); VIA skips
and counts such regions (see :mod:`models.via`).

Anything malformed — a missing image, a bad polygon, an unknown class, a non-JSON file —
raises :class:`models.errors.ModelError` with one line saying what and where.
"""

from __future__ import annotations

import json
import math
import re
from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from models.errors import ModelError
from models.labels import GtBox

FORMATS = ("via", "coco", "xbd")
TARGETS = ("healthy", "damaged", "ignore", "skip")
MANIFEST = "MANIFEST.json"  # provenance of labelled images (LabelledSet.provenance)

#: xView2 / xBD damage subtypes -> target class (see the module docstring).
XBD_SUBTYPES: dict[str, str] = {
    "no-damage": "healthy",
    "minor-damage": "damaged",
    "major-damage": "damaged",
    "destroyed": "damaged",
    "un-classified": "ignore",
}


def _default_classes() -> dict[str, str]:
    from models.via import ALIASES

    return {**ALIASES, **XBD_SUBTYPES}


DEFAULT_CLASSES: dict[str, str] = _default_classes()


def parse_class_map(text: str | None) -> dict[str, str]:
    """``"building=healthy,car=skip"`` -> {"building": "healthy", "car": "skip"}."""
    out: dict[str, str] = {}
    for part in filter(None, (p.strip() for p in (text or "").split(","))):
        name, eq, target = part.rpartition("=")
        target = target.strip().lower()
        if not eq or not name.strip() or target not in TARGETS:
            raise ModelError(f"class map: {part!r}: expected NAME=" + "|".join(TARGETS))
        out[name.strip().lower()] = target
    return out


def parse_data_spec(spec: str) -> tuple[str, Path]:
    """``"coco:labels.json"`` -> ("coco", Path("labels.json"))."""
    fmt, sep, path = spec.partition(":")
    if not sep or fmt.lower() not in FORMATS or not path:
        raise ModelError(
            f"data {spec!r}: expected FORMAT:PATH with FORMAT one of {', '.join(FORMATS)}"
        )
    return fmt.lower(), Path(path)


@dataclass
class LabelledImage:
    """The labels of one image: ``boxes`` (N, 4) x, y, w, h; ``classes`` N of healthy /
    damaged / ignore; ``polygons`` N outlines, each a list of (K, 2) parts; ``mpp`` its
    metres per pixel when the labels say."""

    filename: str
    boxes: np.ndarray
    classes: list[str]
    polygons: list[list[np.ndarray]]
    mpp: float | None = None
    size: tuple[int, int] | None = None  # (w, h) the labels give, checked when read


@dataclass
class LabelledFrame:
    """A labelled image as a frame: ``image`` BGR uint8, ``gt`` boxes (ignore regions at
    visibility 0), ``polygons`` aligned with ``gt``, ``mpp`` metres per pixel (None:
    unknown), ``name`` the image file."""

    index: int
    image: np.ndarray
    gt: list[GtBox]
    polygons: list[list[np.ndarray]] = field(default_factory=list)
    mpp: float | None = None
    name: str = ""


@dataclass
class LabelledSet:
    """A parsed labelled data set (see the module docstring)."""

    format: str
    path: Path
    image_dir: Path
    images: list[LabelledImage]
    skipped: Counter = field(default_factory=Counter)
    mpp: float | None = None  # overrides every image's own
    camera: tuple[float, float] | None = (
        None  # (altitude m, horizontal FOV deg): mpp from the width
    )

    def __len__(self) -> int:
        return len(self.images)

    def image_path(self, item: LabelledImage) -> Path:
        return self.image_dir / item.filename

    def image_mpp(self, item: LabelledImage, width: int, height: int) -> float | None:
        """Metres per pixel of one image: the override, the labels', or the camera's."""
        if self.mpp is not None:
            return self.mpp
        if item.mpp is not None:
            return item.mpp
        if self.camera is not None:
            from geo.camera import Camera

            altitude, hfov = self.camera
            return float(Camera.from_fov(int(width), int(height), hfov).gsd(altitude))
        return None

    def frames(self) -> Iterator[LabelledFrame]:
        """The images as frames (read one at a time)."""
        import cv2

        for index, item in enumerate(self.images):
            path = self.image_path(item)
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                raise ModelError(f"{self.format}: {self.path.name}: cannot read image {path}")
            h, w = image.shape[:2]
            if item.size is not None and tuple(item.size) != (w, h):
                raise ModelError(
                    f"{self.format}: {self.path.name}: image {path.name} is {w} x {h}, "
                    f"the labels say {item.size[0]} x {item.size[1]}"
                )
            gt = [
                GtBox(
                    i + 1,
                    "healthy" if c == "ignore" else c,
                    *(float(v) for v in box),
                    0.0 if c == "ignore" else 1.0,
                )
                for i, (box, c) in enumerate(zip(item.boxes, item.classes, strict=True))
            ]
            yield LabelledFrame(
                index, image, gt, item.polygons, self.image_mpp(item, w, h), item.filename
            )

    def split(self, val_fraction: float, seed: int = 0) -> tuple[LabelledSet, LabelledSet]:
        """(train, validation): a random ``val_fraction`` of the images (at least one of
        each) for validation, by ``seed``."""
        if not 0 < val_fraction < 1:
            raise ModelError(f"validation split must be in (0, 1), got {val_fraction}")
        if len(self.images) < 2:
            raise ModelError(
                f"{self.format}: {self.path.name}: a validation split needs at least "
                f"2 images, this set has {len(self.images)} (give separate validation data)"
            )
        order = np.random.default_rng(seed).permutation(len(self.images))
        n_val = min(max(1, int(round(val_fraction * len(self.images)))), len(self.images) - 1)
        val = sorted(order[:n_val].tolist())
        train = sorted(order[n_val:].tolist())
        return (
            replace(self, images=[self.images[i] for i in train]),
            replace(self, images=[self.images[i] for i in val]),
        )

    def summary(self) -> dict[str, Any]:
        """What the set is, for a model's metadata."""
        counts = Counter(c for i in self.images for c in i.classes)
        return {
            "format": self.format,
            "path": str(self.path),
            "images_dir": str(self.image_dir),
            "images": [i.filename for i in self.images],
            "healthy": counts["healthy"],
            "damaged": counts["damaged"],
            "ignored": counts["ignore"],
            "skipped": dict(self.skipped),
            "mpp": self.mpp,
            "camera": self.camera,
            **({"provenance": prov} if (prov := self.provenance()) else {}),
        }

    def provenance(self) -> list[dict[str, Any]]:
        """Where each image came from: the entries of the nearest ``MANIFEST.json`` (in the
        labels' folder or up to three folders above) whose ``image`` is one of the set's
        images (data/real/MANIFEST.json: repository, commit, path, licence)."""
        base = self.path if self.path.is_dir() else self.path.parent
        for folder in [base, *list(base.parents)[:3]]:
            manifest = folder / MANIFEST
            if manifest.is_file():
                try:
                    entries = json.loads(manifest.read_text()).get("images", [])
                except (OSError, ValueError, AttributeError):
                    raise ModelError(f"{manifest}: not a readable manifest") from None
                names = {i.filename for i in self.images}
                return [e for e in entries if isinstance(e, dict) and e.get("image") in names]
        return []


# ---------------------------------------------------------------- helpers


def _fail(fmt: str, path: Path, msg: str) -> ModelError:
    return ModelError(f"{fmt}: {path.name}: {msg}")


def _read_json(fmt: str, path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ModelError(f"{fmt}: no such file: {path}") from None
    except IsADirectoryError:
        raise ModelError(f"{fmt}: {path} is a folder, expected a JSON file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelError(f"{fmt}: cannot read {path}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise _fail(
            fmt, path, f"not JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
        ) from None


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _positive(value: Any) -> float | None:
    return float(value) if _finite(value) and value > 0 else None


def _target(fmt: str, path: Path, name: Any, classes: Mapping[str, str], where: str) -> str:
    key = str(name).strip().lower()
    if key not in classes:
        raise _fail(
            fmt,
            path,
            f"{where}: class {name!r} is neither healthy nor damaged; map it with "
            f"--class-map '{key}=healthy|damaged|ignore|skip'",
        )
    return classes[key]


def _box(parts: list[np.ndarray]) -> list[float]:
    pts = np.concatenate(parts)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return [float(lo[0]), float(lo[1]), float(hi[0] - lo[0]), float(hi[1] - lo[1])]


def _image(
    filename: str,
    regions: list[tuple[list[np.ndarray], str]],
    mpp: float | None,
    size: tuple[int, int] | None,
) -> LabelledImage:
    boxes = np.array([_box(p) for p, _ in regions], np.float32).reshape(-1, 4)
    return LabelledImage(
        filename, boxes, [c for _, c in regions], [p for p, _ in regions], mpp, size
    )


def _size(entry: Mapping[str, Any]) -> tuple[int, int] | None:
    w, h = entry.get("width"), entry.get("height")
    if isinstance(w, int) and isinstance(h, int) and not isinstance(w, bool) and w > 0 and h > 0:
        return w, h
    return None


# ---------------------------------------------------------------- COCO


def _coco_polygons(fmt: str, path: Path, where: str, seg: Any) -> list[np.ndarray] | None:
    if not isinstance(seg, list) or not seg:
        return None  # RLE masks or none: the bbox is the outline
    parts = []
    for poly in seg:
        if (
            not isinstance(poly, list)
            or len(poly) < 6
            or len(poly) % 2
            or not all(map(_finite, poly))
        ):
            raise _fail(
                fmt,
                path,
                f"{where}: bad polygon (a segmentation polygon is an even "
                "number >= 6 of finite coordinates x0, y0, x1, y1, ...)",
            )
        parts.append(np.asarray(poly, float).reshape(-1, 2))
    return parts


def parse_coco(path: Path, classes: Mapping[str, str]) -> tuple[list[LabelledImage], Counter]:
    fmt = "coco"
    doc = _read_json(fmt, path)
    if (
        not isinstance(doc, dict)
        or not isinstance(doc.get("images"), list)
        or not isinstance(doc.get("annotations"), list)
    ):
        raise _fail(
            fmt, path, "not a COCO file (expected an object with 'images' and 'annotations' lists)"
        )
    cats = {}
    for c in doc.get("categories") or []:
        if not isinstance(c, dict) or "id" not in c or not isinstance(c.get("name"), str):
            raise _fail(fmt, path, "categories: expected objects with 'id' and 'name'")
        cats[c["id"]] = c["name"]
    images: dict[Any, tuple[str, float | None, tuple[int, int] | None]] = {}
    for i, img in enumerate(doc["images"]):
        if (
            not isinstance(img, dict)
            or "id" not in img
            or not isinstance(img.get("file_name"), str)
        ):
            raise _fail(fmt, path, f"images[{i}]: expected an object with 'id' and 'file_name'")
        images[img["id"]] = (
            img["file_name"],
            _positive(img.get("gsd", img.get("mpp"))),
            _size(img),
        )
    regions: dict[Any, list[tuple[list[np.ndarray], str]]] = {k: [] for k in images}
    skipped: Counter = Counter()
    for i, ann in enumerate(doc["annotations"]):
        where = f"annotations[{i}]"
        if not isinstance(ann, dict):
            raise _fail(fmt, path, f"{where}: expected an object")
        if ann.get("image_id") not in images:
            raise _fail(fmt, path, f"{where}: unknown image_id {ann.get('image_id')!r}")
        if ann.get("category_id") not in cats:
            raise _fail(fmt, path, f"{where}: unknown category_id {ann.get('category_id')!r}")
        target = _target(fmt, path, cats[ann["category_id"]], classes, where)
        if ann.get("iscrowd") == 1:
            target = "ignore"
        if target == "skip":
            skipped[f"class:{cats[ann['category_id']]}"] += 1
            continue
        parts = _coco_polygons(fmt, path, where, ann.get("segmentation"))
        if parts is None:
            bbox = ann.get("bbox")
            if (
                not isinstance(bbox, list)
                or len(bbox) != 4
                or not all(map(_finite, bbox))
                or bbox[2] <= 0
                or bbox[3] <= 0
            ):
                raise _fail(
                    fmt, path, f"{where}: bad bbox {bbox!r} (expected [x, y, w, h], w, h > 0)"
                )
            x, y, w, h = (float(v) for v in bbox)
            parts = [np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]])]
        regions[ann["image_id"]].append((parts, target))
    out = [_image(name, regions[k], mpp, size) for k, (name, mpp, size) in images.items()]
    return out, skipped


# ---------------------------------------------------------------- xView2 / xBD

_WKT = re.compile(r"^\s*(MULTIPOLYGON|POLYGON)\s*(\(.*\)|EMPTY)\s*$", re.IGNORECASE | re.DOTALL)


def parse_wkt(text: Any) -> list[np.ndarray] | None:
    """Outer rings (K, 2) of a WKT ``POLYGON`` / ``MULTIPOLYGON`` (holes dropped), None when
    EMPTY; raises ValueError for anything else."""
    m = _WKT.match(text) if isinstance(text, str) else None
    if m is None:
        raise ValueError("not a WKT POLYGON or MULTIPOLYGON")
    body = m.group(2)
    if body.upper() == "EMPTY":
        return None
    ring_depth = 2 if m.group(1).upper() == "POLYGON" else 3
    depth, start, first, parts = 0, 0, True, []
    for i, ch in enumerate(body):
        if ch == "(":
            depth += 1
            if depth == ring_depth - 1:
                first = True  # a new polygon: its first ring is the outline
            elif depth == ring_depth:
                start = i + 1
            elif depth > ring_depth:
                raise ValueError("too deeply nested")
        elif ch == ")":
            if depth == ring_depth and first:
                pts = []
                for pair in body[start:i].split(","):
                    xy = pair.split()
                    if len(xy) not in (2, 3):
                        raise ValueError(f"bad point {pair.strip()!r}")
                    pts.append((float(xy[0]), float(xy[1])))
                ring = np.array(pts, float)
                if len(ring) < 3 or not np.all(np.isfinite(ring)):
                    raise ValueError("a ring needs >= 3 finite points")
                parts.append(ring)
                first = False
            depth -= 1
            if depth < 0:
                raise ValueError("unbalanced parentheses")
    if depth != 0 or not parts:
        raise ValueError("unbalanced parentheses" if depth else "no ring")
    return parts


def _xbd_image(path: Path, doc: Any, classes: Mapping[str, str], skipped: Counter) -> LabelledImage:
    fmt = "xbd"
    if (
        not isinstance(doc, dict)
        or not isinstance(doc.get("features"), dict)
        or not isinstance(doc["features"].get("xy"), list)
    ):
        raise _fail(fmt, path, "not an xBD label file (expected 'features': {'xy': [...]})")
    meta = doc.get("metadata") if isinstance(doc.get("metadata"), dict) else {}
    name = meta.get("img_name") if isinstance(meta.get("img_name"), str) else path.stem + ".png"
    regions = []
    for i, feat in enumerate(doc["features"]["xy"]):
        where = f"features.xy[{i}]"
        if not isinstance(feat, dict):
            raise _fail(fmt, path, f"{where}: expected an object")
        props = feat.get("properties") if isinstance(feat.get("properties"), dict) else {}
        ftype = props.get("feature_type", "building")
        if ftype != "building":
            skipped[f"feature_type:{ftype}"] += 1
            continue
        try:
            parts = parse_wkt(feat.get("wkt"))
        except ValueError as exc:
            raise _fail(
                fmt, path, f"{where}: bad polygon ({exc}): {str(feat.get('wkt'))[:60]!r}"
            ) from None
        if parts is None:
            skipped["empty polygon"] += 1
            continue
        target = (
            _target(fmt, path, props["subtype"], classes, where)
            if "subtype" in props
            else "healthy"
        )
        if target == "skip":
            skipped[f"class:{props.get('subtype')}"] += 1
            continue
        regions.append((parts, target))
    # xBD's RGB tiles are pan-sharpened: their pixel is the panchromatic resolution
    # (`pan_resolution`, ~0.5 m); `gsd` is the multispectral one, about 4x coarser.
    mpp = _positive(meta.get("pan_resolution")) or _positive(meta.get("gsd"))
    return _image(name, regions, mpp, _size(meta))


def parse_xbd(path: Path, classes: Mapping[str, str]) -> tuple[list[LabelledImage], Counter]:
    files = sorted(path.glob("*.json")) if path.is_dir() else [path]
    if not files:
        raise ModelError(f"xbd: no label JSON files in {path}")
    skipped: Counter = Counter()
    return [_xbd_image(f, _read_json("xbd", f), classes, skipped) for f in files], skipped


# ---------------------------------------------------------------- VIA


def parse_via(
    path: Path, classes: Mapping[str, str], class_attr: str = "class"
) -> tuple[list[LabelledImage], Counter]:
    from models.via import load_via

    aliases = {k: v for k, v in classes.items() if v != "skip"}
    project = load_via(path, class_attr=class_attr, aliases=aliases)
    images = [
        LabelledImage(i.filename, i.boxes, list(i.classes), [[p] for p in i.polygons])
        for i in project.images
    ]
    return images, project.skipped


def _default_images(fmt: str, path: Path) -> Path:
    folder = path if path.is_dir() else path.parent
    if fmt == "xbd" and folder.name == "labels" and (folder.parent / "images").is_dir():
        return folder.parent / "images"
    if fmt == "coco" and (folder / "images").is_dir():
        return folder / "images"
    return folder


def load_labelled(
    spec: str | tuple[str, str | Path],
    images: str | Path | None = None,
    class_map: Mapping[str, str] | None = None,
    mpp: float | None = None,
    camera: tuple[float, float] | None = None,
    class_attr: str = "class",
) -> LabelledSet:
    """Parse one labelled data set (see the module docstring).

    Args:
        spec: ``"FORMAT:PATH"`` or (format, path).
        images: the images folder (default: per format, see the module docstring).
        class_map: label -> healthy / damaged / ignore / skip, over :data:`DEFAULT_CLASSES`.
        mpp: metres per pixel of every image (overrides the labels').
        camera: (altitude m, horizontal field of view deg): each image's metres per pixel
            from its width, where neither ``mpp`` nor the labels give it.
        class_attr: VIA only: the region attribute holding the class.
    """
    fmt, path = parse_data_spec(spec) if isinstance(spec, str) else (spec[0], Path(spec[1]))
    if fmt not in FORMATS:
        raise ModelError(f"data format {fmt!r}: choose from {', '.join(FORMATS)}")
    if mpp is not None and not (_finite(mpp) and mpp > 0):
        raise ModelError(f"metres per pixel must be a positive number, got {mpp!r}")
    if camera is not None and not (
        all(map(_finite, camera)) and camera[0] > 0 and 0 < camera[1] < 180
    ):
        raise ModelError(
            f"camera: altitude > 0 m and field of view in (0, 180) deg, got {camera!r}"
        )
    if not path.exists():
        raise ModelError(f"{fmt}: no such file: {path}")
    classes = {**DEFAULT_CLASSES, **{k.lower(): v for k, v in (class_map or {}).items()}}
    if fmt == "via":
        items, skipped = parse_via(path, classes, class_attr)
    else:
        items, skipped = (parse_coco if fmt == "coco" else parse_xbd)(path, classes)
    image_dir = Path(images) if images is not None else _default_images(fmt, path)
    if not image_dir.is_dir():
        raise ModelError(f"{fmt}: images folder not found: {image_dir}")
    for item in items:
        if not (image_dir / item.filename).is_file():
            raise ModelError(f"{fmt}: {path.name}: image not found: {image_dir / item.filename}")
    if not any(c in ("healthy", "damaged") for i in items for c in i.classes):
        raise ModelError(
            f"{fmt}: {path.name}: no healthy or damaged building labelled "
            f"(skipped: {dict(skipped) or 'none'})"
        )
    return LabelledSet(fmt, path, image_dir, items, skipped, mpp, camera)
