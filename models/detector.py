"""Building detector: a small CenterNet-style CNN with a healthy/damaged class.

The network sees the frame resized to ``input_size`` (default 320 x 240, half of a
640 x 480 camera frame) — or, for an image of any size whose metres per pixel are known,
the image resampled to the model's own scale (``model_mpp(meta)``) and cut into
overlapping tiles (models/tiling.py). A light backbone yields feature maps at strides 4, 8 and 16 of
the network input; a small top-down neck merges them at stride 4, where three heads
predict

* ``heatmap``: one centre heatmap per class (``CLASSES``); confidence = peak height,
* ``size``: box width/height (log of the size in heatmap cells),
* ``offset``: sub-cell offset of the centre.

The backbone's multi-scale feature maps are also what the Deep Affinity Network
(models/dan.py) samples at object centres, so detection and appearance features come
from one forward pass.

Boxes are (x, y, w, h) in frame pixels, (x, y) the top-left corner (MOT-challenge style).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from models.errors import ModelError

CLASSES: tuple[str, str] = ("healthy", "damaged")
STRIDE = 4  # heatmap stride relative to the network input
NMS_OVERLAP = 0.5  # box NMS in decode: intersection / smaller box area above which a box goes
MAX_DETECTIONS = 1000  # default cap on detections per image (decode, tiled detection)
WEIGHTS_DIR = Path(__file__).parent / "weights"

#: Metres per pixel of the network input of the weights trained on generated sequences
#: (the harness camera: 640 px across 70 degrees at 40 m, 0.0875 m/px, halved to the
#: 320 x 240 input). The scale of weights whose metadata has no ``mpp``.
GENERATED_MPP = round(2 * 40.0 * math.tan(math.radians(35.0)) / 640 * 2, 4)


def model_mpp(meta: dict) -> float:
    """Metres per pixel the model works at (its metadata's ``mpp``; weights trained before
    it was recorded: :data:`GENERATED_MPP`)."""
    return float(meta.get("mpp") or GENERATED_MPP)


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


class Backbone(nn.Module):
    """Four small conv stages; returns the feature maps at strides 4, 8 and 16."""

    def __init__(self, widths: tuple[int, int, int, int] = (16, 32, 64, 64)) -> None:
        super().__init__()
        w1, w2, w3, w4 = widths
        self.stage1 = nn.Sequential(_conv(3, w1, 2))  # /2
        self.stage2 = nn.Sequential(_conv(w1, w2, 2), _conv(w2, w2))  # /4
        self.stage3 = nn.Sequential(_conv(w2, w3, 2), _conv(w3, w3))  # /8
        self.stage4 = nn.Sequential(_conv(w3, w4, 2), _conv(w4, w4))  # /16
        self.channels = (w2, w3, w4)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        c2 = self.stage2(self.stage1(x))
        c3 = self.stage3(c2)
        c4 = self.stage4(c3)
        return [c2, c3, c4]


class Detector(nn.Module):
    """CenterNet-style detector on :class:`Backbone`.

    ``forward(x)`` takes a float tensor (B, 3, H, W) from :func:`preprocess` and returns a
    dict with ``heatmap`` (B, C, H/4, W/4) logits, ``size`` (B, 2, ...), ``offset``
    (B, 2, ...) and ``features``: the backbone maps at strides 4, 8, 16.
    """

    def __init__(
        self, widths: tuple[int, int, int, int] = (16, 32, 64, 64), neck: int = 32
    ) -> None:
        super().__init__()
        self.widths = tuple(widths)
        self.neck = neck
        self.backbone = Backbone(self.widths)
        c2, c3, c4 = self.backbone.channels
        self.lat4, self.lat3, self.lat2 = (nn.Conv2d(c, neck, 1) for c in (c4, c3, c2))
        self.smooth = _conv(neck, neck)

        def head(cout: int) -> nn.Sequential:
            return nn.Sequential(_conv(neck, neck), nn.Conv2d(neck, cout, 1))

        self.heatmap = head(len(CLASSES))
        self.size = head(2)
        self.offset = head(2)
        self.heatmap[-1].bias.data.fill_(-2.19)  # prior 0.1, as in CenterNet

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor | list[torch.Tensor]]:
        feats = self.backbone(x)
        c2, c3, c4 = feats
        p = self.lat4(c4)
        p = F.interpolate(p, size=c3.shape[-2:], mode="nearest") + self.lat3(c3)
        p = F.interpolate(p, size=c2.shape[-2:], mode="nearest") + self.lat2(c2)
        p = self.smooth(p)
        return {
            "heatmap": self.heatmap(p),
            "size": self.size(p),
            "offset": self.offset(p),
            "features": feats,
        }


@dataclass
class Detections:
    """Detections of one frame, in frame pixels. ``boxes``: (N, 4) x, y, w, h (top-left)."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray  # int index into CLASSES
    class_probs: np.ndarray  # (N, len(CLASSES)) per-class peak heights
    centres: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))  # (N, 2) u, v
    # (N, sum of backbone channels): the backbone maps sampled at the centres, for the DAN
    # (models.tiling.detect(..., features=True)); None when not asked for
    features: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.scores)


