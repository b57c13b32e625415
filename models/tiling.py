"""Any image size at the model's scale: resampling, tiles, cross-tile merge.

A detector works at one ground scale, the metres per pixel of its network input
(``models.detector.model_mpp(meta)``). An image of known metres per pixel ``mpp`` is
resampled by ``mpp / model_mpp`` (INTER_AREA down, INTER_LINEAR up) and cut into tiles of
``tile`` pixels (default 512 x 512) overlapping by ``overlap`` pixels (default 128, 22 m
at the shipped model's 0.175 m/px: a building up to that size lies whole in at least one
tile). Each tile's detections are clipped to the tile; a box that touches a tile edge
inside the image is *cut* (the building may go on in the next tile). The tiles' boxes
are merged by greedy NMS across the seams, whole boxes before cut ones, then by score (a
box goes when its intersection with a kept one covers more than ``NMS_OVERLAP`` of the
smaller box), so a building cut by one tile and whole in its neighbour keeps the whole box.
Boxes come back in the image's pixels. There is no fixed cap: at most
``max_detections`` per image (default ``MAX_DETECTIONS`` = 1000).

Images without a known scale (the generated sequences' frames) take the frame-as-a-whole
path the runtime uses: squashed to the model's ``input_size``.

:func:`detect_raw` runs the network once per image and keeps every peak above a low
floor; :func:`finish` applies a threshold, merges and caps, so a threshold sweep
(``models.detector_eval.select_threshold``) costs one network pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from models.detector import (
    MAX_DETECTIONS,
    NMS_OVERLAP,
    Detections,
    box_nms,
    decode,
    model_mpp,
    preprocess,
)
from models.errors import ModelError

DEFAULT_TILE = (512, 512)
DEFAULT_OVERLAP = 128
PAD_MULTIPLE = 16  # tiles are padded (edge pixels repeated) to a multiple of the backbone stride
RAW_FLOOR = 0.05  # detect_raw keeps peaks above this score


def resample(image: np.ndarray, scale: float) -> tuple[np.ndarray, float, float]:
    """``image`` resampled by ``scale`` (model pixels per image pixel); returns (image,
    sx, sy), the exact per-axis factors after rounding to whole pixels."""
    h, w = image.shape[:2]
    nw, nh = max(1, int(round(w * scale))), max(1, int(round(h * scale)))
    if (nw, nh) == (w, h):
        return image, 1.0, 1.0
    import cv2

    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    return cv2.resize(image, (nw, nh), interpolation=interp), nw / w, nh / h


def scale_for(mpp: float, meta: dict) -> float:
    """Model pixels per image pixel for an image of ``mpp`` metres per pixel."""
    if not (isinstance(mpp, int | float) and math.isfinite(mpp) and mpp > 0):
        raise ModelError(f"metres per pixel must be a positive number, got {mpp!r}")
    return float(mpp) / model_mpp(meta)


def tile_origins(length: int, tile: int, overlap: int) -> list[int]:
    """Tile starts along one axis of ``length`` pixels: tiles of ``tile`` overlapping by at
    least ``overlap``, the first at 0, the last ending at ``length``, evenly spread."""
    if length <= tile:
        return [0]
    step = max(tile - overlap, 1)
    n = math.ceil((length - tile) / step) + 1
    return [int(round(i * (length - tile) / (n - 1))) for i in range(n)]


def tile_grid(
    width: int, height: int, tile: tuple[int, int] = DEFAULT_TILE, overlap: int = DEFAULT_OVERLAP
) -> list[tuple[int, int, int, int]]:
    """Tiles (x0, y0, w, h) covering a ``width`` x ``height`` image."""
    tw, th = min(tile[0], width), min(tile[1], height)
    return [
        (x0, y0, tw, th)
        for y0 in tile_origins(height, tile[1], overlap)
        for x0 in tile_origins(width, tile[0], overlap)
    ]


def clip_boxes(boxes: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """Boxes (N, 4) x, y, w, h clipped to the rectangle [x0, x1] x [y0, y1]."""
    a = np.clip(boxes[:, 0], x0, x1)
    b = np.clip(boxes[:, 1], y0, y1)
    c = np.clip(boxes[:, 0] + boxes[:, 2], x0, x1)
    d = np.clip(boxes[:, 1] + boxes[:, 3], y0, y1)
    return np.stack([a, b, c - a, d - b], 1).astype(np.float32).reshape(-1, 4)


def _pad(img: np.ndarray, multiple: int = PAD_MULTIPLE) -> np.ndarray:
    h, w = img.shape[:2]
    ph, pw = -h % multiple, -w % multiple
    if not ph and not pw:
        return img
    return np.pad(img, ((0, ph), (0, pw), (0, 0)), mode="edge")


@dataclass
class RawDetections:
    """Every peak of one image above the floor, in image pixels, before threshold and merge:
    ``cut`` marks boxes touching a tile edge inside the image."""

    boxes: np.ndarray
    scores: np.ndarray
    class_probs: np.ndarray
    centres: np.ndarray
    cut: np.ndarray
    size: tuple[int, int]  # (w, h) of the image
    features: np.ndarray | None = None  # (N, C) backbone samples at the centres, if asked for


@torch.inference_mode()
def detect_raw(
    model,
    image: np.ndarray,
    mpp: float | None,
    meta: dict,
    tile: tuple[int, int] = DEFAULT_TILE,
    overlap: int = DEFAULT_OVERLAP,
    floor: float = RAW_FLOOR,
    batch: int = 4,
    features: bool = False,
) -> RawDetections:
    """The network's peaks on ``image`` (BGR uint8, any size) at ``mpp`` metres per pixel
    (None: squash the frame to the model's ``input_size``, the generated frames' path).
    ``features``: also sample the backbone maps at each peak, in the tile it came from
    (``models.dan.DAN.sample``: what the DAN embeds), from the same network pass."""
    h, w = image.shape[:2]
    if mpp is None:
        input_size = tuple(meta.get("input_size", (320, 240)))
        out = model(preprocess(image, input_size))
        det = decode(out, [(w, h)], input_size, floor, max_objects=10**9, nms_overlap=None)[0]
        feats = None
        if features:
            scale = np.array([input_size[0] / w, input_size[1] / h], np.float32)
            feats = _sample(out["features"], 0, det.centres * scale, input_size)
        return RawDetections(
            det.boxes,
            det.scores,
            det.class_probs,
            det.centres,
            np.zeros(len(det), bool),
            (w, h),
            feats,
        )
    if tile[0] < PAD_MULTIPLE or tile[1] < PAD_MULTIPLE or not 0 <= overlap < min(tile):
        raise ModelError(
            f"tile {tile[0]}x{tile[1]} with overlap {overlap}: tiles >= {PAD_MULTIPLE} px "
            "and 0 <= overlap < tile side"
        )
    small, sx, sy = resample(image, scale_for(mpp, meta))
    H, W = small.shape[:2]
    grid = tile_grid(W, H, tile, overlap)
    parts: list[tuple] = []
    for i in range(0, len(grid), batch):
        chunk = grid[i : i + batch]
        crops = [_pad(small[y0 : y0 + th, x0 : x0 + tw]) for x0, y0, tw, th in chunk]
        ph, pw = crops[0].shape[:2]
        x = torch.from_numpy(np.stack(crops)).permute(0, 3, 1, 2).float().div_(255.0).sub_(0.5)
        out = model(x)
        dets = decode(
            out, [(pw, ph)] * len(crops), (pw, ph), floor, max_objects=10**9, nms_overlap=None
        )
        for j, ((x0, y0, tw, th), det) in enumerate(zip(chunk, dets, strict=True)):
            inside = (det.centres[:, 0] < tw) & (det.centres[:, 1] < th)  # not in the padding
            feats = _sample(out["features"], j, det.centres[inside], (pw, ph)) if features else None
            boxes = clip_boxes(det.boxes[inside], 0, 0, tw, th)
            e = 1.0  # a box within a pixel of an inner tile edge is cut there
            cut = (
                ((boxes[:, 0] <= e) & (x0 > 0))
                | ((boxes[:, 1] <= e) & (y0 > 0))
                | ((boxes[:, 0] + boxes[:, 2] >= tw - e) & (x0 + tw < W))
                | ((boxes[:, 1] + boxes[:, 3] >= th - e) & (y0 + th < H))
            )
            boxes[:, 0] += x0
            boxes[:, 1] += y0
            centres = det.centres[inside] + np.array([x0, y0], np.float32)
            parts.append((boxes, det.scores[inside], det.class_probs[inside], centres, cut, feats))
    boxes, scores, probs, centres, cut = (
        np.concatenate(p) for p in list(zip(*parts, strict=True))[:5]
    )
    feats = np.concatenate([p[5] for p in parts]) if features else None
    # back to image pixels
    boxes = boxes / np.array([sx, sy, sx, sy], np.float32)
    centres = centres / np.array([sx, sy], np.float32)
    boxes = clip_boxes(boxes, 0, 0, w, h)
    return RawDetections(boxes, scores, probs, centres, cut, (w, h), feats)


def _sample(feature_maps: list, j: int, centres: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Image ``j``'s backbone maps sampled at ``centres`` (network-input pixels of ``size``)."""
    from models.dan import DAN

    maps = [fm[j : j + 1] for fm in feature_maps]
    return DAN.sample(maps, torch.from_numpy(np.ascontiguousarray(centres)), size).numpy()


