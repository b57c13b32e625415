"""Detector: target encoding, peak decoding, loss, a short training run, weights round trip."""

import copy
import math
from types import SimpleNamespace as NS

import numpy as np
import pytest
import torch

from models.detector import (
    CLASSES,
    STRIDE,
    Detector,
    box_nms,
    decode,
    detection_loss,
    load_detector,
    make_targets,
    preprocess,
    save,
)
from models.perception_train import crop_gt, evaluate_detector, train_detector

torch.set_num_threads(1)
SIZE = (160, 120)


def toy_frames(seed: int, n: int = 4) -> list:
    """Flat-coloured rectangles on dark noise; class 1 ("damaged") ones are hatched."""
    rng = np.random.default_rng(seed)
    objs = [
        (
            rng.uniform(20, 200),
            rng.uniform(20, 140),
            rng.uniform(30, 60),
            rng.uniform(30, 60),
            int(rng.integers(2)),
            rng.integers(80, 255, 3),
        )
        for _ in range(4)
    ]
    frames = []
    for t in range(n):
        img = rng.integers(0, 40, (240, 320, 3)).astype(np.uint8)
        gt = []
        for k, (x, y, w, h, c, col) in enumerate(objs):
            x = x + 3 * t
            img[int(y) : int(y + h), int(x) : int(x + w)] = col
            if c:
                img[int(y) : int(y + h) : 3, int(x) : int(x + w) : 3] = 0
            gt.append(NS(id=k + 1, cls=CLASSES[c], x=x, y=y, w=w, h=h, visibility=1.0))
        frames.append(NS(image=img, gt=gt))
    return frames


def test_preprocess_resizes_and_normalises():
    img = np.full((480, 640, 3), 255, np.uint8)
    x = preprocess([img, img], (320, 240))
    assert x.shape == (2, 3, 240, 320)
    assert torch.allclose(x, torch.full_like(x, 0.5))


def test_targets_put_a_unit_peak_at_the_box_centre():
    tg = make_targets(np.array([[40.0, 20.0, 32.0, 16.0]]), np.array([1]), SIZE, SIZE)
    cy, cx = (20 + 8) / STRIDE, (40 + 16) / STRIDE
    assert tg["heatmap"][1, int(cy), int(cx)] == 1.0
    assert tg["heatmap"][0].max() == 0.0
    assert tg["mask"].sum() == 1.0
    np.testing.assert_allclose(
        np.exp(tg["size"][:, int(cy), int(cx)]), [32 / STRIDE, 16 / STRIDE], rtol=1e-5
    )


def test_decode_recovers_a_planted_box_in_frame_pixels():
    hh, ww = SIZE[1] // STRIDE, SIZE[0] // STRIDE
    out = {
        "heatmap": torch.full((1, 2, hh, ww), -10.0),
        "size": torch.zeros(1, 2, hh, ww),
        "offset": torch.zeros(1, 2, hh, ww),
    }
    out["heatmap"][0, 1, 10, 20] = 3.0  # damaged peak at cell (row 10, col 20)
    out["size"][0, :, 10, 20] = torch.log(torch.tensor([8.0, 4.0]))
    out["offset"][0, :, 10, 20] = torch.tensor([0.5, 0.25])
    det = decode(out, [(SIZE[0] * 2, SIZE[1] * 2)], SIZE, threshold=0.3)[0]
    assert len(det) == 1 and det.classes[0] == 1
    # centre (20.5, 10.25) cells * stride 4 * frame scale 2; size (8, 4) cells * 4 * 2
    np.testing.assert_allclose(det.centres[0], [164.0, 82.0], atol=1e-4)
    np.testing.assert_allclose(det.boxes[0], [164 - 32, 82 - 16, 64, 32], atol=1e-3)
    assert det.scores[0] == pytest.approx(torch.sigmoid(torch.tensor(3.0)).item(), rel=1e-5)


def test_decode_keeps_one_box_of_two_peaks_on_one_building():
    hh, ww = SIZE[1] // STRIDE, SIZE[0] // STRIDE
    out = {
        "heatmap": torch.full((1, 2, hh, ww), -10.0),
        "size": torch.zeros(1, 2, hh, ww),
        "offset": torch.zeros(1, 2, hh, ww),
    }
    out["size"][:] = math.log(12.0)  # 12 x 12 cells everywhere
    out["heatmap"][0, 0, 10, 10] = 3.0
    out["heatmap"][0, 0, 10, 13] = 2.0  # second peak 3 cells away: same building
    out["heatmap"][0, 1, 10, 30] = 1.0  # a building of its own
    both = decode(out, [SIZE], SIZE, threshold=0.3, nms_overlap=None)[0]
    assert len(both) == 3
    det = decode(out, [SIZE], SIZE, threshold=0.3)[0]
    assert len(det) == 2
    np.testing.assert_allclose(det.centres[:, 0], [40.0, 120.0])  # the best peak stays
    assert det.classes.tolist() == [0, 1] and det.class_probs.shape == (2, 2)


