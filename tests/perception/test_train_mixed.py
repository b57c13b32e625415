"""Detector training on mixed data: area-weighted frame sampling, jitter augmentation."""

from __future__ import annotations

import random

import numpy as np
import pytest

from models.labelled import LabelledFrame
from models.labels import GtBox
from models.perception_train import _pick, train_detector


def test_pick_is_proportional_to_the_steps():
    rng = random.Random(0)
    draws = [_pick(rng, [100, 400]) for _ in range(4000)]
    assert set(draws) == {0, 1}
    assert np.mean(draws) == pytest.approx(0.75, abs=0.03)


def frame(i: int, size: int, mpp: float) -> LabelledFrame:
    img = np.full((size, size, 3), 90, np.uint8)
    img[20:40, 20:44] = 200
    gt = [GtBox(1, "damaged" if i % 2 else "healthy", 20, 20, 24, 20)]
    return LabelledFrame(i, img, gt, [], mpp, f"f{i}")


def test_mixed_sizes_sample_by_area_and_jitter_is_recorded():
    frames = [frame(0, 96, 0.1751), frame(1, 160, 0.1751)]
    _, stats = train_detector(
        [frames], steps=2, batch=2, crop=(64, 64), progress=False, jitter=0.2, damaged_p=0.0
    )
    assert stats["sampling"] == "frame area" and stats["jitter"] == 0.2
    same = [frame(0, 96, 0.1751), frame(1, 96, 0.1751)]
    _, stats = train_detector([same], steps=1, batch=2, crop=(64, 64), progress=False)
    assert stats["sampling"] == "uniform over frames" and stats["jitter"] == 0.0
