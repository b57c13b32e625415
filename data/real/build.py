"""Build data/real/xbd/{train,val,heldout} from real xBD (xView2) tiles and labels.

The tiles and their official xBD label JSON were found committed in public GitHub
repositories (MANIFEST.json names repository, commit and path of each). Run it on your own
copy of xBD to rebuild the same splits, or edit SPLITS to choose others::

    python data/real/build.py SRC_DIR [--out data/real]

SRC_DIR holds the source files flat: ``<tile>_post_disaster.png`` / ``.json`` (and
``_pre_disaster`` for pre-disaster tiles), exactly as xBD ships them. Each output image is
a band of rows of a source tile (the whole tile by default), written as JPEG (quality 90)
with an xBD label file whose polygons are clipped to the band; a building left with less
than half its area in the band becomes ``un-classified`` (an ignore region: neither taught
nor scored). Splits are by location: no tile (pre or post) of a held-out band is in
training or validation, except the other bands of the one fire tile, cut into disjoint
row bands because it is the only one with many damaged buildings.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

LICENCE = "CC BY-NC-SA 4.0 (xBD / xView2, Gupta et al. 2019, https://xview2.org)"
SOURCES = {  # where each source tile's image and label were found (repository, commit, path)
    "santa-rosa-wildfire_00000007_post": (
        (
            "DIUx-xView/xView2_baseline",
            "821d9f8b9201ee7952aef13b073c9fd38ce11d4b",
            "overlay_output_to_image/santa-rosa-wildfire_00000007_post_disaster.png",
        ),
        (
            "Tonumou/CSE499A.15-Msrb-",
            "7c67092b6e8c55f72c157a9ed6e438796d29860c",
            "data/processed_labels/santa-rosa-wildfire_00000007_post_disaster.json",
        ),
    ),
    **{
        f"hurricane-florence_{n}_{phase}": (
            (
                "jeremiahf24/ADS-Capstone",
                "2ada54d3060eda2bc2011e85fe006de5b3cec7c9",
                f"Images/hurricane-florence_{n}_{phase}_disaster.png",
            ),
            (
                "jeremiahf24/ADS-Capstone",
                "2ada54d3060eda2bc2011e85fe006de5b3cec7c9",
                f"Data/hurricane-florence_{n}_{phase}_disaster.json",
            ),
        )
        for n in ("00000086", "00000088", "00000091", "00000093", "00000094", "00000096")
        for phase in ("pre", "post")
    },
}
# split -> [(source tile, first row, end row)]; rows of the 1024 x 1024 tile
SPLITS = {
    "train": [
        ("santa-rosa-wildfire_00000007_post", 0, 512),
        ("hurricane-florence_00000091_post", 0, 1024),
        ("hurricane-florence_00000091_pre", 0, 1024),
        ("hurricane-florence_00000088_post", 0, 1024),
        ("hurricane-florence_00000093_post", 0, 1024),
    ],
    "val": [
        ("santa-rosa-wildfire_00000007_post", 512, 768),
        ("hurricane-florence_00000096_post", 0, 1024),
    ],
    "heldout": [
        ("santa-rosa-wildfire_00000007_post", 768, 1024),
        ("hurricane-florence_00000086_post", 0, 1024),
        ("hurricane-florence_00000094_post", 0, 1024),
    ],
}


def clip_rows(poly: np.ndarray, y0: float, y1: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon (K, 2) to the band y0 <= y <= y1."""
    out = poly
    for y, keep_above in ((y0, True), (y1, False)):
        inside = (out[:, 1] >= y) if keep_above else (out[:, 1] <= y)
        pts = []
        for i in range(len(out)):
            a, b = out[i - 1], out[i]
            ia, ib = inside[i - 1], inside[i]
            if ia != ib:
                t = (y - a[1]) / (b[1] - a[1])
                pts.append(a + t * (b - a))
            if ib:
                pts.append(b)
        if len(pts) < 3:
            return np.zeros((0, 2))
        out = np.array(pts)
    return out


def area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1))))


def wkt(parts: list[np.ndarray]) -> str:
    rings = ["((" + ", ".join(f"{x:.2f} {y:.2f}" for x, y in [*p, p[0]]) + "))" for p in parts]
    return f"POLYGON {rings[0]}" if len(rings) == 1 else "MULTIPOLYGON (" + ", ".join(rings) + ")"


def band(src: Path, tile: str, y0: int, y1: int) -> tuple[np.ndarray, dict]:
    """The image rows y0..y1 of a source tile and its xBD label, polygons clipped."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from models.labelled import parse_wkt

    stem = tile.replace("_post", "_post_disaster").replace("_pre", "_pre_disaster")
    image = cv2.imread(str(src / f"{stem}.png"), cv2.IMREAD_COLOR)
    if image is None:
        raise SystemExit(f"build: cannot read {src / (stem + '.png')}")
    doc = json.loads((src / f"{stem}.json").read_text())
    feats = []
    for f in doc["features"]["xy"]:
        parts = parse_wkt(f["wkt"]) or []
        kept = [clip_rows(p, y0, y1) for p in parts]
        kept = [k - (0, y0) for k in kept if len(k) >= 3]
        if not kept:
            continue
        props = dict(f["properties"])
        if sum(map(area, kept)) < 0.5 * sum(map(area, parts)):
            props["subtype"] = "un-classified"
        feats.append({"properties": props, "wkt": wkt(kept)})
    return image[y0:y1], {"metadata": dict(doc["metadata"]), "features": {"xy": feats}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", type=Path)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    args = ap.parse_args(argv)
    manifest = []
    for split, items in SPLITS.items():
        for tile, y0, y1 in items:
            image, label = band(args.src, tile, y0, y1)
            name = f"{tile}_disaster" + ("" if (y0, y1) == (0, 1024) else f"_rows{y0}-{y1}")
            folder = args.out / "xbd" / split
            (folder / "images").mkdir(parents=True, exist_ok=True)
            (folder / "labels").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(
                str(folder / "images" / f"{name}.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, 90]
            )
            meta = label["metadata"]
            meta.update(img_name=f"{name}.jpg", height=y1 - y0, width=image.shape[1])
            (folder / "labels" / f"{name}.json").write_text(json.dumps(label))
            subtypes: dict[str, int] = {}
            for f in label["features"]["xy"]:
                st = f["properties"].get("subtype", "none (pre-disaster)")
                subtypes[st] = subtypes.get(st, 0) + 1
            (img_repo, img_commit, img_path), (lab_repo, lab_commit, lab_path) = SOURCES[tile]
            manifest.append(
                {
                    "image": f"{name}.jpg",
                    "split": split,
                    "disaster": meta.get("disaster"),
                    "disaster_type": meta.get("disaster_type"),
                    "mpp": meta.get("pan_resolution"),
                    "rows": [y0, y1],
                    "buildings": subtypes,
                    "source_image": {
                        "repository": img_repo,
                        "commit": img_commit,
                        "path": img_path,
                    },
                    "source_label": {
                        "repository": lab_repo,
                        "commit": lab_commit,
                        "path": lab_path,
                    },
                    "licence": LICENCE,
                    "changes": "rows cut, polygons clipped, PNG -> JPEG q90",
                }
            )
    (args.out / "MANIFEST.json").write_text(
        json.dumps({"licence": LICENCE, "images": manifest}, indent=1) + "\n"
    )
    print(f"wrote {len(manifest)} images under {args.out / 'xbd'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
