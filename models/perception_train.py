"""Training loops for the detector and the DAN, on generated sequences and labelled images.

Data: any sequences of frames (the harness generates them with
``sitl_harness.sequences.make_sequences``; this layer does not import the harness), or
labelled data sets with a ``frames()`` method (``models.via.ViaProject``,
``models.labelled.LabelledSet``). A frame has ``image`` (BGR uint8, or None when dropped)
and ``gt`` (boxes with ``id``, ``cls`` in CLASSES, ``x``, ``y``, ``w``, ``h``,
``visibility``), and optionally ``mpp`` (metres per pixel: resampled to the model's scale).

* :func:`train_detector`: CenterNet loss, Adam with cosine decay, random crops (ground
  truth clipped to the crop as the camera clips it to the frame) and flips.
* :func:`train_dan`: backbone frozen; raw backbone features are sampled once at every
  ground-truth centre (plus a few jittered centres, mimicking detection noise), then the
  DAN head trains on frame pairs 1..``max_gap`` frames apart with the four DAN losses.
  Labelled stills add pairs of views (:func:`still_pairs`: the second view moved by a
  random shift / zoom / rotation, some objects left out of one view), each one more
  two-frame sequence for the same loop.
* :func:`evaluate_detector`: precision / recall / class accuracy at IoU 0.5.

Both loops show a tqdm bar on stderr; Ctrl-C propagates (the CLI exits 130 and saves
nothing).
"""

from __future__ import annotations

import bisect
import itertools
import logging
import math
import random
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from models.dan import DAN, dan_loss, match_matrix
from models.detector import (
    CLASSES,
    Detector,
    decode,
    detection_loss,
    make_targets,
    preprocess,
    resize_frame,
)

log = logging.getLogger(__name__)
MIN_VISIBILITY = 0.5  # ground truth scored by the evaluation (less visible: ignored)
TRAIN_VISIBILITY = 0.25  # ground truth the detector and the DAN are trained on


