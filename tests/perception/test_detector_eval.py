"""Scoring on labelled images (models/detector_eval.py): centre-in-polygon and IoU 0.5 matching,
damaged recall/precision, ignore regions, the threshold sweep, the overlay."""

import numpy as np
import pytest

from models.detector import Detections
from models.detector_eval import (
    FrameTruth,
    Score,
    draw_overlay,
    match,
    points_in_polygon,
    sweep_threshold,
)
from models.labelled import LabelledFrame
from models.labels import GtBox
from models.tiling import RawDetections

L_SHAPE = np.array([[0, 0], [100, 0], [100, 20], [20, 20], [20, 100], [0, 100]], float)


def dets(boxes, scores, classes):
    boxes = np.array(boxes, np.float32).reshape(-1, 4)
    classes = np.array(classes, np.int64)
    probs = np.eye(2, dtype=np.float32)[classes] * np.array(scores, np.float32)[:, None]
    return Detections(
        boxes, np.array(scores, np.float32), classes, probs, boxes[:, :2] + boxes[:, 2:] / 2
    )


def frame(buildings, ignore=()):
    """buildings: [(polygon, cls)]; ignore: polygons of ignore regions (visibility 0)."""
    gt, polys = [], []
    for k, (poly, cls) in enumerate([*buildings, *((p, "ignore") for p in ignore)]):
        lo, hi = poly.min(0), poly.max(0)
        gt.append(
            GtBox(
                k + 1,
                "healthy" if cls == "ignore" else cls,
                *lo,
                *(hi - lo),
                0.0 if cls == "ignore" else 1.0,
            )
        )
        polys.append([poly])
    return LabelledFrame(0, np.zeros((400, 400, 3), np.uint8), gt, polys, 0.3)


def rect(x, y, w, h):
    return np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]], float)


def test_points_in_polygon():
    pts = np.array([[10, 10], [50, 10], [50, 50], [10, 90], [-1, 5]], float)
    assert points_in_polygon(pts, L_SHAPE).tolist() == [True, True, False, True, False]


def test_centre_in_polygon_counts_what_iou_does_not():
    truth = FrameTruth(frame([(L_SHAPE, "healthy")]))
    d = dets([[2, 30, 16, 40]], [0.9], [0])  # in the L's arm: centre inside, IoU small
    assert match(d, truth, "centre_in_polygon")[0] == [(0, 0)]
    assert match(d, truth, "iou50")[0] == [] and match(d, truth, "iou50")[1] == [0]


def test_damaged_recall_precision_and_ignore_regions():
    f = frame(
        [
            (rect(0, 0, 40, 40), "damaged"),
            (rect(100, 0, 40, 40), "damaged"),
            (rect(200, 0, 40, 40), "healthy"),
            (rect(300, 0, 40, 40), "healthy"),
        ],
        ignore=[rect(0, 200, 60, 60)],
    )
    truth = FrameTruth(f)
    assert len(truth.boxes) == 4 and len(truth.ignored) == 1
    d = dets(
        [[0, 0, 40, 40], [100, 0, 40, 40], [200, 0, 40, 40], [300, 300, 40, 40], [5, 205, 50, 50]],
        [0.9, 0.8, 0.7, 0.6, 0.5],
        [1, 0, 1, 1, 1],
    )
    for rule in ("iou50", "centre_in_polygon"):
        s = Score()
        s.add(d, truth, rule)
        r = s.result()
        assert (r["tp"], r["fp"], r["fn"]) == (3, 1, 1), rule  # the ignore-region box is left out
        assert r["precision"] == 0.75 and r["recall"] == 0.75
        assert r["class_accuracy"] == pytest.approx(1 / 3, abs=1e-4)
        assert r["damaged_recall"] == 0.5  # 1 of 2 damaged found as damaged
        assert r["damaged_precision"] == pytest.approx(1 / 3, abs=1e-4)  # of 3 called damaged


def test_threshold_sweep_picks_the_best_f1_on_validation():
    f = frame([(rect(0, 0, 40, 40), "healthy"), (rect(100, 0, 40, 40), "damaged")])
    boxes = np.array(
        [[0, 0, 40, 40], [100, 0, 40, 40], [250, 250, 40, 40], [300, 100, 40, 40]], np.float32
    )
    scores = np.array([0.8, 0.7, 0.3, 0.25], np.float32)  # two hits high, two false alarms low
    probs = np.array([[0.8, 0.1], [0.1, 0.7], [0.3, 0], [0.25, 0]], np.float32)
    raw = RawDetections(boxes, scores, probs, boxes[:, :2] + 20, np.zeros(4, bool), (400, 400))
    best, sweep = sweep_threshold([(raw, FrameTruth(f))], "iou50")
    assert 0.3 <= best < 0.7 and best == 0.3  # the lowest of the thresholds with F1 1
    assert sweep["at_threshold"]["iou50"]["f1"] == 1.0 and sweep["f1"]["0.2"] < 1.0
    assert sweep["at_threshold"]["centre_in_polygon"]["damaged_recall"] == 1.0


def test_overlay_draws_labels_and_detections():
    f = frame([(rect(10, 10, 40, 40), "damaged"), (rect(100, 10, 40, 40), "healthy")])
    img = draw_overlay(f.image, FrameTruth(f), dets([[200, 200, 50, 50]], [0.9], [1]))
    colours = {tuple(c) for c in img.reshape(-1, 3)}
    assert (0, 0, 230) in colours and (0, 200, 0) in colours and (255, 0, 255) in colours
