"""The DAN learns from labelled stills: view pairs (models.perception_train.still_pairs),
training on them, and `train dan --data` (weights, metadata with provenance, bad input)."""

from __future__ import annotations

import json
from types import SimpleNamespace as NS

import numpy as np
import pytest
import torch

from models.detector import Detector
from models.labelled import load_labelled
from models.perception_train import TRAIN_VISIBILITY, StillMotion, still_pairs, train_dan
from swarm_companion import cli
from tests.perception.labelled_fixtures import draw_images, write_coco, write_images

GSD = 0.35  # the stills are 2x coarser than the model's 0.175 m/px: resampled 2x up


@pytest.fixture
def coco(tmp_path):
    """A tiny COCO set (2 images of 6 rectangular roofs) with a provenance manifest."""
    images = draw_images(2, (320, 240), seed=3)
    names = write_images(tmp_path / "images", images)
    path = write_coco(tmp_path / "labels.json", images, names, gsd=GSD)
    manifest = {"images": [{"image": n, "source": f"test fixture {n}"} for n in names]}
    (tmp_path / "MANIFEST.json").write_text(json.dumps(manifest))
    return path, images


def _centre(box):
    return np.array([box.x + box.w / 2, box.y + box.h / 2])


def _full(m):
    return np.vstack([m, [0, 0, 1]])


