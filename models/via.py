"""Import VGG Image Annotator (VIA) projects: boxes and healthy/damaged classes per image.

The paper labels its photos with VIA (Dutta and Zisserman, "The VIA Annotation Software
for Images, Audio and Video", 2019). Both JSON flavours are read:

* VIA 2 (and 1): the project file (``_via_img_metadata`` inside, as saved by "Save
  project") or the annotation export (``{key: {filename, size, regions,
  file_attributes}}``). A region has ``shape_attributes`` (``rect``: x, y, width, height;
  ``polygon`` / ``polyline``: all_points_x, all_points_y; ``circle``: cx, cy, r;
  ``ellipse``: cx, cy, rx, ry) and ``region_attributes`` (text, dropdown or radio values as
  strings, checkbox values as ``{option: true}``). VIA 1 stores regions as a dict.
* VIA 3: ``project`` / ``attribute`` / ``file`` / ``view`` / ``metadata``. A region is a
  metadata entry with ``z == []`` and ``xy = [shape, ...]`` (2 rect x, y, w, h; 3 circle
  cx, cy, r; 4 ellipse cx, cy, rx, ry; 6 polyline and 7 polygon x0, y0, x1, y1, ...) and
  ``av = {attribute id: value}``, where the value of a radio / select attribute is an
  option id (checkbox: comma-separated option ids) and of a text attribute the text.

Every region becomes an axis-aligned box (x, y, w, h in pixels, x right, y down from
the image's top-left corner; a polygon's box is its points' bounding box) and a class:
the value of the class attribute (``class_attr``, default ``"class"``, matched without
regard to case) mapped through ``ALIASES`` onto "healthy" or "damaged". Regions with another
class, no class or an unsupported shape (point, line) are skipped and counted in
``ViaProject.skipped``. Anything that is not a VIA project raises
:class:`models.errors.ModelError` with one line saying what and where.

``load_via(path)`` parses; iterating the project yields ``(image, boxes, classes)`` with
the image read by OpenCV (BGR uint8) from ``image_dir`` (default: the JSON file's folder);
``project.frames()`` yields the same as frames with ``gt`` boxes, the shape of the
generated sequences' frames, for the detector's training (a project can be passed to
``models.perception_train.train_detector`` / ``evaluate_detector`` as it is). For the
CLI's ``--data via:PATH`` (metres per pixel, validation split, images folder) see
:mod:`models.labelled`.
"""

from __future__ import annotations

import json
import logging
import math
from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from models.errors import ModelError
from models.labels import GtBox

log = logging.getLogger(__name__)

#: Class labels (lower-cased) accepted for each of the two classes.
ALIASES: dict[str, str] = {
    "healthy": "healthy",
    "intact": "healthy",
    "undamaged": "healthy",
    "no damage": "healthy",
    "no-damage": "healthy",
    "normal": "healthy",
    "damaged": "damaged",
    "damage": "damaged",
    "destroyed": "damaged",
    "collapsed": "damaged",
    "partially damaged": "damaged",
    "partially collapsed": "damaged",
}

_V3_SHAPES = {
    1: "point",
    2: "rect",
    3: "circle",
    4: "ellipse",
    5: "line",
    6: "polyline",
    7: "polygon",
}


@dataclass
class ViaImage:
    """The labelled regions of one image: ``boxes`` (N, 4) float32 x, y, w, h; ``classes``
    N names; ``polygons`` N (K, 2) outlines (a rect's four corners)."""

    filename: str
    boxes: np.ndarray
    classes: list[str]
    polygons: list[np.ndarray] = field(default_factory=list)


@dataclass
class ViaFrame:
    """A labelled photo: ``image`` BGR uint8 and its ``gt`` boxes."""

    index: int
    image: np.ndarray
    gt: list[GtBox]
    polygons: list[list[np.ndarray]] = field(default_factory=list)  # per gt box, its outline parts
    mpp: float | None = None  # metres per pixel (VIA does not record it; the caller may)
    name: str = ""