def preprocess(images: list[np.ndarray] | np.ndarray, input_size: tuple[int, int]) -> torch.Tensor:
    """BGR uint8 frames (H, W, 3) -> float tensor (B, 3, h, w) at ``input_size`` = (w, h)."""
    if isinstance(images, np.ndarray) and images.ndim == 3:
        images = [images]
    w, h = input_size
    batch = np.stack([resize_frame(img, (w, h)) for img in images])
    t = torch.from_numpy(batch).permute(0, 3, 1, 2).float()
    return t.div_(255.0).sub_(0.5)


def resize_frame(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A BGR frame at ``size`` = (w, h) (INTER_AREA; unchanged when already that size)."""
    if img.shape[1] == size[0] and img.shape[0] == size[1]:
        return img
    import cv2

    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def box_nms(boxes: np.ndarray, scores: np.ndarray, overlap: float = NMS_OVERLAP) -> np.ndarray:
    """Indices of the boxes (N, 4) x, y, w, h kept by greedy NMS, best score first: a box is
    dropped when its intersection with a kept box covers more than ``overlap`` of the
    smaller of the two (a second peak on one large building, or a part of it)."""
    order = np.argsort(-scores, kind="stable")
    x0, y0 = boxes[:, 0], boxes[:, 1]
    x1, y1 = x0 + boxes[:, 2], y0 + boxes[:, 3]
    area = np.maximum(boxes[:, 2] * boxes[:, 3], 1e-6)
    keep: list[int] = []
    for i in order:
        if keep:
            k = np.array(keep)
            iw = np.clip(np.minimum(x1[k], x1[i]) - np.maximum(x0[k], x0[i]), 0, None)
            ih = np.clip(np.minimum(y1[k], y1[i]) - np.maximum(y0[k], y0[i]), 0, None)
            if (iw * ih / np.minimum(area[k], area[i])).max() > overlap:
                continue
        keep.append(int(i))
    return np.array(keep, np.int64)


def decode(
    out: dict,
    frame_sizes: list[tuple[int, int]],
    input_size: tuple[int, int],
    threshold: float = 0.3,
    max_objects: int = MAX_DETECTIONS,
    nms_overlap: float | None = NMS_OVERLAP,
) -> list[Detections]:
    """Heatmap peaks -> :class:`Detections` per image, boxes scaled to each frame's (w, h).

    Peaks are local maxima (3 x 3) above ``threshold``, at most ``max_objects`` per image
    (the best); then :func:`box_nms` with ``nms_overlap`` (None: no box NMS)."""
    heat = torch.sigmoid(out["heatmap"])
    obj, _ = heat.max(dim=1)  # (B, h, w): one detection per location, class = argmax
    peaks = obj == F.max_pool2d(obj[:, None], 3, 1, 1)[:, 0]
    results = []
    b, hh, ww = obj.shape
    for i in range(b):
        score_map = torch.where(peaks[i], obj[i], torch.zeros_like(obj[i])).flatten()
        k = min(max_objects, score_map.numel())
        scores, idx = score_map.topk(k)
        keep = scores > threshold
        scores, idx = scores[keep], idx[keep]
        ys, xs = (idx // ww).float(), (idx % ww).float()
        off = out["offset"][i].flatten(1)[:, idx]
        size = out["size"][i].flatten(1)[:, idx].clamp(-4.0, 6.0).exp() * STRIDE
        cx = (xs + off[0]) * STRIDE
        cy = (ys + off[1]) * STRIDE
        fw, fh = frame_sizes[i]
        sx, sy = fw / input_size[0], fh / input_size[1]
        bw, bh = size[0] * sx, size[1] * sy
        cxf, cyf = cx * sx, cy * sy
        boxes = torch.stack([cxf - bw / 2, cyf - bh / 2, bw, bh], dim=1)
        probs = heat[i].flatten(1)[:, idx].T.numpy().astype(np.float32)
        boxes_np, scores_np = boxes.numpy().astype(np.float32), scores.numpy().astype(np.float32)
        centres = torch.stack([cxf, cyf], 1).numpy().astype(np.float32)
        if nms_overlap is not None and len(scores_np) > 1:
            keep = box_nms(boxes_np, scores_np, nms_overlap)
            boxes_np, scores_np, probs, centres = (
                boxes_np[keep],
                scores_np[keep],
                probs[keep],
                centres[keep],
            )
        results.append(
            Detections(
                boxes=boxes_np,
                scores=scores_np,
                classes=probs.argmax(1).astype(np.int64),
                class_probs=probs,
                centres=centres,
            )
        )
    return results


# ---------------------------------------------------------------- training targets / loss


def gaussian_sigma(w: float, h: float) -> float:
    """Heatmap gaussian sigma (in heatmap cells) for a box of w x h heatmap cells."""
    return max(0.8, 0.15 * math.sqrt(w * h))


def make_targets(
    boxes: np.ndarray,
    classes: np.ndarray,
    input_size: tuple[int, int],
    frame_size: tuple[int, int],
    ignore: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Training targets for one image from frame-pixel boxes (N, 4) and class indices (N,).

    ``ignore``: boxes (K, 4) of objects too little visible to be taught either way; the
    heatmap loss does not count their cells as negatives (``ignore`` map = 1 there)."""
    w_in, h_in = input_size
    hw, hh = w_in // STRIDE, h_in // STRIDE
    sx, sy = w_in / frame_size[0] / STRIDE, h_in / frame_size[1] / STRIDE
    heat = np.zeros((len(CLASSES), hh, hw), np.float32)
    size = np.zeros((2, hh, hw), np.float32)
    offset = np.zeros((2, hh, hw), np.float32)
    mask = np.zeros((hh, hw), np.float32)
    ign = np.zeros((hh, hw), np.float32)
    for x, y, w, h in ignore if ignore is not None else ():
        c0, r0 = max(int(x * sx), 0), max(int(y * sy), 0)
        ign[
            r0 : max(int(math.ceil((y + h) * sy)), r0), c0 : max(int(math.ceil((x + w) * sx)), c0)
        ] = 1.0
    yy, xx = np.mgrid[0:hh, 0:hw]
    for (x, y, w, h), c in zip(boxes, classes, strict=True):
        cx, cy, bw, bh = (x + w / 2) * sx, (y + h / 2) * sy, w * sx, h * sy
        ix, iy = int(cx), int(cy)
        if not (0 <= ix < hw and 0 <= iy < hh) or bw <= 0 or bh <= 0:
            continue
        s = gaussian_sigma(bw, bh)
        g = np.exp(-((xx - ix) ** 2 + (yy - iy) ** 2) / (2 * s * s))
        np.maximum(heat[int(c)], g, out=heat[int(c)])
        heat[int(c), iy, ix] = 1.0
        size[:, iy, ix] = np.log([bw, bh])
        offset[:, iy, ix] = (cx - ix, cy - iy)
        mask[iy, ix] = 1.0
    return {"heatmap": heat, "size": size, "offset": offset, "mask": mask, "ignore": ign}


def detection_loss(
    out: dict, targets: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, dict[str, float]]:
    """CenterNet loss: penalty-reduced focal loss on the heatmap + L1 on size and offset."""
    pred = torch.sigmoid(out["heatmap"]).clamp(1e-4, 1 - 1e-4)
    gt = targets["heatmap"]
    pos = gt.eq(1).float()
    neg_w = (1 - gt).pow(4)
    if "ignore" in targets:  # cells of barely visible objects are no negatives
        neg_w = neg_w * (1 - targets["ignore"][:, None])
    pos_loss = (torch.log(pred) * (1 - pred).pow(2) * pos).sum()
    neg_loss = (torch.log(1 - pred) * pred.pow(2) * neg_w * (1 - pos)).sum()
    npos = pos.sum().clamp(min=1.0)
    focal = -(pos_loss + neg_loss) / npos
    mask = targets["mask"][:, None]
    nm = mask.sum().clamp(min=1.0)
    size = (F.l1_loss(out["size"], targets["size"], reduction="none") * mask).sum() / nm
    offset = (F.l1_loss(out["offset"], targets["offset"], reduction="none") * mask).sum() / nm
    total = focal + 0.5 * size + offset
    return total, {"focal": focal.item(), "size": size.item(), "offset": offset.item()}


# ---------------------------------------------------------------- weights


def save(model: nn.Module, path: str | Path, meta: dict) -> None:
    """Save ``state_dict`` to ``path`` and ``meta`` (plus the architecture) beside it as .json."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), path)
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")


def load_meta(path: str | Path) -> dict:
    """The JSON metadata beside a weights file."""
    return json.loads(Path(path).with_suffix(".json").read_text())


def read_checkpoint(path: str | Path, what: str) -> tuple[dict, dict]:
    """(state_dict, metadata) of the ``what`` weights at ``path`` (the .pt file, its .json
    beside it); a missing or unreadable file is one ModelError line naming it."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{what} weights not found: {path}")
    meta_path = path.with_suffix(".json")
    try:
        meta = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise ModelError(
            f"{path}: not {what} weights: no metadata {meta_path.name} beside it"
        ) from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ModelError(
            f"{path}: not {what} weights: cannot read {meta_path.name} ({exc})"
        ) from None
    if not isinstance(meta, dict):
        raise ModelError(f"{path}: not {what} weights: {meta_path.name} is not a JSON object")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same one-line error
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ModelError(f"{path}: not {what} weights: cannot read it ({first})") from None
    if not isinstance(state, dict):
        raise ModelError(f"{path}: not {what} weights: not a state_dict")
    return state, meta


