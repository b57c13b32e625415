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

Symmetry averaging: ``ddqn:NAME@8`` averages the Q-values over the 8 flips and transposes
of the state (``@4``: the flips only, ``@1``: none); a bare ``ddqn:NAME`` uses the count
in the model's metadata (``"symmetries"``, default 1).
"""

from __future__ import annotations

import json
import pickle
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from models.errors import ModelError
from models.registry import WEIGHTS_DIR, resolve, shipped_models  # noqa: F401 - re-exported
from world.core import CoverageBatch, WorldError
from world.observation import (
    SYMMETRIES,
    SYMMETRY_COUNTS,
    ObservationSpec,
    observe_symmetric,
    symmetric_actions,
)

VARIANTS: tuple[str, ...] = ("avg", "maxpool", "none")


@dataclass(frozen=True)
class NetConfig:
    """Architecture and observation of one Q-network.

    ``rows`` x ``cols`` is the grid the network was built for; with ``extent`` set it
    serves every grid up to ``extent`` x ``extent`` instead.
    """

    rows: int
    cols: int
    variant: str = "avg"
    k: int = 2
    local_size: int = 5
    extent: int | None = None
    turn_channel: bool = False
    width: int = 32
    global_width: int = 16
    hidden: int = 256
    dueling: bool = True
    glimpse: int = 0
    scales: tuple[int, ...] = (3, 9)

    def __post_init__(self) -> None:
        object.__setattr__(self, "scales", tuple(self.scales))
        if self.glimpse and self.variant != "none":
            raise ModelError("glimpse maps are pooled already: use them with variant 'none'")
        if self.variant not in VARIANTS:
            raise ModelError(
                f"unknown network variant {self.variant!r}; choose one of {', '.join(VARIANTS)}"
            )
        if self.k < 1:
            raise ModelError(f"downsample factor k must be >= 1, got {self.k}")
        try:
            _ = self.obs_spec  # validates the observation settings
        except WorldError as exc:
            raise ModelError(str(exc)) from None

    @property
    def obs_spec(self) -> ObservationSpec:
        """The observation this network reads (only ``avg`` downsamples the input)."""
        return ObservationSpec(
            local_size=self.local_size,
            downsample=self.k if self.variant == "avg" else 1,
            extent=self.extent,
            turn_channel=self.turn_channel,
            glimpse=self.glimpse,
            scales=self.scales,
        )

    @property
    def canvas(self) -> tuple[int, int]:
        """The grid size that fixes the input shapes (extent x extent when set)."""
        return (self.extent, self.extent) if self.extent is not None else (self.rows, self.cols)

    def serves(self, rows: int, cols: int) -> bool:
        """Whether a rows x cols grid fits this network's input."""
        if self.extent is not None:
            return rows <= self.extent and cols <= self.extent
        return (rows, cols) == (self.rows, self.cols)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NetConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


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


class DDQNPolicy:
    """Greedy policy of a trained Q-network, for agent ``batch.turn`` in every episode.

    ``symmetries`` > 1 averages the Q-values over that many symmetric copies of the state
    (:data:`~world.observation.SYMMETRIES`; 8 transposes the grid, so serves a
    non-square grid only with an ``extent``). Works on any state the rules allow
    (finished episodes get an arbitrary action), so the live planner may call it on a
    one-episode batch built from the shared map.
    """

    def __init__(
        self, net: QNet, name: str = "ddqn", device: str | torch.device = "cpu", symmetries: int = 1
    ) -> None:
        if symmetries not in SYMMETRY_COUNTS:
            raise ModelError(
                f"symmetry count must be one of {', '.join(map(str, SYMMETRY_COUNTS))}, got {symmetries}"
            )
        self.symmetries = symmetries
        self.name = name if symmetries == 1 else f"{name}@{symmetries}"
        self.cfg = net.cfg
        self.obs_spec = net.cfg.obs_spec
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self._actions = np.stack([symmetric_actions(s) for s in SYMMETRIES[:symmetries]])

    def reset(self, batch: CoverageBatch) -> None:
        """Check that the batch's grid fits the network (the policy keeps no episode state)."""
        self.check_grid(batch.spec.rows, batch.spec.cols)

    def check_grid(self, rows: int, cols: int) -> None:
        """ModelError unless the network serves a ``rows`` x ``cols`` grid."""
        if not self.cfg.serves(rows, cols):
            served = (
                f"grids up to {self.cfg.extent} x {self.cfg.extent}"
                if self.cfg.extent is not None
                else f"{self.cfg.rows} x {self.cfg.cols} grids only"
            )
            raise ModelError(f"policy {self.name} serves {served}, not {rows} x {cols}")

    def q_values(self, batch: CoverageBatch) -> np.ndarray:
        """(B, 4) Q-values of the agent whose turn it is (averaged over the symmetries)."""
        local, glob = observe_symmetric(batch, self.obs_spec, self.symmetries)
        with torch.inference_mode():
            q = self.net(
                torch.from_numpy(local).to(self.device), torch.from_numpy(glob).to(self.device)
            )
        q = q.float().cpu().numpy().reshape(self.symmetries, batch.size, 4)
        # copy s's value of action a sits at the action that makes a's move in copy s
        return np.take_along_axis(q, self._actions[:, None, :], axis=2).mean(0)

    def act(self, batch: CoverageBatch) -> np.ndarray:
        """(B,) greedy actions (0..3) for agent ``batch.turn`` in every episode."""
        return self.q_values(batch).argmax(axis=1).astype(np.int64)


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


def load_metadata(name_or_path: str) -> dict[str, Any]:
    """The JSON metadata beside a model file ({} when there is none)."""
    meta = resolve(name_or_path).with_suffix(".json")
    return json.loads(meta.read_text()) if meta.is_file() else {}


def load_policy(
    name_or_path: str, device: str = "cpu", symmetries: int | None = None
) -> DDQNPolicy:
    """A shipped model by name (``10x10``, ``ddqn_10x10``, ``ddqn:10x10``) or a .pt path, as a
    Policy. A suffix ``@N`` (or ``symmetries``) sets the symmetry averaging; by default the
    model's metadata says (``"symmetries"``, else 1)."""
    base, sep, count = name_or_path.rpartition("@")
    if sep and count.isdigit():
        name_or_path, symmetries = base, int(count)
    net = load_net(name_or_path, device)
    if symmetries is None:
        symmetries = int(load_metadata(name_or_path).get("symmetries", 1))
    stem = resolve(name_or_path).stem
    return DDQNPolicy(
        net, name=f"ddqn:{stem.removeprefix('ddqn_')}", device=device, symmetries=symmetries
    )