@dataclass
class ViaProject:
    """A parsed VIA project; iterate it for ``(image, boxes, classes)``."""

    path: Path
    version: int
    images: list[ViaImage]
    image_dir: Path
    skipped: Counter = field(default_factory=Counter)

    def __len__(self) -> int:
        return len(self.images)

    def image_path(self, item: ViaImage) -> Path:
        return self.image_dir / item.filename

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray, list[str]]]:
        import cv2

        for item in self.images:
            path = self.image_path(item)
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                raise ModelError(f"via: {self.path.name}: cannot read image {path}")
            yield image, item.boxes, item.classes

    def frames(self) -> Iterator[ViaFrame]:
        """The images as frames with ground truth, shaped like the generated sequences'
        (``image``, ``gt`` boxes with id, cls, x, y, w, h, visibility), so the detector's
        training takes labelled photos and generated sequences alike. Ids number the
        regions of each image from 1 (photos are not tracks)."""
        for index, ((image, boxes, classes), item) in enumerate(
            zip(self, self.images, strict=True)
        ):
            gt = [
                GtBox(i + 1, c, *(float(v) for v in box), 1.0)
                for i, (box, c) in enumerate(zip(boxes, classes, strict=True))
            ]
            yield ViaFrame(index, image, gt, [[p] for p in item.polygons], None, item.filename)


def _fail(path: Path, msg: str) -> ModelError:
    return ModelError(f"via: {path.name}: {msg}")


def _num(path: Path, where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise _fail(path, f"{where}: expected a number, got {value!r}")
    return float(value)


def _outline(path: Path, where: str, shape: str, values: dict[str, Any]) -> np.ndarray | None:
    """(K, 2) outline of a region, or None for shapes without an area (point, line)."""

    def get(key: str) -> float:
        if key not in values:
            raise _fail(path, f"{where}: {shape} without '{key}'")
        return _num(path, f"{where}.{key}", values[key])

    if shape == "rect":
        x, y, w, h = get("x"), get("y"), get("width"), get("height")
        if w <= 0 or h <= 0:
            raise _fail(path, f"{where}: rect with non-positive size {w} x {h}")
        return np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]])
    if shape in ("polygon", "polyline"):
        xs, ys = values.get("all_points_x"), values.get("all_points_y")
        if (
            not isinstance(xs, list)
            or not isinstance(ys, list)
            or len(xs) != len(ys)
            or len(xs) < 3
        ):
            raise _fail(
                path, f"{where}: {shape} needs all_points_x and all_points_y of equal length >= 3"
            )
        return np.array(
            [[_num(path, where, a), _num(path, where, b)] for a, b in zip(xs, ys, strict=True)]
        )
    if shape == "circle":
        cx, cy, r = get("cx"), get("cy"), get("r")
        return np.array([[cx - r, cy - r], [cx + r, cy + r]])
    if shape == "ellipse":
        cx, cy, rx, ry = get("cx"), get("cy"), get("rx"), get("ry")
        return np.array([[cx - rx, cy - ry], [cx + rx, cy + ry]])
    return None


def _v3_outline(path: Path, where: str, xy: list) -> tuple[str, np.ndarray | None]:
    if not xy:
        return "none", None
    code = xy[0]
    shape = _V3_SHAPES.get(code) if isinstance(code, int) and not isinstance(code, bool) else None
    if shape is None:
        raise _fail(path, f"{where}: unknown VIA 3 shape code {code!r}")
    v = [_num(path, where, a) for a in xy[1:]]
    need = {"point": 2, "rect": 4, "circle": 3, "ellipse": 4, "line": 4}
    if shape in need and len(v) < need[shape]:
        raise _fail(path, f"{where}: {shape} needs {need[shape]} numbers, got {len(v)}")
    if shape == "rect":
        x, y, w, h = v[:4]
        if w <= 0 or h <= 0:
            raise _fail(path, f"{where}: rect with non-positive size {w} x {h}")
        return shape, np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]])
    if shape == "circle":
        cx, cy, r = v[:3]
        return shape, np.array([[cx - r, cy - r], [cx + r, cy + r]])
    if shape == "ellipse":
        cx, cy, rx, ry = v[:4]
        return shape, np.array([[cx - rx, cy - ry], [cx + rx, cy + ry]])
    if shape in ("polygon", "polyline"):
        if len(v) < 6 or len(v) % 2:
            raise _fail(path, f"{where}: {shape} needs an even number (>= 6) of coordinates")
        return shape, np.array(v).reshape(-1, 2)
    return shape, None