def gt_arrays(
    frame, min_visibility: float = TRAIN_VISIBILITY
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(boxes (N, 4) x, y, w, h; class indices (N,); ids (N,)) of a frame's ground truth."""
    gts = [g for g in frame.gt if g.visibility >= min_visibility and g.w > 1 and g.h > 1]
    boxes = np.array([[g.x, g.y, g.w, g.h] for g in gts], np.float32).reshape(-1, 4)
    classes = np.array([CLASSES.index(g.cls) for g in gts], np.int64)
    ids = np.array([g.id for g in gts], np.int64)
    return boxes, classes, ids


def _all_gt(frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(boxes (N, 4), class indices (N,), visibilities (N,)) of all of a frame's ground truth."""
    gts = [g for g in frame.gt if g.w > 1 and g.h > 1]
    boxes = np.array([[g.x, g.y, g.w, g.h] for g in gts], np.float32).reshape(-1, 4)
    return (
        boxes,
        np.array([CLASSES.index(g.cls) for g in gts], np.int64),
        np.array([g.visibility for g in gts], np.float32),
    )


def crop_gt(
    boxes: np.ndarray, vis: np.ndarray, w: int, h: int, min_visibility: float = TRAIN_VISIBILITY
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground truth of a ``w`` x ``h`` training crop, by the camera's rule for the frame edge:
    boxes (N, 4) in crop pixels are clipped to the crop, and a box's visibility becomes
    ``vis`` times the share of its area left. Returns (clipped boxes at least
    ``min_visibility`` visible, their mask over the input, clipped boxes less visible
    but not gone: the ones to ignore)."""
    x0 = np.clip(boxes[:, 0], 0, w)
    y0 = np.clip(boxes[:, 1], 0, h)
    x1 = np.clip(boxes[:, 0] + boxes[:, 2], 0, w)
    y1 = np.clip(boxes[:, 1] + boxes[:, 3], 0, h)
    clipped = np.stack([x0, y0, x1 - x0, y1 - y0], 1).astype(np.float32)
    area = clipped[:, 2] * clipped[:, 3]
    seen = vis * area / np.maximum(boxes[:, 2] * boxes[:, 3], 1e-6)
    keep = (seen >= min_visibility) & (clipped[:, 2] > 1) & (clipped[:, 3] > 1)
    return clipped[keep], keep, clipped[~keep & (area > 0)]


def _frames(sequences: Iterable) -> list:
    """The frames with an image of a data set with a ``frames()`` method (a VIA project, a
    ``models.labelled.LabelledSet``), a sequence, or a list of any of them."""
    from models.detector_eval import iter_frames

    return list(iter_frames(sequences))


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, dynamic_ncols=True, leave=False)


def _pick(rng: random.Random, cum: list[int]) -> int:
    """An index drawn with probability proportional to the steps of ``cum`` (cumulative)."""
    return bisect.bisect_right(cum, rng.random() * cum[-1])


def damaged_crop_share(data: list, damaged_p: float | str) -> tuple[float, float]:
    """(share of damaged among the training boxes, probability of a crop centred on a
    damaged building): ``"auto"`` balances (0.5) when damaged buildings are rare (< 25 %)."""
    dmg = CLASSES.index("damaged")
    n = sum(int((d[3] >= TRAIN_VISIBILITY).sum()) for d in data)
    nd = sum(int(((d[2] == dmg) & (d[3] >= TRAIN_VISIBILITY)).sum()) for d in data)
    share = nd / max(n, 1)
    if damaged_p == "auto":
        return share, (0.5 if 0 < share < 0.25 else 0.0)
    p = float(damaged_p)
    if not 0 <= p <= 1:
        raise ValueError(f"damaged_p must be in [0, 1] or 'auto', got {damaged_p!r}")
    return share, (p if nd else 0.0)


def colour_jitter(x: torch.Tensor, rng: random.Random, jitter: float) -> torch.Tensor:
    """Photometric augmentation of a batch ``x`` (B, 3, H, W) in [0, 1]: each image's
    brightness and then each colour channel scaled by factors in [1 - jitter, 1 + jitter],
    plus a little Gaussian noise (torch's generator); a new tensor, clamped to [0, 1]."""
    n = x.shape[0]
    bright = [rng.uniform(1 - jitter, 1 + jitter) for _ in range(n)]
    gain = [[v * rng.uniform(1 - jitter, 1 + jitter) for _ in range(3)] for v in bright]
    x = x * torch.tensor(gain).view(n, 3, 1, 1)
    return x.add_(torch.randn_like(x).mul_(rng.uniform(0, 0.02))).clamp_(0, 1)


def train_detector(
    sequences: Sequence,
    steps: int = 600,
    batch: int = 8,
    input_size: tuple[int, int] = (320, 240),
    crop: tuple[int, int] | None = (192, 144),
    lr: float = 2e-3,
    seed: int = 0,
    model: Detector | None = None,
    progress: bool = True,
    model_mpp: float | None = None,
    damaged_p: float | str = "auto",
    jitter: float = 0.0,
) -> tuple[Detector, dict]:
    """Train a :class:`Detector` on the frames of ``sequences``; returns (model, stats).

    ``sequences``: generated sequences, a labelled data set (VIA project,
    ``models.labelled.LabelledSet``) or a list of them. A frame without a scale (``mpp``
    None: the generated ones) is resized to ``input_size`` once; a frame with ``mpp``
    metres per pixel is resampled to the model's ``model_mpp`` (default
    ``GENERATED_MPP``), whatever its size (models/tiling.py). Each sample is a random
    ``crop`` (w, h) of a frame (the network is fully convolutional; crops cost a fraction
    of whole frames on a CPU; a frame smaller than the crop is padded), randomly flipped.
    The crop's ground truth follows the camera's rule for the frame edge (:func:`crop_gt`):
    boxes clipped to the crop, the barely visible ones (and ignore regions, visibility 0)
    ignored.

    A plain crop's frame is drawn in proportion to its area (after resampling) when the
    frames differ in size: a large labelled image gives as many crops as the stills or
    generated frames of the same total area (frames of one size: uniformly, as before).

    Class balance, by sampling: with probability ``damaged_p`` a crop is placed around a
    damaged building drawn at random (``"auto"``: 0.5 when damaged buildings are under
    25 % of the boxes, else 0, plain random crops).

    ``jitter`` > 0 (photometric and geometric augmentation, for real imagery): each crop's
    brightness and then each colour channel are scaled by factors in [1 - jitter, 1 + jitter],
    a little Gaussian noise is added, and square crops are transposed half the time (with
    the flips: all eight orientations of a nadir view). 0 (the default) keeps the flips
    only, as the shipped weights were trained."""
    from models.detector import GENERATED_MPP
    from models.tiling import resample

    rng = random.Random(seed)
    torch.manual_seed(seed)
    frames = _frames(sequences)
    if not frames:
        raise ValueError("no frames with images to train on")
    model_mpp = model_mpp or GENERATED_MPP
    data = []
    for f in frames:
        boxes, classes, vis = _all_gt(f)
        img = f.image
        mpp = getattr(f, "mpp", None)
        if mpp is None:
            sx, sy = input_size[0] / img.shape[1], input_size[1] / img.shape[0]
            small = resize_frame(img, input_size)
        else:
            small, sx, sy = resample(img, mpp / model_mpp)
        # resized once and kept as uint8 (a quarter of the memory); flips act on the tensor
        small = torch.from_numpy(np.ascontiguousarray(small.transpose(2, 0, 1)))
        data.append((small, boxes * np.array([sx, sy, sx, sy], np.float32), classes, vis))
    cw, ch = crop or input_size
    cw, ch = min(cw, max(d[0].shape[2] for d in data)), min(ch, max(d[0].shape[1] for d in data))
    if any(d[0].shape[2] < cw or d[0].shape[1] < ch for d in data):
        data = [
            (
                torch.nn.functional.pad(
                    x, (0, max(cw - x.shape[2], 0), 0, max(ch - x.shape[1], 0))
                ),
                b,
                c,
                v,
            )
            if x.shape[2] < cw or x.shape[1] < ch
            else (x, b, c, v)
            for x, b, c, v in data
        ]
    damaged_share, p_damaged = damaged_crop_share(data, damaged_p)
    dmg = CLASSES.index("damaged")
    damaged = [
        (k, j)
        for k, d in enumerate(data)
        for j in np.flatnonzero((d[2] == dmg) & (d[3] >= TRAIN_VISIBILITY))
    ]
    # frames of different sizes (labelled images, stills, generated frames mixed): a plain
    # crop's frame is drawn in proportion to its area, so every pixel is as likely
    areas = [d[0].shape[1] * d[0].shape[2] for d in data]
    cum = list(itertools.accumulate(areas)) if len(set(areas)) > 1 else None
    model = model or Detector()
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=1e-5)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 50) * 0.5 * (1 + math.cos(math.pi * s / steps))
    )
    t0 = time.perf_counter()
    last: dict[str, float] = {}
    with _progress(steps, "train detector", progress) as bar:
        for step in range(steps):
            xs, tg = [], []
            for _ in range(batch):
                if p_damaged and rng.random() < p_damaged:
                    k, j = damaged[rng.randrange(len(damaged))]
                    x, boxes, classes, vis = data[k]
                    bx, by, bw, bh = boxes[j]
                    cx, cy = bx + bw / 2, by + bh / 2  # the building's centre lands in the crop
                    ox = int(np.clip(cx - rng.uniform(0.15, 0.85) * cw, 0, x.shape[2] - cw))
                    oy = int(np.clip(cy - rng.uniform(0.15, 0.85) * ch, 0, x.shape[1] - ch))
                else:
                    k = rng.randrange(len(data)) if cum is None else _pick(rng, cum)
                    x, boxes, classes, vis = data[k]
                    ox, oy = rng.randrange(x.shape[2] - cw + 1), rng.randrange(x.shape[1] - ch + 1)
                b = boxes.copy()
                x = x[:, oy : oy + ch, ox : ox + cw]
                b[:, 0] -= ox
                b[:, 1] -= oy
                if rng.random() < 0.5:
                    x = x.flip(-1)
                    b[:, 0] = cw - b[:, 0] - b[:, 2]
                if rng.random() < 0.5:
                    x = x.flip(-2)
                    b[:, 1] = ch - b[:, 1] - b[:, 3]
                if jitter and cw == ch and rng.random() < 0.5:
                    x = x.transpose(-1, -2)
                    b = b[:, [1, 0, 3, 2]]
                xs.append(x)
                b, keep, ignore = crop_gt(b, vis, cw, ch)
                tg.append(make_targets(b, classes[keep], (cw, ch), (cw, ch), ignore))
            targets = {k: torch.from_numpy(np.stack([t[k] for t in tg])) for k in tg[0]}
            x = torch.stack(xs).float().div_(255.0)
            if jitter:
                x = colour_jitter(x, rng, jitter)
            out = model(x.sub_(0.5))  # as preprocess()
            loss, last = detection_loss(out, targets)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            bar.update(1)
            if step % 20 == 0:
                bar.set_postfix(loss=f"{loss.item():.3f}")
    model.eval()
    stats = {
        "steps": steps,
        "batch": batch,
        "crop": [cw, ch],
        "lr": lr,
        "frames": len(data),
        "model_mpp": model_mpp,
        "balance": {
            "rule": "sampling: crops around a random damaged building",
            "damaged_crop_p": p_damaged,
            "damaged_share": round(damaged_share, 4),
        },
        "jitter": jitter,
        "sampling": "uniform over frames" if cum is None else "frame area",
        "wall_s": round(time.perf_counter() - t0, 1),
        "final_loss": last,
    }
    log.info("detector trained", extra=stats)
    return model, stats


@torch.no_grad()
def sample_gt_features(
    detector: Detector,
    sequences: Sequence,
    input_size: tuple[int, int],
    jitter: int = 4,
    seed: int = 0,
    progress: bool = True,
) -> list[list[tuple]]:
    """Per sequence, per non-dropped frame: (frame index, ids, raw features (J, N, C)), with
    J = 1 + ``jitter`` samples (exact centre first, then centres moved by up to 10% of the box)."""
    rng = np.random.default_rng(seed)
    out = []
    n_frames = sum(len(getattr(s, "frames", s)) for s in sequences)
    with _progress(n_frames, "sample features", progress) as bar:
        for seq in sequences:
            rows = []
            for idx, f in enumerate(getattr(seq, "frames", seq)):
                bar.update(1)
                if f.image is None:
                    continue
                boxes, _, ids = gt_arrays(f)
                if len(ids) == 0:
                    rows.append((idx, ids, torch.zeros(1 + jitter, 0, 1)))
                    continue
                sx, sy = input_size[0] / f.image.shape[1], input_size[1] / f.image.shape[0]
                feats = detector(preprocess(f.image, input_size))["features"]
                cx = (boxes[:, 0] + boxes[:, 2] / 2) * sx
                cy = (boxes[:, 1] + boxes[:, 3] / 2) * sy
                samples = []
                for j in range(1 + jitter):
                    dx = 0 if j == 0 else rng.uniform(-0.1, 0.1, len(ids)) * boxes[:, 2] * sx
                    dy = 0 if j == 0 else rng.uniform(-0.1, 0.1, len(ids)) * boxes[:, 3] * sy
                    c = torch.from_numpy(np.stack([cx + dx, cy + dy], 1).astype(np.float32))
                    samples.append(DAN.sample(feats, c, input_size))
                rows.append((idx, ids, torch.stack(samples)))
            out.append(rows)
    return out


@dataclass(frozen=True)
class StillMotion:
    """The camera motion between the two views of a still (:func:`still_pairs`): a shift of
    up to ``shift`` of the view's size along each axis, a zoom in [1 - ``scale``, 1 +
    ``scale``], a rotation of up to ``rotate`` degrees, about the view's centre; each object
    is left out of one of the two views with probability ``drop`` (occluded, missed)."""

    shift: float = 0.2
    scale: float = 0.1
    rotate: float = 10.0
    drop: float = 0.15


@dataclass
class View:
    """One view of a still: ``image`` BGR uint8 at the network's input size and scale,
    ``gt`` the objects in it (ids: the still's), ``matrix`` the 2 x 3 affine map from the
    still's pixels (resampled to the model's scale) to the view's."""

    image: np.ndarray
    gt: list
    matrix: np.ndarray


def _outlines(frame, sx: float, sy: float) -> list[np.ndarray]:
    """Per ground-truth box of ``frame``, its outline points (K, 2) scaled by (sx, sy): the
    labelled polygon when the frame has one per box, else the box's corners."""
    polygons = getattr(frame, "polygons", None) or []
    out = []
    for i, g in enumerate(frame.gt):
        if len(polygons) == len(frame.gt) and polygons[i]:
            pts = np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for p in polygons[i]])
        else:
            pts = np.array([[g.x, g.y], [g.x + g.w, g.y], [g.x + g.w, g.y + g.h], [g.x, g.y + g.h]])
        out.append(pts * (sx, sy))
    return out


