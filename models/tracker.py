"""Online Deep Affinity Network tracker (DAN paper section 5, simplified).

Each track keeps a memory of its appearance features in the last ``memory`` frames where
it was seen. For a new frame, the DAN compares every remembered feature with every
detection; for each memory slot the forward (row) and backward (column) softmax
probabilities, with the extra "leave"/"appear" column and row, are averaged, and the
slots' probabilities are accumulated (mean) into one track x detection affinity. A
loose motion gate rules out pairs whose centres are more than ``max_shift`` box sizes
apart (appearance decides; the gate only rules out look-alikes across the frame): they
take no part in the softmaxes and score 0. The
Hungarian algorithm (scipy) assigns detections to tracks; a pair below
``match_threshold`` is no match.

Camera motion: the buildings are static, so the image motion of the tracks matched in a
frame is the camera's. A similarity transform (rotation, scale, shift) is fitted to it
(:func:`camera_motion`, RANSAC) and moves the boxes of the tracks not seen in that frame,
so a track that left the view (or was missed) is looked for where its building now is;
with ``max_misses`` of tens of frames a building that comes back into view, when the drone
turns or flies back, gets its old id again, if the DAN finds it alike.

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


def assign(
    score: np.ndarray, threshold: float
) -> tuple[list[tuple[int, int]], list[int], list[int]]:
    """Hungarian assignment maximising ``score`` (rows x cols); pairs below ``threshold``
    are dropped. Returns (matches, unmatched rows, unmatched cols)."""
    n, m = score.shape
    if n == 0 or m == 0:
        return [], list(range(n)), list(range(m))
    rows, cols = linear_sum_assignment(-score)
    matches = [
        (int(r), int(c)) for r, c in zip(rows, cols, strict=True) if score[r, c] >= threshold
    ]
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
        t = Track(
            self._next_id,
            dets.boxes[j].astype(np.float32),
            dets.class_probs[j].copy(),
            float(dets.scores[j]),
            confirmed=self.min_hits <= 1,
        )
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


def camera_motion(src: np.ndarray, dst: np.ndarray, tolerance: float) -> np.ndarray:
    """2 x 3 similarity transform taking points ``src`` (N, 2) to ``dst`` (N, 2): RANSAC
    (inliers within ``tolerance`` pixels) from 3 points, the median shift from 1 or 2, and
    the identity from none."""
    if len(src) >= 3:
        import cv2

        m, _ = cv2.estimateAffinePartial2D(
            src.astype(np.float32),
            dst.astype(np.float32),
            method=cv2.RANSAC,
            ransacReprojThreshold=tolerance,
        )
        if m is not None:
            return m
    out = np.eye(2, 3)
    if len(src):
        out[:, 2] = np.median(dst - src, axis=0)
    return out


class DANTracker(TrackerBase):
    """Online tracker on DAN affinities. ``update(dets, feats)`` with ``feats`` (N, D) the
    DAN embeddings of ``dets``; returns the reported tracks."""

    def __init__(
        self,
        dan,
        memory: int = 5,
        match_threshold: float = 0.3,
        min_hits: int = 2,
        max_misses: int = 5,
        birth_score: float = 0.0,
        max_shift: float | None = 3.0,
    ) -> None:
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
    def affinity(self, feats: torch.Tensor, gate: np.ndarray | None = None) -> np.ndarray:
        """Accumulated track x detection probabilities (T, M) over the feature memory.
        Pairs outside ``gate`` (T, M) bool are no candidates: they take no share of the
        softmaxes (so many remembered tracks far away do not dilute a near match)."""
        t, m = len(self.tracks), feats.shape[0]
        if t == 0 or m == 0:
            return np.zeros((t, m), np.float32)
        outside = None if gate is None else torch.from_numpy(~gate)
        depth = max(len(tr.memory) for tr in self.tracks)
        total = torch.zeros(t, m)
        count = torch.zeros(t, 1)
        for k in range(depth):  # slot k = k-th most recent remembered feature
            rows = [i for i, tr in enumerate(self.tracks) if len(tr.memory) > k]
            mem = torch.stack([self.tracks[i].memory[-1 - k] for i in rows])
            logits = self.dan.affinity(mem, feats)
            if outside is not None:
                logits = logits.masked_fill(outside[rows], -1e4)
            a1, a2 = self.dan.extended(logits)
            p = (a1[:, :m] + a2[: len(rows), :]) / 2
            total[rows] += p
            count[rows] += 1
        return (total / count.clamp(min=1)).numpy()

    def update(self, dets: Detections, feats: torch.Tensor) -> list[Track]:
        gate = self.gate(dets.boxes)
        score = self.affinity(feats, gate) * gate
        matches, un_tracks, un_dets = assign(score, self.match_threshold)
        self._follow_camera(matches, un_tracks, dets.boxes)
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

    def _follow_camera(
        self, matches: list[tuple[int, int]], unmatched: list[int], boxes: np.ndarray
    ) -> None:
        """Move the boxes of the ``unmatched`` tracks with the camera motion that the
        tracks seen in the previous frame and matched now show (:func:`camera_motion`)."""
        if not unmatched:
            return
        pairs = [(i, j) for i, j in matches if self.tracks[i].misses == 0]
        centre = lambda b: b[..., :2] + b[..., 2:] / 2  # noqa: E731
        src = np.array([centre(self.tracks[i].box) for i, _ in pairs], np.float64).reshape(-1, 2)
        dst = centre(boxes[[j for _, j in pairs]].astype(np.float64)).reshape(-1, 2)
        sizes = [float(np.sqrt(self.tracks[i].box[2] * self.tracks[i].box[3])) for i, _ in pairs]
        m = camera_motion(src, dst, 0.25 * float(np.median(sizes)) if sizes else 1.0)
        scale = float(np.hypot(m[0, 0], m[1, 0]))
        for i in unmatched:
            tr = self.tracks[i]
            c = m[:, :2] @ centre(tr.box.astype(np.float64)) + m[:, 2]
            wh = tr.box[2:] * scale
            tr.box = np.array([*(c - wh / 2), *wh], np.float32)

    def _remember(self, tr: Track, feat: torch.Tensor) -> None:
        tr.memory.append(feat.detach())
        while len(tr.memory) > self.memory:
            tr.memory.popleft()