def check_threshold(value, name: str = "threshold") -> float:
    """A detection threshold: a number in (0, 1) (ModelError otherwise)."""
    if not (isinstance(value, int | float) and not isinstance(value, bool) and 0 < value < 1):
        raise ModelError(f"{name} must be a number in (0, 1), got {value!r}")
    return float(value)


def load_detector(path: str | Path | None = None) -> tuple[Detector, dict]:
    """Load a detector (default: the shipped models/weights/detector.pt) in eval mode.

    Checked: the file and its metadata are there, the metadata describes a detector
    (``arch.widths``, ``arch.neck``, ``input_size``; a ``threshold`` in (0, 1) and a
    positive ``mpp`` if any) and the weights fit that architecture. Any problem: one ModelError line."""
    path = Path(path) if path else WEIGHTS_DIR / "detector.pt"
    state, meta = read_checkpoint(path, "detector")
    try:
        arch = meta["arch"]
        widths, neck = tuple(int(w) for w in arch["widths"]), int(arch["neck"])
        if len(widths) != 4 or len(meta["input_size"]) != 2:
            raise ValueError
    except (KeyError, TypeError, ValueError):
        raise ModelError(
            f"{path}: not a detector checkpoint (its metadata has no arch.widths, arch.neck "
            "and input_size)"
        ) from None
    if "threshold" in meta:
        check_threshold(meta["threshold"], f"{path}: stored threshold")
    mpp = meta.get("mpp")
    if mpp is not None and not (isinstance(mpp, int | float) and math.isfinite(mpp) and mpp > 0):
        raise ModelError(f"{path}: metadata mpp must be a positive number, got {mpp!r}")
    model = Detector(widths, neck)
    try:
        model.load_state_dict(state)
    except (RuntimeError, TypeError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ModelError(
            f"{path}: not a detector checkpoint of its metadata's arch ({first})"
        ) from None
    model.eval()
    return model, meta


def backbone_fingerprint(model: Detector) -> str:
    """A short hash of the backbone's weights and statistics: what a DAN trained on it reads
    (``detector_backbone`` in the DAN's metadata)."""
    h = hashlib.sha256()
    for name, t in sorted(model.backbone.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]
