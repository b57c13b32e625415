"""Scoring the detector on labelled images: IoU 0.5 and centre-in-polygon, classes, threshold.

Frames are anything with ``image``, ``gt`` (:class:`~models.labels.GtBox`), and
optionally ``polygons`` (per gt box, its outline parts) and ``mpp`` (metres per pixel:
tiled detection at the model's scale, models/tiling.py; None: the whole frame squashed to
the model's input, the generated frames' path): generated sequences, VIA projects,
:class:`models.labelled.LabelledSet`.

Matching, greedy in order of detection score, each building matched at most once:

* ``iou50``: a detection matches the unmatched building of highest IoU >= 0.5;
* ``centre_in_polygon``: a detection matches an unmatched building whose outline
  contains the detection's centre (the one of highest IoU when several do).

Ground truth less than half visible (a generated frame's edge-cut buildings; a labelled
set's ignore regions: xBD ``un-classified``, COCO ``iscrowd``) is not scored, and a
detection on it that matches nothing else is left out rather than counted false.

Figures per rule: ``precision``, ``recall`` (buildings found, any class),
``class_accuracy`` (healthy/damaged right, over matched pairs), ``damaged_recall``
(damaged buildings matched by a detection classed damaged), ``damaged_precision``
(detections classed damaged, not left out, that matched a damaged building), counts.

:func:`select_threshold` sweeps the score threshold on validation frames (one network
pass per frame) for the best F1 under one rule; the CLI stores it in the model's metadata.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import torch

from models.detector import CLASSES, MAX_DETECTIONS, Detections
from models.tiling import DEFAULT_OVERLAP, DEFAULT_TILE, RawDetections, detect_raw, finish

MIN_VISIBILITY = 0.5
RULES = ("iou50", "centre_in_polygon")
THRESHOLDS = tuple(float(t) for t in np.arange(0.05, 0.951, 0.05).round(2))


def iter_frames(data: Any) -> Iterable:
    """The frames of a data set, a sequence or a list of them (frames without an image,
    dropped by the camera, are left out)."""
    frames = getattr(data, "frames", None)
    if frames is not None:
        seqs = [data]
    else:
        seqs = data
    for seq in seqs:
        fr = getattr(seq, "frames", seq)
        for f in fr() if callable(fr) else fr:
            if f.image is not None:
                yield f


def points_in_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Bool (N,): points (N, 2) inside the polygon (K, 2) (even-odd rule)."""
    x, y = points[:, 0][:, None], points[:, 1][:, None]
    x0, y0 = poly[:, 0][None], poly[:, 1][None]
    x1, y1 = np.roll(poly[:, 0], -1)[None], np.roll(poly[:, 1], -1)[None]
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return ((crosses & (x < xi)).sum(1) % 2).astype(bool)


def _rect(b: np.ndarray) -> list[np.ndarray]:
    x, y, w, h = (float(v) for v in b)
    return [np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]])]


class FrameTruth:
    """A frame's ground truth for scoring: scored boxes/classes/outlines, ignored ones."""

    def __init__(self, frame) -> None:
        polys = list(getattr(frame, "polygons", None) or [])
        scored, ignored = [], []
        for k, g in enumerate(frame.gt):
            if g.w <= 1 or g.h <= 1:
                continue
            box = np.array([g.x, g.y, g.w, g.h], np.float32)
            outline = polys[k] if k < len(polys) and polys[k] else _rect(box)
            (scored if g.visibility >= MIN_VISIBILITY else ignored).append((box, g.cls, outline))
        self.boxes = np.array([s[0] for s in scored], np.float32).reshape(-1, 4)
        self.classes = np.array([CLASSES.index(s[1]) for s in scored], np.int64)
        self.outlines = [s[2] for s in scored]
        self.ignored = np.array([s[0] for s in ignored], np.float32).reshape(-1, 4)
        self.ignored_outlines = [s[2] for s in ignored]


def _inside(points: np.ndarray, outlines: list[list[np.ndarray]]) -> np.ndarray:
    """(N, M) bool: point n inside outline m (any of its parts)."""
    out = np.zeros((len(points), len(outlines)), bool)
    if len(points):
        for m, parts in enumerate(outlines):
            for p in parts:
                out[:, m] |= points_in_polygon(points, p)
    return out