def test_view_pairs_follow_the_objects(coco):
    path, images = coco
    data = load_labelled(f"coco:{path}")
    torch.manual_seed(0)
    pairs = still_pairs(data, 10, (320, 240), model_mpp=GSD / 2, seed=1, jitter=0.1)
    assert len(pairs) == 20
    shared = 0
    for k, (a, b) in enumerate(pairs):
        for view in (a, b):
            assert view.image.shape == (240, 320, 3) and view.image.dtype == np.uint8
            for g in view.gt:  # inside the view, clipped by the camera's rule
                assert g.x >= 0 and g.y >= 0 and g.x + g.w <= 320 and g.y + g.h <= 240
                assert TRAIN_VISIBILITY <= g.visibility <= 1
        # a building seen whole in both views is the same object: the motion between the
        # views carries its centre in A onto its centre in B (roofs are rectangles)
        a_to_b = _full(b.matrix) @ np.linalg.inv(_full(a.matrix))
        in_b = {g.id: g for g in b.gt}
        for g in a.gt:
            if g.id in in_b and g.visibility == 1 and in_b[g.id].visibility == 1:
                shared += 1
                moved = a_to_b[:2, :2] @ _centre(g) + a_to_b[:2, 2]
                assert np.abs(moved - _centre(in_b[g.id])).max() < 0.5
        # and the box is that building's: its centre maps back onto the labelled outline's
        # centre in the still (resampled 2x up)
        _, buildings = images[k // 10]
        for g in a.gt:
            if g.visibility == 1 and g.w > 8 and g.h > 8:
                poly, _ = buildings[g.id - 1]
                still_xy = (np.linalg.inv(_full(a.matrix)) @ [*_centre(g), 1])[:2] / 2
                assert np.abs(still_xy - poly.mean(0)).max() < 1.0
    assert shared >= 5  # the check above ran


def test_dropped_objects_are_absent_from_one_view(coco):
    path, _ = coco
    data = load_labelled(f"coco:{path}")
    keep = still_pairs(data, 1, model_mpp=GSD / 2, seed=2, motion=StillMotion(drop=0.0))
    drop = still_pairs(data, 1, model_mpp=GSD / 2, seed=2, motion=StillMotion(drop=1.0))
    # the first pair: the same views either way (the drops are drawn after them; later
    # pairs' views differ, the drops took random draws)
    (ka, kb), (da, db) = keep[0], drop[0]
    assert np.array_equal(ka.image, da.image) and np.array_equal(kb.image, db.image)
    ids = {g.id for g in ka.gt}, {g.id for g in kb.gt}
    both = ids[0] & ids[1]
    assert both
    got = {g.id for g in da.gt}, {g.id for g in db.gt}
    assert not got[0] & got[1]  # every shared object left one of the views
    assert got[0] | got[1] == ids[0] | ids[1]  # ... and is still in the other
    assert ids[0] - both <= got[0] and ids[1] - both <= got[1]  # the others stay
    for da, db in drop:
        assert not {g.id for g in da.gt} & {g.id for g in db.gt}


def test_views_show_the_roofs_their_boxes_name(coco):
    """Without jitter, the view's pixel at a whole healthy box's centre has the colour of
    that building's roof in the still."""
    path, images = coco
    data = load_labelled(f"coco:{path}")
    checked = 0
    for k, (a, b) in enumerate(still_pairs(data, 4, model_mpp=GSD / 2, seed=3)):
        img, buildings = images[k // 4]
        for view in (a, b):
            for g in view.gt:
                poly, cls = buildings[g.id - 1]
                if cls == "healthy" and g.visibility == 1:
                    x, y = (int(v) for v in poly.mean(0))
                    u, v = (int(round(c)) for c in _centre(g))
                    diff = view.image[v, u].astype(int) - img[y, x].astype(int)
                    assert np.abs(diff).max() <= 12, (view.image[v, u], img[y, x])
                    checked += 1
    assert checked >= 5


def test_train_dan_on_stills_alone_and_mixed(coco):
    path, _ = coco
    data = load_labelled(f"coco:{path}")
    det = Detector().eval()
    kw = dict(steps=3, pairs=2, input_size=(160, 120), progress=False, model_mpp=GSD)
    dan, stats = train_dan(det, [], stills=data, pairs_per_still=2, **kw)
    assert stats["sequences"] == 0 and stats["still_pairs"] == 4
    assert np.isfinite(stats["final_loss"]["forward"])
    seq = NS(frames=[NS(image=np.full((120, 160, 3), 90, np.uint8), gt=[])] * 2)
    seq.frames[0] = NS(
        image=seq.frames[0].image,
        gt=[NS(id=1, cls="healthy", x=10, y=10, w=30, h=30, visibility=1.0)],
    )
    _, stats = train_dan(det, [seq], stills=data, pairs_per_still=1, still_share=0.5, **kw)
    assert stats["sequences"] == 1 and stats["still_pairs"] == 2 and stats["still_share"] == 0.5
    with pytest.raises(ValueError):
        train_dan(det, [], stills=[], **kw)


def test_still_association_scores_each_dan(coco):
    """A DAN that always says "leave" is right exactly on the objects without a partner."""
    from models.dan import DAN
    from models.perception_train import still_association

    path, _ = coco
    data = load_labelled(f"coco:{path}")
    det = Detector().eval()
    flat = DAN(det.backbone.channels).eval()
    with torch.no_grad():
        torch.nn.init.zeros_(flat.estimator[-1].weight)  # affinity logit = the bias ...
        torch.nn.init.zeros_(flat.estimator[-1].bias)  # ... = 0 for every pair
        flat.extra.fill_(5.0)  # and "leave" always wins
    (r,) = still_association(det, [flat], data, 4, (160, 120), model_mpp=GSD, seed=0)
    assert r["objects"] > r["with_partner"] > 0
    assert r["accuracy_with_partner"] == 0
    assert r["accuracy"] == round(1 - r["with_partner"] / r["objects"], 4)


def run_cli(argv, capsys):
    code = cli.main(argv)
    return code, capsys.readouterr().err.strip()


def test_cli_trains_from_stills_with_provenance(coco, tmp_path, capsys):
    path, _ = coco
    out = tmp_path / "dan.pt"
    argv = ["train", "dan", "--data", f"coco:{path}", "--steps", "2", "--pairs", "2"]
    argv += ["--still-pairs", "2", "--eval-seeds", "none", "--threads", "1", "--out", str(out)]
    code, err = run_cli(argv, capsys)
    assert code == 0, err
    assert out.is_file()
    meta = json.loads(out.with_suffix(".json").read_text())
    (labelled,) = meta["data"]["labelled"]
    assert labelled["format"] == "coco" and labelled["healthy"] + labelled["damaged"] == 12
    assert [p["source"] for p in labelled["provenance"]] == [
        f"test fixture {n}" for n in labelled["images"]
    ]
    assert meta["data"]["seeds"] == [] and meta["data"]["stills"]["pairs_per_still"] == 2
    assert meta["data"]["stills"]["model_mpp"] == pytest.approx(0.1751)
    assert meta["budget"]["still_pairs"] == 4 and meta["budget"]["sequences"] == 0
    assert len(meta["detector_backbone"]) == 16 and "evaluation" not in meta


@pytest.mark.parametrize(
    "extra, says",
    [
        (["--data", "coco:nowhere/labels.json"], "no such file"),
        (["--data", "jpeg:x.json"], "expected FORMAT:PATH"),
        (["--data", "COCO", "--still-pairs", "0"], "--still-pairs"),
        (["--seeds", "0", "--style", "fancy"], "--style"),
    ],
)
def test_cli_bad_input_is_one_line(extra, says, coco, tmp_path, capsys):
    path, _ = coco
    extra = [f"coco:{path}" if e == "COCO" else e for e in extra]
    argv = ["train", "dan", *extra, "--eval-seeds", "none", "--out", str(tmp_path / "d.pt")]
    code, err = run_cli(argv, capsys)
    assert code == 2 and len(err.splitlines()) == 1 and says in err, err
    assert not (tmp_path / "d.pt").exists()
