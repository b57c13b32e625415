"""The shipped real labelled images (data/real): manifest, splits, scale, provenance."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from models.labelled import load_labelled

REAL = Path(__file__).resolve().parents[2] / "data" / "real"
SPLITS = ("train", "val", "heldout")


def manifest() -> dict:
    return json.loads((REAL / "MANIFEST.json").read_text())


def test_every_image_has_its_provenance_and_licence():
    entries = manifest()["images"]
    on_disk = {p.name for s in SPLITS for p in (REAL / "xbd" / s / "images").iterdir()}
    assert {e["image"] for e in entries} == on_disk
    for e in entries:
        for src in (e["source_image"], e["source_label"]):
            assert src["repository"].count("/") == 1 and len(src["commit"]) == 40 and src["path"]
        assert "CC BY-NC-SA 4.0" in e["licence"]
    size = sum(p.stat().st_size for p in (REAL / "xbd").rglob("*") if p.is_file())
    assert size < 5_000_000  # a few MB in the repository


def test_splits_are_disjoint_by_location():
    by_split: dict[str, set] = {s: set() for s in SPLITS}
    bands: dict[str, list] = {}
    for e in manifest()["images"]:
        tile = e["source_image"]["path"].split("/")[-1].replace("_pre_", "_post_")
        by_split[e["split"]].add(tile)
        bands.setdefault(tile, []).append(tuple(e["rows"]))
    for a in SPLITS:
        for b in SPLITS:
            if a < b:
                shared = by_split[a] & by_split[b]
                # only the fire tile is shared, as disjoint row bands
                assert all("santa-rosa" in t for t in shared)
    for rows in bands.values():
        rows = sorted(rows)
        assert (
            all(r0[1] <= r1[0] for r0, r1 in zip(rows, rows[1:], strict=False))
            or len(set(rows)) == 1
        )


@pytest.mark.parametrize("split", SPLITS)
def test_splits_load_at_the_pan_sharpened_scale_with_provenance(split):
    s = load_labelled(f"xbd:{REAL / 'xbd' / split / 'labels'}")
    summary = s.summary()
    assert summary["damaged"] >= 10 and summary["healthy"] >= 50
    assert all(0.4 < i.mpp < 0.6 for i in s.images)  # pan_resolution, not the 2 m gsd
    assert sorted(p["image"] for p in summary["provenance"]) == sorted(summary["images"])


def test_band_clipping():
    spec = importlib.util.spec_from_file_location("build_real", REAL / "build.py")
    build = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build)
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    half = build.clip_rows(square, 5.0, 20.0)
    assert build.area(half) == pytest.approx(50.0)
    assert half[:, 1].min() == pytest.approx(5.0)
    assert len(build.clip_rows(square, 20.0, 30.0)) == 0