def match(
    det: Detections, truth: FrameTruth, rule: str
) -> tuple[list[tuple[int, int]], list[int], list[int]]:
    """(pairs (detection, building), unmatched detections, left-out detections)."""
    from models.sort import iou

    n = len(det)
    ov = iou(det.boxes, truth.boxes) if n and len(truth.boxes) else np.zeros((n, len(truth.boxes)))
    if rule == "iou50":
        ok = ov >= 0.5
        ign = iou(det.boxes, truth.ignored) if n and len(truth.ignored) else np.zeros((n, 0))
        on_ignored = (ign.max(1) if ign.shape[1] else np.zeros(n)) >= 0.3
        on_ignored &= (ign.max(1) if ign.shape[1] else 0) > (ov.max(1) if ov.shape[1] else 0)
    elif rule == "centre_in_polygon":
        ok = _inside(det.centres, truth.outlines)
        on_ignored = (
            _inside(det.centres, truth.ignored_outlines).any(1)
            if truth.ignored_outlines
            else np.zeros(n, bool)
        )
    else:
        raise ValueError(f"unknown rule {rule!r}")
    used: set[int] = set()
    pairs, fps, left = [], [], []
    for i in np.argsort(-det.scores, kind="stable"):
        cand = [k for k in np.flatnonzero(ok[i]) if k not in used]
        if not cand:
            (left if on_ignored[i] else fps).append(int(i))
            continue
        j = int(max(cand, key=lambda k: ov[i, k]))
        used.add(j)
        pairs.append((int(i), j))
    return pairs, fps, left


class Score:
    """Running counts of one matching rule."""

    def __init__(self) -> None:
        self.tp = self.fp = self.fn = self.correct = 0
        self.gt_damaged = self.damaged_found = self.det_damaged = self.det_damaged_true = 0

    def add(self, det: Detections, truth: FrameTruth, rule: str) -> None:
        pairs, fps, left = match(det, truth, rule)
        dmg = CLASSES.index("damaged")
        self.tp += len(pairs)
        self.fp += len(fps)
        self.fn += len(truth.boxes) - len(pairs)
        self.correct += sum(int(det.classes[i] == truth.classes[j]) for i, j in pairs)
        self.gt_damaged += int((truth.classes == dmg).sum())
        self.damaged_found += sum(
            int(det.classes[i] == dmg and truth.classes[j] == dmg) for i, j in pairs
        )
        self.det_damaged += sum(int(det.classes[i] == dmg) for i, _ in pairs) + sum(
            int(det.classes[i] == dmg) for i in fps
        )
        self.det_damaged_true += sum(
            int(det.classes[i] == dmg and truth.classes[j] == dmg) for i, j in pairs
        )

    def result(self) -> dict[str, float | int]:
        p = self.tp / max(self.tp + self.fp, 1)
        r = self.tp / max(self.tp + self.fn, 1)
        return {
            "precision": round(p, 4),
            "recall": round(r, 4),
            "f1": round(2 * p * r / max(p + r, 1e-9), 4),
            "class_accuracy": round(self.correct / max(self.tp, 1), 4),
            "damaged_recall": round(self.damaged_found / max(self.gt_damaged, 1), 4),
            "damaged_precision": round(self.det_damaged_true / max(self.det_damaged, 1), 4),
            "tp": self.tp,
            "fp": self.fp,
            "fn": self.fn,
            "damaged": self.gt_damaged,
            "damaged_found": self.damaged_found,
            "detected_damaged": self.det_damaged,
        }


def _raw_and_truth(
    model, meta: dict, data: Any, tile, overlap, keep_images: int
) -> tuple[
    list[tuple[RawDetections, FrameTruth]], list[tuple[np.ndarray, FrameTruth, RawDetections]]
]:
    rows, shown = [], []
    model.eval()
    with torch.inference_mode():
        for f in iter_frames(data):
            raw = detect_raw(model, f.image, getattr(f, "mpp", None), meta, tile, overlap)
            truth = FrameTruth(f)
            rows.append((raw, truth))
            if len(shown) < keep_images:
                shown.append((f.image, truth, raw))
    return rows, shown