def _class_of(value: Any, aliases: Mapping[str, str]) -> str | None:
    """A region attribute value -> "healthy" / "damaged" / None."""
    if isinstance(value, dict):  # VIA 2 checkbox: {option: true, ...}
        picked = [k for k, v in value.items() if v]
        if len(picked) != 1:
            return None
        value = picked[0]
    if not isinstance(value, str):
        return None
    return aliases.get(value.strip().lower())


def _find_key(d: Mapping[str, Any], name: str) -> str | None:
    for k in d:
        if k.lower() == name.lower():
            return k
    return None


def _image(filename: str, regions: list[tuple[np.ndarray, str]]) -> ViaImage:
    boxes = np.array(
        [[*pts.min(axis=0), *(pts.max(axis=0) - pts.min(axis=0))] for pts, _ in regions], np.float32
    ).reshape(-1, 4)
    return ViaImage(filename, boxes, [c for _, c in regions], [pts for pts, _ in regions])


def _parse_v2(
    path: Path, meta: Any, class_attr: str, aliases: Mapping[str, str], skipped: Counter
) -> list[ViaImage]:
    if not isinstance(meta, dict):
        raise _fail(path, "_via_img_metadata must be an object")
    images = []
    for key, entry in meta.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("filename"), str):
            raise _fail(path, f"image '{key}': expected an object with a 'filename'")
        regions = entry.get("regions", [])
        if isinstance(regions, dict):  # VIA 1
            regions = list(regions.values())
        if not isinstance(regions, list):
            raise _fail(path, f"image '{key}': 'regions' must be a list")
        out = []
        for i, reg in enumerate(regions):
            where = f"image '{entry['filename']}' region {i}"
            if not isinstance(reg, dict) or not isinstance(reg.get("shape_attributes"), dict):
                raise _fail(path, f"{where}: no shape_attributes")
            sa = reg["shape_attributes"]
            shape = sa.get("name")
            if not isinstance(shape, str):
                raise _fail(path, f"{where}: shape_attributes without a 'name'")
            pts = _outline(path, where, shape, sa)
            if pts is None:
                skipped[f"shape:{shape}"] += 1
                continue
            ra = reg.get("region_attributes", {})
            if not isinstance(ra, dict):
                raise _fail(path, f"{where}: region_attributes must be an object")
            k = _find_key(ra, class_attr)
            cls = _class_of(ra[k], aliases) if k is not None else None
            if cls is None:
                skipped["no class" if k is None else f"class:{ra[k]}"] += 1
                continue
            out.append((pts, cls))
        images.append(_image(entry["filename"], out))
    return images