def _similarity(angle: float, zoom: float, centre, target) -> np.ndarray:
    """3 x 3 map rotating by ``angle`` (radians) and zooming by ``zoom`` about ``centre``,
    which lands on ``target``."""
    c, s = math.cos(angle) * zoom, math.sin(angle) * zoom
    m = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    m[:2, 2] = np.asarray(target, float) - m[:2, :2] @ np.asarray(centre, float)
    return m


def _view(image, matrix, outlines, frame, size: tuple[int, int]) -> View:
    """The view of ``image`` through ``matrix`` (3 x 3) and its ground truth: outlines mapped
    into the view, their boxes clipped at its edge by the camera's rule (:func:`crop_gt`;
    visibility = the share of the box left, kept when >= TRAIN_VISIBILITY)."""
    import cv2

    from models.labels import GtBox

    w, h = size
    img = cv2.warpAffine(image, matrix[:2], (w, h), flags=cv2.INTER_LINEAR)
    if not outlines:
        return View(img, [], matrix[:2])
    corners = [pts @ matrix[:2, :2].T + matrix[:2, 2] for pts in outlines]
    boxes = np.array([[*p.min(0), *(p.max(0) - p.min(0))] for p in corners], np.float32)
    vis = np.array([g.visibility for g in frame.gt], np.float32)
    clipped, keep, _ = crop_gt(boxes, vis, w, h)
    share = clipped[:, 2] * clipped[:, 3] / np.maximum(boxes[keep, 2] * boxes[keep, 3], 1e-6)
    seen = vis[keep] * np.minimum(share, 1.0)
    gts = [g for g, k in zip(frame.gt, keep, strict=True) if k]
    gt = [
        GtBox(g.id, g.cls, *(float(v) for v in b), float(v))
        for g, b, v in zip(gts, clipped, seen, strict=True)
    ]
    return View(img, gt, matrix[:2])


