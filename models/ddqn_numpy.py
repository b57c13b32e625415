"""The DDQN policy without torch: its network config, model files and a numpy forward pass.

A companion that only flies a trained policy needs no deep-learning framework: this module
reads the shipped ``.pt`` files itself (a ``.pt`` is a zip of one pickle, ``data.pkl``, and
one raw little-endian buffer per tensor, ``data/<key>``; the pickle is read with a
restricted unpickler that knows only the few names a saved state dict uses, as torch's
``weights_only`` loader does) and evaluates :class:`~models.ddqn.QNet` with numpy
(:class:`NumpyQNet`: 3x3 convolutions as one matrix product each, ReLU, max-pool,
linear layers, the dueling head), the same function in float32 (tests/policy/
test_ddqn_inference.py checks it against torch on many observations).

:class:`DDQNPolicy` runs either network: a :class:`NumpyQNet` (what the policy registry
builds on the CPU) or a torch ``QNet`` (training, a GPU). Torch is imported only for the
latter; :mod:`models.ddqn` (the torch network, training files) re-exports everything here.
"""

from __future__ import annotations

import json
import pickle
import zipfile
from collections import OrderedDict
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from models.errors import ModelError
from models.registry import resolve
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


# ------------------------------------------------------------------ model files
_STORAGE_DTYPES = {
    "FloatStorage": np.float32,
    "DoubleStorage": np.float64,
    "HalfStorage": np.float16,
    "LongStorage": np.int64,
    "IntStorage": np.int32,
    "ShortStorage": np.int16,
    "CharStorage": np.int8,
    "ByteStorage": np.uint8,
    "BoolStorage": np.bool_,
}


class _Storage:
    def __init__(self, dtype: type) -> None:
        self.dtype = dtype


def _rebuild_tensor(storage, offset, size, stride, *_):
    """A tensor from its storage (a flat array), offset, shape and strides (in elements)."""
    flat = storage
    item = flat.itemsize
    return np.lib.stride_tricks.as_strided(
        flat[offset:], shape=tuple(size), strides=tuple(s * item for s in stride)
    ).copy()


class _Unpickler(pickle.Unpickler):
    """Only what a saved state dict holds: dicts, tensors and their typed storages."""

    def __init__(self, file, archive: zipfile.ZipFile, root: str) -> None:
        super().__init__(file)
        self.archive, self.root = archive, root

    def find_class(self, module: str, name: str):
        if (module, name) == ("collections", "OrderedDict"):
            return OrderedDict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor
        if module == "torch" and name in _STORAGE_DTYPES:
            return _Storage(_STORAGE_DTYPES[name])
        raise pickle.UnpicklingError(f"unsupported object in a model file: {module}.{name}")

    def persistent_load(self, pid):
        kind, storage, key, _location, numel = pid
        if kind != "storage" or not isinstance(storage, _Storage):
            raise pickle.UnpicklingError(f"unsupported storage {pid!r}")
        raw = self.archive.read(f"{self.root}/data/{key}")
        arr = np.frombuffer(raw, dtype=np.dtype(storage.dtype).newbyteorder("<"))
        if arr.size != numel:
            raise pickle.UnpicklingError(f"storage {key}: {arr.size} values, expected {numel}")
        return arr


