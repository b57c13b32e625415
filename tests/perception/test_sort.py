"""SORT baseline: IoU, the Kalman box filter, association by predicted overlap."""

import numpy as np
import pytest

from models.detector import Detections
from models.sort import KalmanBox, SortTracker, iou


def dets(boxes) -> Detections:
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    n = len(boxes)
    probs = np.tile(np.array([[0.9, 0.1]], np.float32), (n, 1))
    return Detections(boxes, np.full(n, 0.9, np.float32), np.zeros(n, np.int64), probs)


def test_iou_values():
    a = np.array([[0, 0, 10, 10]])
    b = np.array([[0, 0, 10, 10], [5, 0, 10, 10], [20, 20, 5, 5]])
    np.testing.assert_allclose(iou(a, b), [[1.0, 50 / 150, 0.0]])
    assert iou(np.zeros((0, 4)), b).shape == (0, 3)


def test_kalman_learns_constant_velocity():
    kf = KalmanBox(np.array([0, 0, 20, 10], float))
    for t in range(1, 15):
        kf.predict()
        kf.correct(np.array([6.0 * t, 2.0 * t, 20, 10]))
    pred = kf.predict()
    assert pred[0] == pytest.approx(6.0 * 15, abs=1.0)
    assert pred[1] == pytest.approx(2.0 * 15, abs=1.0)
    assert pred[2] == pytest.approx(20, abs=0.5) and pred[3] == pytest.approx(10, abs=0.5)


def test_keeps_ids_on_smooth_motion():
    tr = SortTracker(min_hits=2, max_misses=2)
    ids = []
    for t in range(12):
        out = tr.update(dets([[10 + 8 * t, 10, 30, 30], [200 - 8 * t, 100, 30, 30]]))
        ids.append(sorted(tr_.id for tr_ in out))
    assert ids[0] == [] and all(i == [1, 2] for i in ids[1:])


def test_loses_ids_when_objects_jump():
    """What a low frame rate or a fast turn does to IoU association."""
    tr = SortTracker(min_hits=1, max_misses=1)
    tr.update(dets([[0, 0, 30, 30]]))
    tr.update(dets([[5, 0, 30, 30]]))
    out = tr.update(dets([[120, 0, 30, 30]]))
    assert [t.id for t in out] == [2]