def _jitter_image(image: np.ndarray, rng: random.Random, jitter: float) -> np.ndarray:
    """:func:`colour_jitter` on one BGR uint8 image."""
    x = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).float().div_(255.0)
    x = colour_jitter(x[None], rng, jitter)[0]
    return x.mul_(255.0).round_().byte().numpy().transpose(1, 2, 0).copy()


def still_pairs(
    stills,
    n_pairs: int,
    input_size: tuple[int, int] = (320, 240),
    model_mpp: float | None = None,
    seed: int = 0,
    motion: StillMotion | None = None,
    jitter: float = 0.0,
) -> list[tuple[View, View]]:
    """Training pairs for the DAN from labelled stills, the "static image" training of
    CenterTrack / FairMOT: ``n_pairs`` pairs of views per still.

    ``stills``: a labelled data set (``models.labelled.LabelledSet``), frames or a list of
    them. Each still is resampled to the model's ``model_mpp`` (default ``GENERATED_MPP``;
    a still without ``mpp`` is taken at its pixels). View A is an ``input_size`` window of
    it at a random place and heading (a window holding at least one object when one of ten
    draws finds it); view B is view A moved by a random :class:`StillMotion` (shift, zoom,
    rotation about the centre). Boxes follow the outlines (the labelled polygons when there
    are, else the box corners) through each view's map and are clipped at the view's edge
    (:func:`crop_gt`); an object's id is the same in both views; each object in both views
    is left out of one of them with probability ``motion.drop``, so a pair has objects to
    associate and objects without a partner (leaving, occluded). With ``jitter`` > 0 each
    view gets its own :func:`colour_jitter`."""
    from models.detector import GENERATED_MPP
    from models.tiling import resample

    motion = motion or StillMotion()
    model_mpp = model_mpp or GENERATED_MPP
    rng = random.Random(seed)
    w, h = input_size
    centre = np.array([w / 2, h / 2])
    out = []
    for f in _frames(stills):
        mpp = getattr(f, "mpp", None)
        image, sx, sy = (f.image, 1.0, 1.0) if mpp is None else resample(f.image, mpp / model_mpp)
        outlines = _outlines(f, sx, sy)
        ih, iw = image.shape[:2]
        r = math.hypot(w, h) / 2  # the window's reach from its centre, whatever its heading
        lo = np.minimum([r, r], [iw / 2, ih / 2])
        hi = np.maximum([iw - r, ih - r], [iw / 2, ih / 2])
        for _ in range(n_pairs):
            for _ in range(10):
                at = [rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1])]
                a = _similarity(rng.uniform(-math.pi, math.pi), 1.0, at, centre)
                view_a = _view(image, a, outlines, f, input_size)
                if view_a.gt:
                    break
            m = _similarity(
                math.radians(rng.uniform(-motion.rotate, motion.rotate)),
                rng.uniform(1 - motion.scale, 1 + motion.scale),
                centre,
                centre
                + [rng.uniform(-1, 1) * motion.shift * w, rng.uniform(-1, 1) * motion.shift * h],
            )
            view_b = _view(image, m @ a, outlines, f, input_size)
            both = {g.id for g in view_a.gt} & {g.id for g in view_b.gt}
            gone = {i for i in sorted(both) if rng.random() < motion.drop}
            from_a = {i for i in sorted(gone) if rng.random() < 0.5}
            view_a.gt = [g for g in view_a.gt if g.id not in from_a]
            view_b.gt = [g for g in view_b.gt if g.id not in gone - from_a]
            if jitter:
                view_a.image = _jitter_image(view_a.image, rng, jitter)
                view_b.image = _jitter_image(view_b.image, rng, jitter)
            out.append((view_a, view_b))
    return out


