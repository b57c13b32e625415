"""Online Deep Affinity Network tracker (DAN paper section 5, simplified).

Each track keeps a memory of its appearance features in the last ``memory`` frames where
it was seen. For a new frame, the DAN compares every remembered feature with every
detection; for each memory slot the forward (row) and backward (column) softmax
probabilities, with the extra "leave"/"appear" column and row, are averaged, and the
slots' probabilities are accumulated (mean) into one track x detection affinity. A
loose motion gate zeroes pairs whose centres are more than ``max_shift`` box sizes apart
(appearance decides; the gate only rules out look-alikes across the frame). The
Hungarian algorithm (scipy) assigns detections to tracks; a pair below
``match_threshold`` is no match.

Track life cycle: an unmatched detection starts a tentative track; it is confirmed after
``min_hits`` hits, a tentative track dies at its first miss and a confirmed one after
more than ``max_misses`` consecutive misses. Tracks carry id, class (voted over the
track: summed class probabilities), box (last matched), confidence (mean detection score).

:class:`Track` and :func:`assign` are shared with the SORT baseline (models/sort.py).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from models.detector import CLASSES, Detections


@dataclass
class Track:
    """One track. ``box`` is (x, y, w, h) in frame pixels (top-left corner)."""

    id: int
    box: np.ndarray
    class_votes: np.ndarray
    score_sum: float
    hits: int = 1
    misses: int = 0
    confirmed: bool = False
    memory: deque = field(default_factory=deque)  # appearance features (DAN only)

    @property
    def cls(self) -> int:
        """Class index (into CLASSES) voted over the track."""
        return int(np.argmax(self.class_votes))

    @property
    def cls_name(self) -> str:
        return CLASSES[self.cls]

    @property
    def confidence(self) -> float:
        """Mean detection score times the share of the class vote that won."""
        share = float(self.class_votes.max() / max(self.class_votes.sum(), 1e-9))
        return self.score_sum / self.hits * share

    @property
    def centre(self) -> tuple[float, float]:
        x, y, w, h = self.box
        return float(x + w / 2), float(y + h / 2)

    def hit(self, box: np.ndarray, score: float, class_probs: np.ndarray, min_hits: int) -> None:
        self.box = np.asarray(box, np.float32)
        self.class_votes = self.class_votes + class_probs
        self.score_sum += float(score)
        self.hits += 1
        self.misses = 0
        self.confirmed = self.confirmed or self.hits >= min_hits


def assign(score: np.ndarray, threshold: float) -> tuple[list[tuple[int, int]], list[int], list[int]]:
    """Hungarian assignment maximising ``score`` (rows x cols); pairs below ``threshold``
    are dropped. Returns (matches, unmatched rows, unmatched cols)."""
    n, m = score.shape
    if n == 0 or m == 0:
        return [], list(range(n)), list(range(m))
    rows, cols = linear_sum_assignment(-score)
    matches = [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if score[r, c] >= threshold]
    mr = {r for r, _ in matches}
    mc = {c for _, c in matches}
    return matches, [r for r in range(n) if r not in mr], [c for c in range(m) if c not in mc]


class TrackerBase:
    """Track bookkeeping shared by the DAN tracker and SORT: birth, confirmation, death."""

    def __init__(self, min_hits: int = 2, max_misses: int = 5, birth_score: float = 0.0) -> None:
        self.min_hits = min_hits
        self.max_misses = max_misses
        self.birth_score = birth_score
        self.tracks: list[Track] = []
        self._next_id = 1

    def _birth(self, dets: Detections, j: int) -> Track | None:
        if dets.scores[j] < self.birth_score:
            return None
        t = Track(self._next_id, dets.boxes[j].astype(np.float32), dets.class_probs[j].copy(),
                  float(dets.scores[j]), confirmed=self.min_hits <= 1)
        self._next_id += 1
        self.tracks.append(t)
        return t

    def _age(self, unmatched: list[int]) -> None:
        dead = set()
        for i in unmatched:
            t = self.tracks[i]
            t.misses += 1
            if not t.confirmed or t.misses > self.max_misses:
                dead.add(i)
        self.tracks = [t for i, t in enumerate(self.tracks) if i not in dead]

    def reported(self) -> list[Track]:
        """Confirmed tracks matched in the latest frame (what MOT evaluation scores)."""
        return [t for t in self.tracks if t.confirmed and t.misses == 0]


class DANTracker(TrackerBase):
    """Online tracker on DAN affinities. ``update(dets, feats)`` with ``feats`` (N, D) the
    DAN embeddings of ``dets``; returns the reported tracks."""

    def __init__(self, dan, memory: int = 5, match_threshold: float = 0.3, min_hits: int = 2,
                 max_misses: int = 5, birth_score: float = 0.0, max_shift: float | None = 3.0) -> None:
        super().__init__(min_hits, max_misses, birth_score)
        self.dan = dan
        self.memory = memory
        self.match_threshold = match_threshold
        self.max_shift = max_shift

    def gate(self, boxes: np.ndarray) -> np.ndarray:
        """(T, M) bool: detection centre within ``max_shift`` track box sizes of the track."""
        t = np.array([tr.box for tr in self.tracks], np.float32).reshape(-1, 4)
        if self.max_shift is None or len(t) == 0 or len(boxes) == 0:
            return np.ones((len(t), len(boxes)), bool)
        ct = t[:, :2] + t[:, 2:] / 2
        cd = boxes[:, :2] + boxes[:, 2:] / 2
        dist = np.linalg.norm(ct[:, None] - cd[None], axis=2)
        size = np.sqrt(np.maximum(t[:, 2] * t[:, 3], 1.0))
        return dist <= self.max_shift * size[:, None]

    @torch.inference_mode()
    def affinity(self, feats: torch.Tensor) -> np.ndarray:
        """Accumulated track x detection probabilities (T, M) over the feature memory."""
        t, m = len(self.tracks), feats.shape[0]
        if t == 0 or m == 0:
            return np.zeros((t, m), np.float32)
        depth = max(len(tr.memory) for tr in self.tracks)
        total = torch.zeros(t, m)
        count = torch.zeros(t, 1)
        for k in range(depth):  # slot k = k-th most recent remembered feature
            rows = [i for i, tr in enumerate(self.tracks) if len(tr.memory) > k]
            mem = torch.stack([self.tracks[i].memory[-1 - k] for i in rows])
            a1, a2 = self.dan.extended(self.dan.affinity(mem, feats))
            p = (a1[:, :m] + a2[: len(rows), :]) / 2
            total[rows] += p
            count[rows] += 1
        return (total / count.clamp(min=1)).numpy()

    def update(self, dets: Detections, feats: torch.Tensor) -> list[Track]:
        score = self.affinity(feats) * self.gate(dets.boxes)
        matches, un_tracks, un_dets = assign(score, self.match_threshold)
        for i, j in matches:
            tr = self.tracks[i]
            tr.hit(dets.boxes[j], dets.scores[j], dets.class_probs[j], self.min_hits)
            self._remember(tr, feats[j])
        born = [self._birth(dets, j) for j in un_dets]
        for j, tr in zip(un_dets, born, strict=True):
            if tr is not None:
                self._remember(tr, feats[j])
        self._age(un_tracks)
        return self.reported()

    def _remember(self, tr: Track, feat: torch.Tensor) -> None:
        tr.memory.append(feat.detach())
        while len(tr.memory) > self.memory:
            tr.memory.popleft()
