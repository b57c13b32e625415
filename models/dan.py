"""Deep Affinity Network (Sun et al., "Deep Affinity Network for Multiple Object Tracking",
TPAMI 2019), on the detector's backbone.

* Feature extractor: the detector backbone's maps at strides 4, 8 and 16 are sampled
  (bilinear) at each object's centre; each layer's vector is compressed by its own linear
  layer, the parts are concatenated and projected to ``feat_dim``.
* Affinity estimator: every pair (i, j) of objects of frame 1 and frame 2 is compared by
  a small MLP (1x1 convolutions over the N x M pair tensor in the paper) giving the
  N x M affinity logits. Deviation from the paper: the pair input is
  ``[|f1 - f2|, f1 * f2]`` instead of ``[f1, f2]``, which is symmetric and learns much
  faster on a CPU budget.
* The extra column (objects of frame 1 that leave) and the extra row (objects of frame 2
  that appear) hold one learned logit.
* Losses (paper section 4.3): forward (row softmax, with the extra column), backward
  (column softmax, with the extra row), consistency (L1 between the two on real pairs)
  and assemble (on the element-wise max of the two).

The DAN keeps the backbone frozen: it trains only the compression layers and the
estimator (models/perception_train.py), so the detector's accuracy is untouched and the
runtime needs one backbone pass per frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from models.detector import WEIGHTS_DIR, backbone_fingerprint, load_detector, read_checkpoint
from models.errors import ModelError


class DAN(nn.Module):
    """Feature compression + affinity estimator. ``channels``: backbone map channels."""

    def __init__(
        self,
        channels: tuple[int, ...] = (32, 64, 64),
        part_dim: int = 32,
        feat_dim: int = 64,
        hidden: int = 64,
    ) -> None:
        super().__init__()
        self.channels = tuple(channels)
        self.feat_dim = feat_dim
        self.compress = nn.ModuleList(nn.Linear(c, part_dim) for c in self.channels)
        self.project = nn.Linear(part_dim * len(self.channels), feat_dim)
        self.estimator = nn.Sequential(
            nn.Linear(2 * feat_dim, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden // 2),
            nn.ReLU(inplace=True),
            nn.Linear(hidden // 2, 1),
        )
        self.extra = nn.Parameter(torch.tensor(0.0))  # logit of "no match" (leave / appear)

    @staticmethod
    def sample(
        feature_maps: list[torch.Tensor], centres: torch.Tensor, size: tuple[int, int]
    ) -> torch.Tensor:
        """Raw features (N, sum(channels)) at ``centres`` (N, 2) in network-input pixels (u, v)
        of an input of ``size`` = (w, h), from maps of batch size 1."""
        w, h = size
        grid = torch.stack([centres[:, 0] / w * 2 - 1, centres[:, 1] / h * 2 - 1], dim=1)
        grid = grid.view(1, 1, -1, 2).to(feature_maps[0].dtype)
        parts = [
            F.grid_sample(fm, grid, mode="bilinear", align_corners=False)[0, :, 0].T
            for fm in feature_maps
        ]
        return torch.cat(parts, dim=1)

    def embed(self, raw: torch.Tensor) -> torch.Tensor:
        """Raw sampled features (N, sum(channels)) -> unit-norm appearance features (N, feat_dim)."""
        parts = torch.split(raw, list(self.channels), dim=1)
        z = torch.cat([F.relu(c(p)) for c, p in zip(self.compress, parts, strict=True)], dim=1)
        return F.normalize(self.project(z), dim=1)

    def affinity(self, f1: torch.Tensor, f2: torch.Tensor) -> torch.Tensor:
        """Affinity logits (N, M) between features f1 (N, D) and f2 (M, D)."""
        a = f1[:, None, :].expand(-1, f2.shape[0], -1)
        b = f2[None, :, :].expand(f1.shape[0], -1, -1)
        pair = torch.cat([(a - b).abs(), a * b], dim=-1)
        return self.estimator(pair).squeeze(-1)

    def extended(self, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Forward (N, M+1) row-softmax and backward (N+1, M) column-softmax probabilities."""
        n, m = logits.shape
        col = self.extra.expand(n, 1)
        row = self.extra.expand(1, m)
        a1 = torch.softmax(torch.cat([logits, col], dim=1), dim=1)
        a2 = torch.softmax(torch.cat([logits, row], dim=0), dim=0)
        return a1, a2