def merge(
    boxes: np.ndarray, scores: np.ndarray, cut: np.ndarray, overlap: float = NMS_OVERLAP
) -> np.ndarray:
    """Indices kept by greedy NMS across tile seams: whole boxes before cut ones, then by
    score (``box_nms``'s overlap rule)."""
    if len(scores) == 0:
        return np.zeros(0, np.int64)
    priority = scores.astype(np.float64) + 2.0 * (~cut)  # scores are in (0, 1)
    return box_nms(boxes, priority, overlap)


def finish(
    raw: RawDetections,
    threshold: float,
    max_detections: int = MAX_DETECTIONS,
    nms_overlap: float = NMS_OVERLAP,
) -> Detections:
    """:class:`~models.detector.Detections` of ``raw`` above ``threshold``, merged across
    tiles, the ``max_detections`` best kept."""
    keep = np.flatnonzero(raw.scores > threshold)
    keep = keep[merge(raw.boxes[keep], raw.scores[keep], raw.cut[keep], nms_overlap)]
    keep = keep[np.argsort(-raw.scores[keep], kind="stable")][:max_detections]
    probs = raw.class_probs[keep]
    return Detections(
        boxes=raw.boxes[keep],
        scores=raw.scores[keep],
        classes=probs.argmax(1).astype(np.int64) if len(keep) else np.zeros(0, np.int64),
        class_probs=probs,
        centres=raw.centres[keep],
        features=None if raw.features is None else raw.features[keep],
    )


def detect(
    model,
    image: np.ndarray,
    mpp: float | None,
    meta: dict,
    threshold: float | None = None,
    max_detections: int = MAX_DETECTIONS,
    tile: tuple[int, int] = DEFAULT_TILE,
    overlap: int = DEFAULT_OVERLAP,
    features: bool = False,
) -> Detections:
    """Detections on an image of any size (see the module docstring); ``threshold``
    default: the one stored in ``meta``. ``features``: with the backbone samples the DAN
    embeds (``Detections.features``), from the same network pass."""
    threshold = float(meta.get("threshold", 0.3) if threshold is None else threshold)
    floor = threshold if features else min(threshold, RAW_FLOOR)  # sample only what is kept
    raw = detect_raw(model, image, mpp, meta, tile, overlap, floor=floor, features=features)
    return finish(raw, threshold, max_detections)