def read_model_file(path: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(config, state dict as float32 arrays) of a model file written by
    :func:`models.ddqn.save_model`, read without torch; ModelError if it is not one."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            pkl = next(n for n in archive.namelist() if n.endswith("/data.pkl"))
            root = pkl.rsplit("/", 1)[0]
            if archive.read(f"{root}/byteorder").strip() not in (b"little", b""):
                raise pickle.UnpicklingError("big-endian tensors")
            with archive.open(pkl) as f:
                blob = _Unpickler(f, archive, root).load()
        config, state = blob["config"], blob["state_dict"]
        state = {k: np.asarray(v, dtype=np.float32) for k, v in state.items()}
    except (
        pickle.UnpicklingError,
        zipfile.BadZipFile,
        StopIteration,
        KeyError,
        TypeError,
        ValueError,
        AttributeError,
        OSError,
        EOFError,
    ) as exc:
        raise ModelError(f"{path} is not a DDQN model file: {exc}") from None
    if not isinstance(config, dict):
        raise ModelError(f"{path} is not a DDQN model file: no config")
    return config, state


def load_metadata(name_or_path: str) -> dict[str, Any]:
    """The JSON metadata beside a model file ({} when there is none)."""
    meta = resolve(name_or_path).with_suffix(".json")
    return json.loads(meta.read_text()) if meta.is_file() else {}


# ------------------------------------------------------------------ the network
def _conv3x3_relu(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """ReLU(conv2d(x, w, b, padding=1)) for x (B, C, H, W), w (O, C, 3, 3): the nine shifted
    copies of the zero-padded input side by side (C x 9 rows, as w's layout), one matmul."""
    bsz, c, h, wd = x.shape
    padded = np.zeros((bsz, c, h + 2, wd + 2), dtype=np.float32)
    padded[:, :, 1:-1, 1:-1] = x
    cols = np.empty((bsz, c, 9, h, wd), dtype=np.float32)
    for i in range(3):
        for j in range(3):
            cols[:, :, 3 * i + j] = padded[:, :, i : i + h, j : j + wd]
    out = w.reshape(w.shape[0], -1) @ cols.reshape(bsz, c * 9, h * wd)  # (B, O, H W)
    out += b[:, None]
    return np.maximum(out, 0.0, out=out).reshape(bsz, -1, h, wd)


def _maxpool(x: np.ndarray, k: int) -> np.ndarray:
    """k x k max-pool, stride k, ceil mode (a partial last window is pooled too)."""
    bsz, c, h, w = x.shape
    hp, wp = -(-h // k), -(-w // k)
    padded = np.full((bsz, c, hp * k, wp * k), -np.inf, dtype=x.dtype)
    padded[:, :, :h, :w] = x
    return padded.reshape(bsz, c, hp, k, wp, k).max(axis=(3, 5))


class NumpyQNet:
    """:class:`models.ddqn.QNet`'s forward pass in numpy, from its state dict."""

    def __init__(self, cfg: NetConfig, state: dict[str, np.ndarray]) -> None:
        self.cfg = cfg
        self.pool = cfg.k if cfg.variant == "maxpool" and cfg.k > 1 else 0
        # the global branch's second conv follows the pool in the torch Sequential
        g2 = 3 if self.pool else 2
        names = {
            "l1": "local.0",
            "l2": "local.2",
            "g1": "glob.0",
            "g2": f"glob.{g2}",
            "fc": "trunk.0",
            "adv": "adv",
        }
        if cfg.dueling:
            names["value"] = "value"
        try:
            self.p = {
                k: (state[f"{n}.weight"].astype(np.float32), state[f"{n}.bias"].astype(np.float32))
                for k, n in names.items()
            }
        except KeyError as exc:
            raise ModelError(f"the model's weights lack {exc.args[0]}") from None
        expect = {f"{n}.{s}" for n in names.values() for s in ("weight", "bias")}
        if set(state) != expect:
            raise ModelError(
                f"the model's weights do not match its config: unexpected {sorted(set(state) - expect)}"
            )

    def __call__(self, local: np.ndarray, glob: np.ndarray) -> np.ndarray:
        """(B, 4) Q-values of (B, C, L, L) local and (B, C', H, W) global maps."""
        p = self.p
        x = _conv3x3_relu(np.asarray(local, np.float32), *p["l1"])
        x = _conv3x3_relu(x, *p["l2"]).reshape(len(x), -1)
        g = _conv3x3_relu(np.asarray(glob, np.float32), *p["g1"])
        if self.pool:
            g = _maxpool(g, self.pool)
        g = _conv3x3_relu(g, *p["g2"]).reshape(len(g), -1)
        w, b = p["fc"]
        h = np.maximum(np.concatenate([x, g], axis=1) @ w.T + b, 0.0)
        w, b = p["adv"]
        adv = h @ w.T + b
        if not self.cfg.dueling:
            return adv
        w, b = p["value"]
        return (h @ w.T + b) + adv - adv.mean(axis=1, keepdims=True)


def load_numpy_net(name_or_path: str) -> NumpyQNet:
    """The Q-network of a model file (see :func:`models.registry.resolve`), without torch."""
    path = resolve(name_or_path)
    config, state = read_model_file(path)
    try:
        return NumpyQNet(NetConfig.from_dict(config), state)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{path} is not a DDQN model file: {exc}") from None


# ------------------------------------------------------------------ the policy
class DDQNPolicy:
    """Greedy policy of a trained Q-network, for agent ``batch.turn`` in every episode.

    ``net`` is a :class:`NumpyQNet` or a torch :class:`models.ddqn.QNet` (then on
    ``device``). ``symmetries`` > 1 averages the Q-values over that many symmetric copies
    of the state (:data:`~world.observation.SYMMETRIES`; 8 transposes the grid, so serves a
    non-square grid only with an ``extent``). Works on any state the rules allow
    (finished episodes get an arbitrary action), so the live planner may call it on a
    one-episode batch built from the shared map.
    """

    def __init__(self, net, name: str = "ddqn", device: Any = "cpu", symmetries: int = 1) -> None:
        if symmetries not in SYMMETRY_COUNTS:
            raise ModelError(
                f"symmetry count must be one of {', '.join(map(str, SYMMETRY_COUNTS))}, got {symmetries}"
            )
        self.symmetries = symmetries
        self.name = name if symmetries == 1 else f"{name}@{symmetries}"
        self.cfg = net.cfg
        self.obs_spec = net.cfg.obs_spec
        self.net: Any  # a NumpyQNet, or a torch QNet on self.device
        if isinstance(net, NumpyQNet):
            self.device = None
            self.net = net
        else:
            import torch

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

    def _forward(self, local: np.ndarray, glob: np.ndarray) -> np.ndarray:
        if self.device is None:
            return self.net(local, glob)
        import torch

        with torch.inference_mode():
            q = self.net(
                torch.from_numpy(local).to(self.device), torch.from_numpy(glob).to(self.device)
            )
        return q.float().cpu().numpy()

    def q_values(self, batch: CoverageBatch) -> np.ndarray:
        """(B, 4) Q-values of the agent whose turn it is (averaged over the symmetries)."""
        local, glob = observe_symmetric(batch, self.obs_spec, self.symmetries)
        q = self._forward(local, glob).reshape(self.symmetries, batch.size, 4)
        # copy s's value of action a sits at the action that makes a's move in copy s
        return np.take_along_axis(q, self._actions[:, None, :], axis=2).mean(0)

    def act(self, batch: CoverageBatch) -> np.ndarray:
        """(B,) greedy actions (0..3) for agent ``batch.turn`` in every episode."""
        return self.q_values(batch).argmax(axis=1).astype(np.int64)


def split_symmetries(name_or_path: str, symmetries: int | None) -> tuple[str, int | None]:
    """``NAME@N`` -> (NAME, N); otherwise (name, symmetries)."""
    base, sep, count = name_or_path.rpartition("@")
    if sep and count.isdigit():
        return base, int(count)
    return name_or_path, symmetries


def policy_name(name_or_path: str) -> str:
    return f"ddqn:{resolve(name_or_path).stem.removeprefix('ddqn_')}"


def load_numpy_policy(name_or_path: str, symmetries: int | None = None) -> DDQNPolicy:
    """A shipped model by name or a .pt path, as a torch-free Policy (see
    :func:`models.ddqn.load_policy` for the names and the symmetry count)."""
    name_or_path, symmetries = split_symmetries(name_or_path, symmetries)
    net = load_numpy_net(name_or_path)
    if symmetries is None:
        symmetries = int(load_metadata(name_or_path).get("symmetries", 1))
    return DDQNPolicy(net, name=policy_name(name_or_path), symmetries=symmetries)