def score(
    rows: list[tuple[RawDetections, FrameTruth]],
    threshold: float,
    max_detections: int = MAX_DETECTIONS,
) -> dict[str, Any]:
    """Both rules' figures at ``threshold`` over precomputed raw detections."""
    scores = {r: Score() for r in RULES}
    n_det = 0
    for raw, truth in rows:
        det = finish(raw, threshold, max_detections)
        n_det += len(det)
        for r in RULES:
            scores[r].add(det, truth, r)
    return {
        "threshold": threshold,
        "images": len(rows),
        "buildings": int(sum(len(t.boxes) for _, t in rows)),
        "detections": n_det,
        **{r: s.result() for r, s in scores.items()},
    }


def evaluate(
    model,
    meta: dict,
    data: Any,
    threshold: float | None = None,
    max_detections: int = MAX_DETECTIONS,
    tile: tuple[int, int] = DEFAULT_TILE,
    overlap: int = DEFAULT_OVERLAP,
    overlays: int = 0,
) -> tuple[dict[str, Any], list[np.ndarray]]:
    """(figures at ``threshold`` (default the model's stored one), overlay images of the
    first ``overlays`` frames)."""
    threshold = float(meta.get("threshold", 0.3) if threshold is None else threshold)
    rows, shown = _raw_and_truth(model, meta, data, tile, overlap, overlays)
    result = score(rows, threshold, max_detections)
    images = [
        draw_overlay(img, truth, finish(raw, threshold, max_detections))
        for img, truth, raw in shown
    ]
    return result, images


def select_threshold(
    model,
    meta: dict,
    data: Any,
    rule: str = "iou50",
    thresholds: Iterable[float] = THRESHOLDS,
    max_detections: int = MAX_DETECTIONS,
    tile: tuple[int, int] = DEFAULT_TILE,
    overlap: int = DEFAULT_OVERLAP,
) -> tuple[float, dict[str, Any]]:
    """The threshold of best F1 under ``rule`` on ``data`` (the lowest of equal ones), and
    the sweep (F1 per threshold, the figures at the one chosen)."""
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}")
    rows, _ = _raw_and_truth(model, meta, data, tile, overlap, 0)
    if not rows:
        raise ValueError("no validation frames with images")
    return sweep_threshold(rows, rule, thresholds, max_detections)


def sweep_threshold(
    rows: list[tuple[RawDetections, FrameTruth]],
    rule: str = "iou50",
    thresholds: Iterable[float] = THRESHOLDS,
    max_detections: int = MAX_DETECTIONS,
) -> tuple[float, dict[str, Any]]:
    """:func:`select_threshold` on precomputed (raw detections, truth) rows."""
    sweep = {float(t): score(rows, float(t), max_detections) for t in thresholds}
    best = max(sweep, key=lambda t: sweep[t][rule]["f1"])
    return best, {
        "rule": f"best F1 ({rule})",
        "f1": {str(t): s[rule]["f1"] for t, s in sweep.items()},
        "at_threshold": sweep[best],
        "frames": len(rows),
    }


# ---------------------------------------------------------------- overlay

TRUTH_COLOURS = {0: (0, 200, 0), 1: (0, 0, 230)}  # BGR: healthy green, damaged red
DET_COLOURS = {0: (255, 200, 0), 1: (255, 0, 255)}  # healthy cyan, damaged magenta
MAX_OVERLAY_SIDE = 4096


def draw_overlay(image: np.ndarray, truth: FrameTruth, det: Detections) -> np.ndarray:
    """The image with labelled outlines (thin: healthy green, damaged red, ignored grey) and
    detections (boxes: healthy cyan, damaged magenta) drawn over it, at most
    ``MAX_OVERLAY_SIDE`` pixels on its longer side."""
    import cv2

    out = image.copy()
    s = min(1.0, MAX_OVERLAY_SIDE / max(image.shape[:2]))
    if s < 1:
        out = cv2.resize(out, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    t = max(1, int(round(max(out.shape[:2]) / 800)))

    def poly(parts, colour, width):
        for p in parts:
            cv2.polylines(out, [np.round(np.asarray(p) * s).astype(np.int32)], True, colour, width)

    for parts in truth.ignored_outlines:
        poly(parts, (150, 150, 150), t)
    for parts, c in zip(truth.outlines, truth.classes, strict=True):
        poly(parts, TRUTH_COLOURS[int(c)], t)
    for (x, y, w, h), c in zip(det.boxes, det.classes, strict=True):
        cv2.rectangle(
            out,
            (int(round(x * s)), int(round(y * s))),
            (int(round((x + w) * s)), int(round((y + h) * s))),
            DET_COLOURS[int(c)],
            t + 1,
        )
    return out
