"""Tiny labelled data sets the tests draw themselves: numpy roofs on textured ground, written
as COCO, VIA 2 or xBD label files with their PNG images (``from tests.perception.labelled_fixtures import ...``)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

ROOFS = [(62, 84, 172), (150, 150, 148), (150, 176, 196), (206, 206, 200), (92, 122, 96)]


def draw_images(
    n: int = 3,
    size: tuple[int, int] = (320, 240),
    seed: int = 0,
    per_image: int = 6,
    damaged_every: int = 4,
) -> list[tuple[np.ndarray, list]]:
    """[(BGR image, [(polygon (4, 2), "healthy" | "damaged")])]: rectangular roofs, the
    damaged ones hatched with dark rubble lines."""
    rng = np.random.default_rng(seed)
    w, h = size
    out, k = [], 0
    for _ in range(n):
        img = rng.integers(70, 110, (h, w, 3)).astype(np.uint8)
        buildings: list = []
        tries = 0
        while len(buildings) < per_image and tries < 200:
            tries += 1
            bw, bh = (int(v) for v in rng.integers(18, 40, 2))
            x, y = int(rng.integers(2, w - bw - 2)), int(rng.integers(2, h - bh - 2))
            if any(
                x < b[0][2, 0] + 4
                and b[0][0, 0] < x + bw + 4
                and y < b[0][2, 1] + 4
                and b[0][0, 1] < y + bh + 4
                for b in buildings
            ):
                continue
            cls = "damaged" if k % damaged_every == damaged_every - 1 else "healthy"
            k += 1
            img[y : y + bh, x : x + bw] = ROOFS[int(rng.integers(len(ROOFS)))]
            if cls == "damaged":
                img[y : y + bh : 3, x : x + bw] = 40
                img[y : y + bh, x : x + bw : 4] = 30
            buildings.append(
                (np.array([[x, y], [x + bw, y], [x + bw, y + bh], [x, y + bh]], float), cls)
            )
        out.append((img, buildings))
    return out


def write_images(folder: Path, images: list, prefix: str = "img") -> list[str]:
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for i, (img, _) in enumerate(images):
        name = f"{prefix}_{i:02d}.png"
        cv2.imwrite(str(folder / name), img)
        names.append(name)
    return names


def write_coco(
    path: Path,
    images: list,
    names: list[str],
    gsd: float | None = None,
    classes: dict[str, str] | None = None,
) -> Path:
    """A COCO instances file; ``classes`` renames the two category names."""
    classes = classes or {}
    cats = [
        {"id": 1, "name": classes.get("healthy", "healthy")},
        {"id": 2, "name": classes.get("damaged", "damaged")},
    ]
    doc: dict = {"images": [], "annotations": [], "categories": cats}
    aid = 1
    for i, ((img, buildings), name) in enumerate(zip(images, names, strict=True)):
        entry = {"id": i + 1, "file_name": name, "width": img.shape[1], "height": img.shape[0]}
        if gsd is not None:
            entry["gsd"] = gsd
        doc["images"].append(entry)
        for poly, cls in buildings:
            x0, y0 = poly.min(0)
            x1, y1 = poly.max(0)
            doc["annotations"].append(
                {
                    "id": aid,
                    "image_id": i + 1,
                    "category_id": 1 if cls == "healthy" else 2,
                    "bbox": [x0, y0, x1 - x0, y1 - y0],
                    "segmentation": [poly.ravel().tolist()],
                    "area": float((x1 - x0) * (y1 - y0)),
                    "iscrowd": 0,
                }
            )
            aid += 1
    path.write_text(json.dumps(doc))
    return path


def write_via2(path: Path, images: list, names: list[str]) -> Path:
    meta = {}
    for (_img, buildings), name in zip(images, names, strict=True):
        regions = [
            {
                "shape_attributes": {
                    "name": "polygon",
                    "all_points_x": poly[:, 0].tolist(),
                    "all_points_y": poly[:, 1].tolist(),
                },
                "region_attributes": {"class": cls},
            }
            for poly, cls in buildings
        ]
        meta[f"{name}1"] = {"filename": name, "size": 1, "regions": regions, "file_attributes": {}}
    path.write_text(json.dumps({"_via_settings": {}, "_via_img_metadata": meta}))
    return path


XBD_SUBTYPE = {"healthy": "no-damage", "damaged": "destroyed"}


def wkt(poly: np.ndarray) -> str:
    ring = list(poly) + [poly[0]]
    return "POLYGON ((" + ", ".join(f"{x:.3f} {y:.3f}" for x, y in ring) + "))"


def write_xbd(root: Path, images: list, gsd: float = 0.35) -> Path:
    """The xBD layout: root/images/*.png and root/labels/*.json; returns the labels folder."""
    names = write_images(root / "images", images, "town_0000")
    (root / "labels").mkdir(parents=True, exist_ok=True)
    for (img, buildings), name in zip(images, names, strict=True):
        feats = [
            {
                "properties": {
                    "feature_type": "building",
                    "subtype": XBD_SUBTYPE[cls],
                    "uid": f"{name}-{k}",
                },
                "wkt": wkt(poly),
            }
            for k, (poly, cls) in enumerate(buildings)
        ]
        doc = {
            "features": {"lng_lat": [], "xy": feats},
            "metadata": {
                "img_name": name,
                "width": img.shape[1],
                "height": img.shape[0],
                "gsd": gsd,
                "disaster": "test",
                "disaster_type": "earthquake",
            },
        }
        (root / "labels" / name.replace(".png", ".json")).write_text(json.dumps(doc))
    return root / "labels"