def train_dan(
    detector: Detector,
    sequences: Sequence,
    steps: int = 1500,
    pairs: int = 8,
    max_gap: int = 6,
    input_size: tuple[int, int] = (320, 240),
    lr: float = 2e-3,
    seed: int = 0,
    model: DAN | None = None,
    progress: bool = True,
    stills=None,
    pairs_per_still: int = 16,
    still_share: float | None = None,
    model_mpp: float | None = None,
    motion: StillMotion | None = None,
    jitter: float = 0.0,
) -> tuple[DAN, dict]:
    """Train the DAN head on frame pairs 1..``max_gap`` frames apart (backbone frozen).

    ``stills`` (labelled data sets or frames, optional) add ``pairs_per_still`` view pairs
    per still (:func:`still_pairs`, at the model's ``model_mpp``, ``motion``, ``jitter``),
    each one more two-frame sequence for the same loop. A step's pair comes from a still
    with probability ``still_share`` when there are both (None: every sequence and view
    pair alike)."""
    rng = random.Random(seed)
    torch.manual_seed(seed)
    t0 = time.perf_counter()
    detector.eval()
    table = [
        rows
        for rows in sample_gt_features(
            detector, sequences, input_size, seed=seed, progress=progress
        )
        if len(rows) > 1
    ]
    n_seq = len(table)
    if stills is not None:
        views = still_pairs(stills, pairs_per_still, input_size, model_mpp, seed, motion, jitter)
        sampled = sample_gt_features(detector, views, input_size, seed=seed, progress=progress)
        table += [r for r in sampled if len(r) > 1]
    if not table:
        raise ValueError("no sequence or still with two usable frames to train the DAN on")
    if still_share is not None and not 0 <= still_share <= 1:
        raise ValueError(f"still_share must be in [0, 1], got {still_share}")
    mixed = still_share is not None and 0 < n_seq < len(table)
    model = model or DAN(detector.backbone.channels)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.5 * (1 + math.cos(math.pi * s / steps))
    )
    last: dict[str, float] = {}
    with _progress(steps, "train dan", progress) as bar:
        for step in range(steps):
            losses, parts = [], []
            for _ in range(pairs):
                if not mixed:
                    rows = table[rng.randrange(len(table))]
                elif rng.random() < float(still_share or 0):
                    rows = table[rng.randrange(n_seq, len(table))]
                else:
                    rows = table[rng.randrange(n_seq)]
                i = rng.randrange(len(rows) - 1)
                # pairs up to max_gap frames apart in the original sequence
                js = [j for j in range(i + 1, len(rows)) if rows[j][0] - rows[i][0] <= max_gap]
                if not js:
                    continue
                j = rng.choice(js)
                (_, ids1, r1), (_, ids2, r2) = rows[i], rows[j]
                if len(ids1) == 0 and len(ids2) == 0:
                    continue
                f1, f2 = (
                    model.embed(r[rng.randrange(r.shape[0])])
                    if len(ids)
                    else torch.zeros(0, model.feat_dim)
                    for ids, r in ((ids1, r1), (ids2, r2))
                )
                target = torch.from_numpy(match_matrix(ids1, ids2))
                loss, part = dan_loss(model, f1, f2, target)
                losses.append(loss)
                parts.append(part)
            if not losses:
                continue
            loss = torch.stack(losses).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            last = {k: float(np.mean([p[k] for p in parts])) for k in parts[0]}
            bar.update(1)
            if step % 50 == 0:
                bar.set_postfix(loss=f"{loss.item():.3f}")
    model.eval()
    stats = {
        "steps": steps,
        "pairs_per_step": pairs,
        "max_gap": max_gap,
        "lr": lr,
        "sequences": n_seq,
        **(
            {"still_pairs": len(table) - n_seq, "still_share": still_share if mixed else None}
            if stills is not None
            else {}
        ),
        "wall_s": round(time.perf_counter() - t0, 1),
        "final_loss": last,
    }
    log.info("dan trained", extra=stats)
    return model, stats