def test_box_nms_drops_a_box_mostly_inside_a_better_one():
    boxes = np.array(
        [[0, 0, 100, 100], [10, 10, 30, 30], [90, 0, 50, 50], [200, 0, 10, 10]], np.float32
    )
    scores = np.array([0.9, 0.5, 0.8, 0.4], np.float32)
    # box 1 lies inside box 0; box 2 overlaps box 0 on 10/50 of its width only
    assert box_nms(boxes, scores, 0.5).tolist() == [0, 2, 3]
    assert box_nms(boxes, scores, 1.0).tolist() == [0, 2, 1, 3]


def test_crop_ground_truth_is_clipped_like_the_frame_edge():
    boxes = np.array(
        [[10, 10, 20, 20], [90, 10, 20, 20], [-18, 50, 20, 20], [150, 0, 5, 5]], np.float32
    )
    vis = np.array([1.0, 1.0, 1.0, 1.0], np.float32)
    kept, keep, ignore = crop_gt(boxes, vis, 100, 80, min_visibility=0.25)
    assert keep.tolist() == [True, True, False, False]
    np.testing.assert_allclose(kept, [[10, 10, 20, 20], [90, 10, 10, 20]])  # half of it left
    np.testing.assert_allclose(ignore, [[0, 50, 2, 20]])  # 10% left: ignored; outside: gone
    # a box already half cut by the camera: visibility multiplies
    _, keep, _ = crop_gt(boxes[1:2], np.array([0.4], np.float32), 100, 80, min_visibility=0.25)
    assert not keep[0]


def test_ignored_cells_are_no_negatives():
    tg = make_targets(
        np.zeros((0, 4)),
        np.zeros(0, np.int64),
        SIZE,
        SIZE,
        ignore=np.array([[40.0, 20.0, 16.0, 8.0]]),
    )
    assert tg["ignore"].sum() == 4 * 2 and tg["ignore"][5:7, 10:14].all()
    t = {k: torch.from_numpy(v)[None] for k, v in tg.items()}
    hot = torch.full((1, 2) + tg["mask"].shape, -10.0)
    hot[0, :, 5:7, 10:14] = 5.0  # confident peaks only inside the ignored box
    out = {
        "heatmap": hot,
        "size": torch.zeros(1, 2, *tg["mask"].shape),
        "offset": torch.zeros(1, 2, *tg["mask"].shape),
    }
    assert detection_loss(out, t)[1]["focal"] < 1e-3
    t.pop("ignore")
    assert detection_loss(out, t)[1]["focal"] > 1.0


def test_loss_is_lower_for_the_right_answer():
    tg = make_targets(np.array([[40.0, 20.0, 32.0, 16.0]]), np.array([0]), SIZE, SIZE)
    t = {k: torch.from_numpy(v)[None] for k, v in tg.items()}
    good = {
        "heatmap": torch.logit(torch.from_numpy(tg["heatmap"]).clamp(1e-3, 1 - 1e-3))[None],
        "size": t["size"],
        "offset": t["offset"],
    }
    bad = {k: torch.zeros_like(v) for k, v in good.items()}
    assert detection_loss(good, t)[0] < detection_loss(bad, t)[0] / 10


def _loss(model: Detector, frames: list) -> float:
    targets = [
        make_targets(
            np.array([[g.x, g.y, g.w, g.h] for g in f.gt]),
            np.array([CLASSES.index(g.cls) for g in f.gt]),
            SIZE,
            (320, 240),
        )
        for f in frames
    ]
    t = {k: torch.from_numpy(np.stack([tg[k] for tg in targets])) for k in targets[0]}
    with torch.no_grad():
        return detection_loss(model.eval()(preprocess([f.image for f in frames], SIZE)), t)[
            0
        ].item()


def test_short_training_run_learns_and_round_trips(tmp_path):
    frames = toy_frames(0)
    torch.manual_seed(0)
    start = Detector()
    before = _loss(copy.deepcopy(start), frames)
    model, stats = train_detector(
        [frames], steps=25, batch=4, input_size=SIZE, lr=5e-3, model=start, progress=False
    )
    assert stats["frames"] == 4 and stats["steps"] == 25
    assert _loss(model, frames) < before
    path = tmp_path / "det.pt"
    save(
        model,
        path,
        {"arch": {"widths": list(model.widths), "neck": model.neck}, "input_size": list(SIZE)},
    )
    loaded, meta = load_detector(path)
    x = preprocess(frames[0].image, SIZE)
    with torch.inference_mode():
        assert torch.allclose(loaded(x)["heatmap"], model(x)["heatmap"])
    assert meta["input_size"] == list(SIZE)
    scores = evaluate_detector(loaded, [frames], SIZE, threshold=0.99)
    assert scores["tp"] + scores["fn"] == 16
