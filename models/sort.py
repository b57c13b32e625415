"""SORT baseline (Bewley et al. 2016): constant-velocity Kalman filter on
(cx, cy, area, aspect), IoU cost, Hungarian assignment.

Same detections, same track bookkeeping (birth, confirmation, death, class vote) as the
DAN tracker (models/tracker.py), so the two differ only in how they associate.
"""

from __future__ import annotations

import numpy as np

from models.detector import Detections
from models.tracker import Track, TrackerBase, assign


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of boxes a (N, 4) and b (M, 4), both (x, y, w, h)."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    x1 = np.maximum(a[:, None, 0], b[None, :, 0])
    y1 = np.maximum(a[:, None, 1], b[None, :, 1])
    x2 = np.minimum(a[:, None, 0] + a[:, None, 2], b[None, :, 0] + b[None, :, 2])
    y2 = np.minimum(a[:, None, 1] + a[:, None, 3], b[None, :, 1] + b[None, :, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    union = a[:, None, 2] * a[:, None, 3] + b[None, :, 2] * b[None, :, 3] - inter
    return inter / np.maximum(union, 1e-9)


class KalmanBox:
    """Kalman filter on state (cx, cy, s, r, vcx, vcy, vs); s = area, r = aspect (w/h)."""

    def __init__(self, box: np.ndarray) -> None:
        self.F = np.eye(7)
        self.F[0, 4] = self.F[1, 5] = self.F[2, 6] = 1.0
        self.H = np.eye(4, 7)
        self.R = np.diag([1.0, 1.0, 10.0, 10.0])
        self.Q = np.diag([1.0, 1.0, 1.0, 1e-2, 1e-2, 1e-2, 1e-4])
        self.P = np.diag([10.0, 10.0, 10.0, 10.0, 1e4, 1e4, 1e4])
        self.x = np.zeros(7)
        self.x[:4] = self._z(box)

    @staticmethod
    def _z(box: np.ndarray) -> np.ndarray:
        x, y, w, h = box
        return np.array([x + w / 2, y + h / 2, w * h, w / max(h, 1e-6)])

    def box(self) -> np.ndarray:
        cx, cy, s, r = self.x[:4]
        w = np.sqrt(max(s * r, 1e-6))
        h = max(s, 1e-6) / w
        return np.array([cx - w / 2, cy - h / 2, w, h], np.float32)

    def predict(self) -> np.ndarray:
        if self.x[2] + self.x[6] <= 0:
            self.x[6] = 0.0
        self.x = self.F @ self.x
        self.P = self.F @ self.P @ self.F.T + self.Q
        return self.box()

    def correct(self, box: np.ndarray) -> None:
        y = self._z(box) - self.H @ self.x
        S = self.H @ self.P @ self.H.T + self.R
        K = self.P @ self.H.T @ np.linalg.inv(S)
        self.x = self.x + K @ y
        self.P = (np.eye(7) - K @ self.H) @ self.P


class SortTracker(TrackerBase):
    """SORT: ``update(dets)`` returns the reported tracks (as :class:`Track`)."""

    def __init__(
        self,
        iou_threshold: float = 0.3,
        min_hits: int = 2,
        max_misses: int = 5,
        birth_score: float = 0.0,
    ) -> None:
        super().__init__(min_hits, max_misses, birth_score)
        self.iou_threshold = iou_threshold
        self._kf: dict[int, KalmanBox] = {}

    def update(self, dets: Detections, feats: object = None) -> list[Track]:
        """One frame. ``feats`` is accepted (and ignored) so both trackers share a call."""
        predicted = np.array([self._kf[t.id].predict() for t in self.tracks]).reshape(-1, 4)
        matches, un_tracks, un_dets = assign(iou(predicted, dets.boxes), self.iou_threshold)
        for i, j in matches:
            tr = self.tracks[i]
            self._kf[tr.id].correct(dets.boxes[j])
            tr.hit(dets.boxes[j], dets.scores[j], dets.class_probs[j], self.min_hits)
        for j in un_dets:
            tr = self._birth(dets, j)
            if tr is not None:
                self._kf[tr.id] = KalmanBox(dets.boxes[j])
        self._age(un_tracks)
        alive = {t.id for t in self.tracks}
        self._kf = {k: v for k, v in self._kf.items() if k in alive}
        return self.reported()