@torch.no_grad()
def still_association(
    detector: Detector,
    dans: Sequence[DAN],
    stills,
    n_pairs: int = 64,
    input_size: tuple[int, int] = (320, 240),
    model_mpp: float | None = None,
    seed: int = 123,
    jitter: float = 0.2,
) -> list[dict[str, float]]:
    """Appearance-only association accuracy of each DAN on view pairs of ``stills``
    (:func:`still_pairs`; the exact centres, no motion gate): per object of view A, is the
    argmax of the DAN's forward row (the objects of view B plus the "leave" column) its
    truth? Returns per DAN: objects, accuracy, objects with a partner, their accuracy."""
    torch.manual_seed(seed)
    pairs = still_pairs(stills, n_pairs, input_size, model_mpp, seed, jitter=jitter)
    rows = sample_gt_features(detector, pairs, input_size, seed=seed, progress=False)
    out = []
    for dan in dans:
        hits, partnered = [], []
        for (_, ids1, r1), (_, ids2, r2) in (r for r in rows if len(r) == 2):
            if len(ids1) and len(ids2):
                a1, _ = dan.extended(dan.affinity(dan.embed(r1[0]), dan.embed(r2[0])))
                target = match_matrix(ids1, ids2)[:-1]
                hits.extend(a1.argmax(1).numpy() == target.argmax(1))
                partnered.extend(target[:, :-1].sum(1) > 0)
        hit, has = np.array(hits, bool), np.array(partnered, bool)
        out.append(
            {
                "objects": int(len(hit)),
                "accuracy": round(float(hit.mean()), 4) if len(hit) else float("nan"),
                "with_partner": int(has.sum()),
                "accuracy_with_partner": round(float(hit[has].mean()), 4)
                if has.any()
                else float("nan"),
            }
        )
    return out


