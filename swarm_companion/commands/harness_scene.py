"""`swarm-companion harness scene`: draw a synthetic disaster scene to a PNG + ground truth.

Writes ``OUT`` (the orthophoto, north up, ``--gsd`` m/px) and ``OUT`` with ``.json`` for
the ground truth: centre, gsd, size and every building's id, class, centre and footprint
in lat/lon and in local east/north metres. ``--overlay`` also writes ``*_overlay.png``
with the footprints drawn (green healthy, red damaged).
"""

from __future__ import annotations

import argparse

from swarm_companion.errors import UsageError


def pair(text: str, what: str) -> tuple[float, float]:
    """ "A,B" -> (A, B) floats, else a UsageError naming ``what``."""
    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        raise UsageError(f"{what} must be two numbers A,B, got {text!r}") from None
    return a, b


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    parser.add_argument(
        "--size", default="200,200", help="EAST,NORTH extent in metres (default 200,200)"
    )
    parser.add_argument("--gsd", type=float, default=0.1, help="metres per pixel (default 0.1)")
    parser.add_argument("--centre", default="37.17,37.03", help="LAT,LON of the scene centre")
    parser.add_argument(
        "--buildings", type=int, default=None, help="number of buildings (default: town density)"
    )
    parser.add_argument(
        "--damaged-fraction",
        type=float,
        default=0.4,
        help="share of damaged buildings (default 0.4)",
    )
    parser.add_argument(
        "--overlay", action="store_true", help="also write the footprints drawn over the image"
    )
    parser.add_argument("--out", default="scene.png", help="output PNG (default scene.png)")


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    import cv2
    import numpy as np

    from sitl_harness.scene import generate_scene

    out = Path(args.out)
    if out.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise UsageError(f"--out must end in .png or .jpg, got {args.out!r}")
    scene = generate_scene(
        args.seed,
        size_m=pair(args.size, "--size"),
        gsd=args.gsd,
        centre=pair(args.centre, "--centre"),
        n_buildings=args.buildings,
        damaged_fraction=args.damaged_fraction,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), scene.image):
        raise UsageError(f"cannot write {out}")
    doc = {
        "seed": args.seed,
        "centre": list(scene.centre),
        "gsd": scene.gsd,
        "size_m": list(scene.size_m),
        "image": out.name,
        "buildings": [],
    }
    for b in scene.buildings:
        lat, lon = scene.to_latlon(b.footprint[:, 0], b.footprint[:, 1])
        clat, clon = scene.to_latlon(*b.centre)
        doc["buildings"].append(
            {
                "id": b.id,
                "class": b.cls,
                "shape": b.shape,
                "roof": b.roof,
                "height_m": round(b.height, 2),
                "centre_latlon": [float(clat), float(clon)],
                "centre_en": [round(v, 3) for v in b.centre],
                "footprint_latlon": [[float(a), float(o)] for a, o in zip(lat, lon, strict=True)],
                "footprint_en": np.round(b.footprint, 3).tolist(),
            }
        )
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1))
    if args.overlay:
        img = scene.image.copy()
        for b in scene.buildings:
            x, y = scene.local_to_pixel(b.footprint[:, 0], b.footprint[:, 1])
            colour = (0, 0, 255) if b.cls == "damaged" else (0, 220, 0)
            cv2.polylines(img, [np.round(np.c_[x, y]).astype(np.int32)], True, colour, 2)
        cv2.imwrite(str(out.with_name(out.stem + "_overlay" + out.suffix)), img)
    n_dam = sum(b.cls == "damaged" for b in scene.buildings)
    print(
        f"{out}: {scene.image.shape[1]}x{scene.image.shape[0]} px, {len(scene.buildings)} buildings "
        f"({n_dam} damaged); ground truth in {out.with_suffix('.json')}"
    )
    return 0