def match_matrix(ids1: np.ndarray, ids2: np.ndarray) -> np.ndarray:
    """The DAN target: (N+1, M+1) with 1 at matched pairs, frame-1 objects absent from
    frame 2 in the extra column, frame-2 objects absent from frame 1 in the extra row."""
    n, m = len(ids1), len(ids2)
    target = np.zeros((n + 1, m + 1), np.float32)
    pos2 = {int(v): j for j, v in enumerate(ids2)}
    seen = set()
    for i, v in enumerate(ids1):
        j = pos2.get(int(v))
        if j is None:
            target[i, m] = 1.0
        else:
            target[i, j] = 1.0
            seen.add(j)
    for j in range(m):
        if j not in seen:
            target[n, j] = 1.0
    return target


def dan_loss(
    model: DAN, f1: torch.Tensor, f2: torch.Tensor, target: torch.Tensor
) -> tuple[torch.Tensor, dict[str, float]]:
    """Forward, backward, consistency and assemble losses of one frame pair (DAN eq. 4-8).

    ``target`` is :func:`match_matrix` (N+1, M+1)."""
    n, m = f1.shape[0], f2.shape[0]
    a1, a2 = model.extended(model.affinity(f1, f2))
    eps = 1e-8
    l1 = target[:n, :]  # rows of frame-1 objects, with the extra column
    l2 = target[:, :m]  # columns of frame-2 objects, with the extra row
    l3 = target[:n, :m]  # real matches only
    forward = -(l1 * torch.log(a1 + eps)).sum() / l1.sum().clamp(min=1.0)
    backward = -(l2 * torch.log(a2 + eps)).sum() / l2.sum().clamp(min=1.0)
    consistency = (a1[:, :m] - a2[:n, :]).abs().mean() if n and m else a1.sum() * 0
    assemble = -(l3 * torch.log(torch.maximum(a1[:, :m], a2[:n, :]) + eps)).sum() / l3.sum().clamp(
        min=1.0
    )
    total = (forward + backward + assemble) / 3 + consistency
    return total, {
        "forward": forward.item(),
        "backward": backward.item(),
        "consistency": consistency.item(),
        "assemble": assemble.item(),
    }


def load_dan(path: str | Path | None = None) -> tuple[DAN, dict]:
    """Load the DAN head (default: the shipped models/weights/dan.pt) in eval mode; a file
    that is not DAN weights of its metadata's architecture is one ModelError line."""
    path = Path(path) if path else WEIGHTS_DIR / "dan.pt"
    state, meta = read_checkpoint(path, "DAN")
    try:
        a = meta["arch"]
        model = DAN(tuple(int(c) for c in a["channels"]), a["part_dim"], a["feat_dim"], a["hidden"])
    except (KeyError, TypeError, ValueError):
        raise ModelError(
            f"{path}: not a DAN checkpoint (its metadata has no arch.channels, part_dim, "
            "feat_dim and hidden)"
        ) from None
    try:
        model.load_state_dict(state)
    except (RuntimeError, TypeError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ModelError(f"{path}: not a DAN checkpoint of its metadata's arch ({first})") from None
    model.eval()
    return model, meta


def check_dan_detector(dan_meta: dict, dan_path: str | Path, detector, detector_path: str | Path):
    """ModelError unless the DAN was trained on this detector's backbone (its features are
    the backbone's: a DAN on another backbone would track on meaningless features).

    The DAN's metadata says which: ``detector_backbone`` (``backbone_fingerprint``), else
    the ``detector`` weights file it names, when that file is still there."""
    channels = tuple(detector.backbone.channels)
    if tuple(dan_meta["arch"]["channels"]) != channels:
        raise ModelError(
            f"{dan_path}: DAN for backbone channels {tuple(dan_meta['arch']['channels'])}, "
            f"detector {detector_path} has {channels}: retrain it "
            f"(swarm-companion train dan --detector {detector_path})"
        )
    mine = backbone_fingerprint(detector)
    theirs = dan_meta.get("detector_backbone")
    named = dan_meta.get("detector")
    if theirs is None and named:
        p = Path(named)
        if p.is_file():
            if p.resolve() == Path(detector_path).resolve():
                return
            try:
                theirs = backbone_fingerprint(load_detector(p)[0])
            except ModelError:
                theirs = None
    if theirs is None:
        raise ModelError(
            f"{dan_path}: cannot tell which detector this DAN was trained on (its metadata has "
            f"no detector_backbone and names {named or 'no'} detector file that is here): "
            f"retrain it (swarm-companion train dan --detector {detector_path})"
        )
    if theirs != mine:
        raise ModelError(
            f"{dan_path}: DAN trained on another detector backbone ({named or theirs}), not "
            f"{detector_path}'s: retrain it (swarm-companion train dan --detector {detector_path})"
        )