def ignored_boxes(frame) -> np.ndarray:
    """Boxes (N, 4) of ground truth too little visible to be scored (cut by the frame edge)."""
    return np.array(
        [[g.x, g.y, g.w, g.h] for g in frame.gt if g.visibility < MIN_VISIBILITY], np.float32
    ).reshape(-1, 4)


def ignore_mask(boxes: np.ndarray, scored: np.ndarray, ignored: np.ndarray) -> np.ndarray:
    """True for hypothesis boxes to leave out of scoring: those that overlap an ignored
    ground-truth box (IoU >= 0.3) more than any scored one (MOT17-style ignore regions)."""
    from models.sort import iou

    if len(ignored) == 0 or len(boxes) == 0:
        return np.zeros(len(boxes), bool)
    best_ign = iou(boxes, ignored).max(1)
    best_scored = iou(boxes, scored).max(1) if len(scored) else np.zeros(len(boxes))
    return (best_ign >= 0.3) & (best_ign > best_scored)


def drop_ignored(det, scored: np.ndarray, ignored: np.ndarray):
    """``det`` without the detections :func:`ignore_mask` leaves out."""
    from dataclasses import replace

    keep = ~ignore_mask(det.boxes, scored, ignored)
    return replace(
        det,
        boxes=det.boxes[keep],
        scores=det.scores[keep],
        classes=det.classes[keep],
        class_probs=det.class_probs[keep],
        centres=det.centres[keep],
    )