def _parse_v3(
    path: Path, doc: dict, class_attr: str, aliases: Mapping[str, str], skipped: Counter
) -> list[ViaImage]:
    for key in ("attribute", "file", "view", "metadata"):
        if not isinstance(doc.get(key), dict):
            raise _fail(path, f"VIA 3 project without a '{key}' object")
    attrs = doc["attribute"]
    aid = None
    for k, a in attrs.items():
        if isinstance(a, dict) and str(a.get("aname", "")).lower() == class_attr.lower():
            aid = k
            break
    if aid is None:
        names = sorted(str(a.get("aname")) for a in attrs.values() if isinstance(a, dict))
        raise _fail(
            path, f"no attribute named '{class_attr}' (attributes: {', '.join(names) or 'none'})"
        )
    attr = attrs[aid]
    options = attr.get("options") or {}
    if not isinstance(options, dict):
        raise _fail(path, f"attribute '{class_attr}': options must be an object")
    a_type = attr.get("type", 1)

    def label(value: Any) -> str | None:
        if not isinstance(value, str):
            return None
        if a_type == 2:  # checkbox: comma-separated option ids
            ids = [v for v in value.split(",") if v]
            if len(ids) != 1:
                return None
            value = ids[0]
        if a_type in (2, 3, 4):
            value = options.get(value, value)
        return _class_of(value, aliases)

    files = {}
    for fid, f in doc["file"].items():
        if not isinstance(f, dict) or not isinstance(f.get("fname"), str):
            raise _fail(path, f"file '{fid}': expected an object with an 'fname'")
        # loc 3 (a file URI or path) names the file in src; local (1), http (2) and inline
        # (4) files are looked up by name in image_dir (nothing is downloaded)
        src = f.get("src")
        files[str(fid)] = src if f.get("loc") == 3 and isinstance(src, str) and src else f["fname"]
    view_file = {}
    for vid, v in doc["view"].items():
        fids = v.get("fid_list") if isinstance(v, dict) else None
        if not isinstance(fids, list) or not fids:
            raise _fail(path, f"view '{vid}': expected a non-empty fid_list")
        if len(fids) != 1:
            skipped["multi-file view"] += 1
            continue
        if str(fids[0]) not in files:
            raise _fail(path, f"view '{vid}' names unknown file {fids[0]!r}")
        view_file[str(vid)] = files[str(fids[0])]
    per_file: dict[str, list[tuple[np.ndarray, str]]] = {name: [] for name in view_file.values()}
    for mid, m in doc["metadata"].items():
        where = f"metadata '{mid}'"
        if (
            not isinstance(m, dict)
            or not isinstance(m.get("xy"), list)
            or not isinstance(m.get("z", []), list)
        ):
            raise _fail(path, f"{where}: expected an object with 'xy' and 'z' lists")
        if m.get("z"):
            skipped["temporal"] += 1
            continue
        if not m["xy"]:  # a file-level attribute, not a region
            continue
        vid = str(m.get("vid"))
        if vid not in view_file:
            raise _fail(path, f"{where}: unknown view {m.get('vid')!r}")
        shape, pts = _v3_outline(path, where, m["xy"])
        if pts is None:
            skipped[f"shape:{shape}"] += 1
            continue
        av = m.get("av", {})
        if not isinstance(av, dict):
            raise _fail(path, f"{where}: 'av' must be an object")
        cls = label(av.get(aid))
        if cls is None:
            skipped["no class" if aid not in av else f"class:{av[aid]}"] += 1
            continue
        per_file[view_file[vid]].append((pts, cls))
    return [_image(name, regions) for name, regions in per_file.items()]


def load_via(
    path: str | Path,
    image_dir: str | Path | None = None,
    class_attr: str = "class",
    aliases: Mapping[str, str] | None = None,
) -> ViaProject:
    """Parse a VIA 2 or VIA 3 JSON project (see the module docstring).

    Args:
        path: the JSON file.
        image_dir: where the images are; default the JSON file's folder.
        class_attr: name of the region attribute holding the class (any case).
        aliases: label -> "healthy" / "damaged" (lower-case keys); default ``ALIASES``.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ModelError(f"via: no such file: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelError(f"via: cannot read {path}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise _fail(path, f"not JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    if not isinstance(doc, dict):
        raise _fail(path, "not a VIA project (top level is not an object)")
    aliases = ALIASES if aliases is None else {k.lower(): v for k, v in aliases.items()}
    skipped: Counter = Counter()
    if {"attribute", "metadata", "file"} <= doc.keys():
        version, images = 3, _parse_v3(path, doc, class_attr, aliases, skipped)
    elif "_via_img_metadata" in doc:
        version, images = 2, _parse_v2(path, doc["_via_img_metadata"], class_attr, aliases, skipped)
    elif doc and all(isinstance(v, dict) and "filename" in v for v in doc.values()):
        version, images = 2, _parse_v2(path, doc, class_attr, aliases, skipped)
    else:
        raise _fail(
            path, "not a VIA 2 or VIA 3 project (no _via_img_metadata, no attribute/file/metadata)"
        )
    n = sum(len(i.classes) for i in images)
    if skipped:
        log.warning(
            "via: regions skipped",
            extra={
                "file": str(path),
                "kept": n,
                **{k.replace(":", "_").replace(" ", "_"): v for k, v in skipped.items()},
            },
        )
    if n == 0:
        raise _fail(
            path,
            f"no region with a healthy/damaged '{class_attr}' attribute "
            f"(skipped: {dict(skipped) or 'none'})",
        )
    return ViaProject(path, version, images, Path(image_dir) if image_dir else path.parent, skipped)


def iter_via(
    path: str | Path, image_dir: str | Path | None = None, class_attr: str = "class"
) -> Iterator[tuple[np.ndarray, np.ndarray, list[str]]]:
    """Yield ``(image BGR uint8, boxes (N, 4) x, y, w, h, classes)`` for each labelled image."""
    yield from load_via(path, image_dir, class_attr)
