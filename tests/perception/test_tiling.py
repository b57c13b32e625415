"""Any image size at the model's scale (models/tiling.py): resampling round trips, tiles,
boxes clipped at tile edges and merged across seams, no fixed detection cap."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from models.detector import GENERATED_MPP, MAX_DETECTIONS, STRIDE, decode, model_mpp
from models.errors import ModelError
from models.tiling import (
    clip_boxes,
    detect,
    detect_raw,
    merge,
    resample,
    tile_grid,
    tile_origins,
)

torch.set_num_threads(1)
META = {"mpp": GENERATED_MPP, "input_size": [320, 240], "threshold": 0.5}


class BrightSquares(nn.Module):
    """A stand-in detector: a heatmap peak (healthy) at the centre of each bright square
    (cell brightness smoothed twice by a k x k mean, k about the square's side in cells), one
    fixed box size in cells."""

    def __init__(self, size_cells: tuple[float, float], k: int = 15) -> None:
        super().__init__()
        self.k = k
        self.log_size = torch.log(torch.tensor(size_cells, dtype=torch.float32))

    def forward(self, x):
        b = F.avg_pool2d(x.mean(1, keepdim=True), STRIDE, STRIDE)
        for _ in range(2):
            b = F.avg_pool2d(b, self.k, 1, self.k // 2, count_include_pad=False)
        heat = torch.cat([30 * (b - 0.2), torch.full_like(b, -10.0)], 1)
        n, _, h, w = b.shape
        return {
            "heatmap": heat,
            "size": self.log_size.view(1, 2, 1, 1).expand(n, 2, h, w),
            "offset": torch.full((n, 2, h, w), 0.5),
            "features": [],
        }


def square_image(size=(2000, 1500), boxes=((1000, 600, 40, 30),)) -> np.ndarray:
    img = np.full((size[1], size[0], 3), 90, np.uint8)
    for x, y, w, h in boxes:
        img[y : y + h, x : x + w] = 255
    return img


def test_model_scale_is_metadata():
    assert GENERATED_MPP == pytest.approx(2 * 40 * math.tan(math.radians(35)) / 640 * 2, abs=1e-4)
    assert model_mpp({}) == GENERATED_MPP and model_mpp({"mpp": 0.3}) == 0.3


def test_resample_round_trip_of_a_box_in_a_large_image():
    """A box in a 2000 x 1500 image at 0.3 m/px lands at the same ground place at the model's scale."""
    img = square_image()
    small, sx, sy = resample(img, 0.3 / GENERATED_MPP)
    assert small.shape[:2] == (round(1500 * 0.3 / GENERATED_MPP), round(2000 * 0.3 / GENERATED_MPP))
    ys, xs = np.nonzero(small[:, :, 0] > 170)
    # the square at the model's scale, to within a resampled pixel
    np.testing.assert_allclose(
        [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1],
        [1000 * sx, 600 * sy, 1040 * sx, 630 * sy],
        atol=1.5,
    )
    # metres are kept: 40 px * 0.3 m = 12 m = that many model pixels * the model's mpp
    assert (xs.max() + 1 - xs.min()) * GENERATED_MPP == pytest.approx(
        40 * 0.3, abs=2 * GENERATED_MPP
    )


def test_tiles_cover_the_image_with_overlap():
    assert tile_origins(400, 512, 128) == [0]
    o = tile_origins(3427, 512, 128)
    assert o[0] == 0 and o[-1] == 3427 - 512
    assert all(b - a <= 512 - 128 for a, b in zip(o, o[1:], strict=False))
    grid = tile_grid(3427, 2570, (512, 512), 128)
    cover = np.zeros((2570, 3427), bool)
    for x0, y0, w, h in grid:
        cover[y0 : y0 + h, x0 : x0 + w] = True
    assert cover.all()
    np.testing.assert_allclose(
        clip_boxes(np.array([[-5.0, 10, 20, 600]]), 0, 0, 512, 512), [[0, 10, 15, 502]]
    )


def test_detect_finds_the_box_in_image_pixels():
    s = 0.3 / GENERATED_MPP
    model = BrightSquares((40 * s / STRIDE, 30 * s / STRIDE))
    det = detect(model, square_image(), 0.3, META)
    assert len(det) == 1
    np.testing.assert_allclose(det.boxes[0], [1000, 600, 40, 30], atol=3)
    np.testing.assert_allclose(det.centres[0], [1020, 615], atol=3)


def test_an_image_smaller_than_a_tile_is_padded():
    model = BrightSquares((40 / STRIDE, 30 / STRIDE), k=7)
    det = detect(model, square_image((200, 150), ((80, 50, 40, 30),)), GENERATED_MPP, META)
    assert len(det) == 1
    np.testing.assert_allclose(det.boxes[0], [80, 50, 40, 30], atol=3)


def test_a_building_on_a_tile_seam_is_one_whole_box():
    """Cut by tile 0's right edge, whole in tile 1: the merge keeps the whole box."""
    s = 0.3 / GENERATED_MPP
    model = BrightSquares((40 * s / STRIDE, 30 * s / STRIDE))
    x0 = round(500 / s) - 20  # centre at ~500 model px; tile 0 ends at 512, tile 1 starts at 258
    img = square_image((600, 300), boxes=((x0, 100, 40, 30),))
    raw = detect_raw(model, img, 0.3, META)
    strong = raw.scores > 0.5
    assert strong.sum() >= 2 and raw.cut[strong].any() and (~raw.cut[strong]).any()
    det = detect(model, img, 0.3, META)
    assert len(det) == 1
    np.testing.assert_allclose(det.boxes[0], [x0, 100, 40, 30], atol=3)


def test_merge_prefers_whole_boxes_then_scores():
    boxes = np.array([[0, 0, 10, 10], [2, 0, 20, 10], [100, 100, 10, 10]], np.float32)
    scores = np.array([0.9, 0.6, 0.5], np.float32)
    cut = np.array([True, False, False])
    assert sorted(merge(boxes, scores, cut).tolist()) == [
        1,
        2,
    ]  # the cut box goes, though it scored best
    assert sorted(merge(boxes, scores, np.zeros(3, bool)).tolist()) == [0, 2]


def test_no_fixed_detection_cap():
    hh, ww = 120, 160
    out = {
        "heatmap": torch.full((1, 2, hh, ww), -10.0),
        "size": torch.zeros(1, 2, hh, ww),
        "offset": torch.zeros(1, 2, hh, ww),
    }
    out["heatmap"][0, 0, 1::3, 1::3] = 3.0  # 40 x 53 = 2120 isolated peaks
    size = (ww * STRIDE, hh * STRIDE)
    assert MAX_DETECTIONS >= 1000
    assert len(decode(out, [size], size, 0.5, nms_overlap=None)[0]) == MAX_DETECTIONS
    assert len(decode(out, [size], size, 0.5, max_objects=5000, nms_overlap=None)[0]) == 2120
    boxes = [(x, y, 12, 12) for x in range(8, 1990, 40) for y in range(8, 1490, 40)]  # 1900 roofs
    model = BrightSquares((12 / STRIDE, 12 / STRIDE), k=3)
    img = np.full((1500, 2000, 3), 90, np.uint8)
    for x, y, w, h in boxes:
        img[y : y + h, x : x + w] = 255
    meta = {**META, "threshold": 0.05}
    assert len(detect(model, img, GENERATED_MPP, meta, max_detections=5000)) == len(boxes)
    assert len(detect(model, img, GENERATED_MPP, meta, max_detections=100)) == 100


def test_bad_scale_and_tiles_are_model_errors():
    model = BrightSquares((4.0, 4.0))
    with pytest.raises(ModelError, match="metres per pixel"):
        detect(model, square_image((64, 64), ()), 0.0, META)
    with pytest.raises(ModelError, match="tile"):
        detect(model, square_image((64, 64), ()), 0.2, META, tile=(64, 64), overlap=64)
