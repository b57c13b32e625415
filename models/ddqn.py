"""The paper's Double-DQN coverage policy (section IV-B/C): network, shipped weights, Policy.

Network (``QNet``): two convolutional branches, one for the agent's precise local window
and one for its centred global map, flattened, concatenated and passed through fully
connected layers to the four Q-values (up, down, left, right). The global branch comes in
the paper's three variants, chosen by name:

* ``avg``      the global map *input* is averaged over k x k blocks, stride k (the shared
               observation builder does it: ``ObservationSpec(downsample=k)``);
* ``maxpool``  full-resolution input, k x k max-pool (stride k) on the *output* of the first
               global conv layer;
* ``none``     full-resolution input, no downsampling.

The observation comes only from :mod:`world.observation`; ``NetConfig``
says which ``ObservationSpec`` a network reads. A network built with ``extent=E``
sees every grid up to E x E (the centred map is always 2E - 1 wide) and any number of
agents and points, since the maps hold counts. With ``glimpse=G`` the global branch reads
the observation builder's multi-scale glimpses (``scales``) instead of one global map.

``load_policy(name_or_path)`` returns a :class:`DDQNPolicy` (the shared Policy interface
of the baselines): ``reset(batch)`` then ``act(batch)`` gives greedy actions for agent
``batch.turn`` in every episode of a :class:`~world.core.CoverageBatch`.

The torch-free half (``NetConfig``, ``DDQNPolicy``, reading model files, the numpy forward
pass :class:`~models.ddqn_numpy.NumpyQNet`) lives in :mod:`models.ddqn_numpy` and is
re-exported here; the policy registry flies a DDQN on the CPU with it, so a companion
without perception never imports torch. This module is the torch network (training, GPU).

Symmetry averaging: ``ddqn:NAME@8`` averages the Q-values over the 8 flips and transposes
of the state (``@4``: the flips only, ``@1``: none); a bare ``ddqn:NAME`` uses the count
in the model's metadata (``"symmetries"``, default 1).
"""

from __future__ import annotations

import json
import pickle
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from torch import nn

from models.ddqn_numpy import (  # noqa: F401 - re-exported: the torch-free half of this module
    VARIANTS,
    DDQNPolicy,
    NetConfig,
    NumpyQNet,
    load_metadata,
    load_numpy_policy,
    policy_name,
    read_model_file,
    split_symmetries,
)
from models.errors import ModelError
from models.registry import WEIGHTS_DIR, resolve, shipped_models  # noqa: F401 - re-exported


def _conv(c_in: int, c_out: int) -> list[nn.Module]:
    return [nn.Conv2d(c_in, c_out, 3, padding=1), nn.ReLU()]


class QNet(nn.Module):
    """Local branch + global branch -> concatenation -> MLP -> 4 Q-values."""

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        (c, ls, _), (gc, gh, gw) = cfg.obs_spec.shapes(*cfg.canvas)
        w, gwd = cfg.width, cfg.global_width
        self.local = nn.Sequential(*_conv(c, w), *_conv(w, w), nn.Flatten())
        glob: list[nn.Module] = _conv(gc, gwd)
        if cfg.variant == "maxpool" and cfg.k > 1:
            glob.append(nn.MaxPool2d(cfg.k, cfg.k, ceil_mode=True))
            gh, gw = -(-gh // cfg.k), -(-gw // cfg.k)
        glob += [*_conv(gwd, gwd), nn.Flatten()]
        self.glob = nn.Sequential(*glob)
        n_in = w * ls * ls + gwd * gh * gw
        self.trunk = nn.Sequential(nn.Linear(n_in, cfg.hidden), nn.ReLU())
        self.adv = nn.Linear(cfg.hidden, 4)
        self.value = nn.Linear(cfg.hidden, 1) if cfg.dueling else None

    def forward(self, local: torch.Tensor, glob: torch.Tensor) -> torch.Tensor:
        h = self.trunk(torch.cat([self.local(local), self.glob(glob)], dim=1))
        adv = self.adv(h)
        if self.value is None:
            return adv
        return self.value(h) + adv - adv.mean(dim=1, keepdim=True)


def pick_device(name: str = "auto") -> torch.device:
    """``auto`` = the GPU when one is present, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(name)
    except RuntimeError as exc:
        raise ModelError(f"unknown device {name!r}") from exc


# ------------------------------------------------------------------------ files
def save_model(net: QNet, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
    """Write ``path`` (.pt: config + weights) and, with metadata, ``path`` .json beside it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in net.state_dict().items()}
    torch.save({"config": asdict(net.cfg), "state_dict": state}, path)
    if metadata is not None:
        meta = {"config": asdict(net.cfg), **metadata}
        path.with_suffix(".json").write_text(json.dumps(meta, indent=2, sort_keys=False) + "\n")
    return path


def load_net(name_or_path: str, device: str | torch.device = "cpu") -> QNet:
    """The Q-network stored in a model file (see :func:`resolve`)."""
    path = resolve(name_or_path)
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        net = QNet(NetConfig.from_dict(blob["config"]))
        net.load_state_dict(blob["state_dict"])
    except (
        pickle.UnpicklingError,
        RuntimeError,
        KeyError,
        TypeError,
        ValueError,
        OSError,
        EOFError,
    ) as exc:
        raise ModelError(f"{path} is not a DDQN model file: {exc}") from exc
    return net.to(device).eval()


def load_policy(
    name_or_path: str, device: str = "cpu", symmetries: int | None = None
) -> DDQNPolicy:
    """A shipped model by name (``10x10``, ``ddqn_10x10``, ``ddqn:10x10``) or a .pt path, as a
    Policy. A suffix ``@N`` (or ``symmetries``) sets the symmetry averaging; by default the
    model's metadata says (``"symmetries"``, else 1)."""
    name_or_path, symmetries = split_symmetries(name_or_path, symmetries)
    net = load_net(name_or_path, device)
    if symmetries is None:
        symmetries = int(load_metadata(name_or_path).get("symmetries", 1))
    return DDQNPolicy(net, name=policy_name(name_or_path), device=device, symmetries=symmetries)