@torch.inference_mode()
def evaluate_detector(
    detector: Detector,
    sequences: Sequence,
    input_size: tuple[int, int],
    threshold: float = 0.3,
    iou_threshold: float = 0.5,
) -> dict[str, float]:
    """Greedy IoU matching of detections to ground truth: precision, recall, class accuracy
    (over matched detections) and counts."""
    from models.sort import iou

    tp = fp = fn = correct = 0
    for f in _frames(sequences):
        boxes, classes, _ = gt_arrays(f, MIN_VISIBILITY)
        det = decode(
            detector(preprocess(f.image, input_size)),
            [(f.image.shape[1], f.image.shape[0])],
            input_size,
            threshold,
        )[0]
        det = drop_ignored(det, boxes, ignored_boxes(f))
        ov = iou(det.boxes, boxes)
        used: set[int] = set()
        for i in np.argsort(-det.scores):
            cand = [k for k in np.argsort(-ov[i]) if k not in used and ov[i, k] >= iou_threshold]
            if not cand:
                fp += 1
                continue
            j = int(cand[0])
            used.add(j)
            tp += 1
            correct += int(det.classes[i] == classes[j])
        fn += len(boxes) - len(used)
    return {
        "precision": tp / max(tp + fp, 1),
        "recall": tp / max(tp + fn, 1),
        "class_accuracy": correct / max(tp, 1),
        "tp": tp,
        "fp": fp,
        "fn": fn,
    }
