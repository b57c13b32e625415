"""Per-agent observations of paper IV-B: a precise local window and a global map, both
centred on the agent and zero-padded past the grid edge.

Channel layout (the same for both maps, float32, shape (C, H, W)):

  0 ``others``     number of *other* agents in the cell (the observer itself is not drawn;
                   it is always at the centre)
  1 ``unvisited``  number of not yet visited interest points in the cell
  2 ``blocked``    1 where the cell is off the grid or a no-go cell, else 0
  3 ``pending``    (only with ``turn_channel=True``) other agents that have not yet moved
                   in the current time step

Global map: the centred view of extent E x E' where E = 2 * rows - 1 and E' = 2 * cols - 1
(or 2 * extent - 1 for a fixed ``extent``, so one network serves every grid up to that
size), which shows the whole grid from any cell. With ``downsample=k > 1`` it is averaged
over k x k blocks with stride k (paper: 2 x 2); it is first padded on the far side to a
multiple of k, as blocked cells. The observer sits at index (E - 1) // 2 before pooling.

Local window: the central ``local_size`` x ``local_size`` crop of the full-resolution
global map (``local_size`` odd).

Glimpses (``glimpse=G > 0``, for one network that serves large grids and swarms): instead
of one global map, a stack of G x G maps, one per odd ``scale`` s: the centred (s G) x (s G)
region summed over s x s blocks (counts stay counts; ``blocked`` becomes the blocked
fraction). Resolution falls with distance, as in a glimpse sensor, so a near point is
seen exactly by the local window, a farther one to within s cells, and the input size
does not depend on the grid: ``(C * len(scales), G, G)``.

Symmetries: the rules do not change when the grid is flipped or transposed (the 8
symmetries of a square, :data:`SYMMETRIES`), so a policy may average its action values
over the symmetric copies of a state (:func:`observe_symmetric`, :func:`symmetric_actions`):
test-time augmentation, which a network trained on random instances allows as is.

This module is the only observation code: training, evaluation and the live planner
call :func:`observe` (or :meth:`ObservationSpec.build`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from world.core import DELTAS, CoverageBatch, WorldError

CHANNELS: tuple[str, ...] = ("others", "unvisited", "blocked")
TURN_CHANNEL = "pending"


@dataclass(frozen=True)
class ObservationSpec:
    local_size: int = 5
    downsample: int = 1
    extent: int | None = None
    turn_channel: bool = False
    glimpse: int = 0
    scales: tuple[int, ...] = (3, 9)

    def __post_init__(self) -> None:
        object.__setattr__(self, "scales", tuple(int(s) for s in self.scales))
        if self.glimpse:
            if self.glimpse < 0 or self.glimpse % 2 == 0:
                raise WorldError(f"glimpse must be a positive odd number, got {self.glimpse}")
            if not self.scales or any(s < 1 or s % 2 == 0 for s in self.scales):
                raise WorldError(f"glimpse scales must be positive odd numbers, got {self.scales}")
            if self.downsample != 1:
                raise WorldError("glimpses are pooled already: use downsample=1 with them")
        if self.local_size < 1 or self.local_size % 2 == 0:
            raise WorldError(f"local_size must be a positive odd number, got {self.local_size}")
        if self.downsample < 1:
            raise WorldError(f"downsample must be >= 1, got {self.downsample}")
        if self.extent is not None and self.extent < 1:
            raise WorldError(f"extent must be >= 1, got {self.extent}")

    @property
    def channels(self) -> tuple[str, ...]:
        return CHANNELS + ((TURN_CHANNEL,) if self.turn_channel else ())

    def window(self, rows: int, cols: int) -> tuple[int, int]:
        """Full-resolution size of the centred global map for a rows x cols grid."""
        if self.extent is not None:
            if rows > self.extent or cols > self.extent:
                raise WorldError(
                    f"grid {rows} x {cols} exceeds the observation extent {self.extent}"
                )
            return 2 * self.extent - 1, 2 * self.extent - 1
        return 2 * rows - 1, 2 * cols - 1

    def shapes(self, rows: int, cols: int) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
        """((C, L, L), (C, Hg, Wg)) of the local and global maps."""
        h, w = self.window(rows, cols)
        k = self.downsample
        c = len(self.channels)
        if self.glimpse:
            return (c, self.local_size, self.local_size), (
                c * len(self.scales),
                self.glimpse,
                self.glimpse,
            )
        return (c, self.local_size, self.local_size), (c, -(-h // k), -(-w // k))

    def build(
        self,
        rows: int,
        cols: int,
        agents: np.ndarray,
        points: np.ndarray,
        visited: np.ndarray,
        observer: int | np.ndarray,
        blocked: np.ndarray | None = None,
        moved: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Observations of one agent per episode.

        agents (B, A, 2), points (B, P, 2), visited (B, P), observer: agent index (int or
        (B,)), blocked (rows, cols), (B, rows, cols) or None, moved (A,) or (B, A) bool
        (turn channel).
        Returns local (B, C, L, L) and global (B, C, Hg, Wg), float32.
        """
        agents = np.asarray(agents, dtype=np.int64)
        points = np.asarray(points, dtype=np.int64)
        b, n_agents = agents.shape[:2]
        obs_idx = np.broadcast_to(np.asarray(observer, dtype=np.int64), (b,))
        h, w = self.window(rows, cols)
        off_r, off_c = (h - 1) // 2, (w - 1) // 2  # the grid's offset on the canvas
        n_ch = len(self.channels)
        canvas = np.zeros((b, n_ch, rows + 2 * off_r, cols + 2 * off_c), dtype=np.float32)
        bi = np.arange(b)

        # others: all agents, minus the observer itself
        _count(canvas, (bi[:, None], 0, agents[..., 0] + off_r, agents[..., 1] + off_c))
        me = agents[bi, obs_idx]
        canvas[bi, 0, me[:, 0] + off_r, me[:, 1] + off_c] -= 1.0
        # unvisited points
        pb, pp = np.nonzero(~np.asarray(visited, dtype=bool))
        _count(canvas, (pb, 1, points[pb, pp, 0] + off_r, points[pb, pp, 1] + off_c))
        # blocked: everything off the grid, plus no-go cells
        canvas[:, 2] = 1.0
        canvas[:, 2, off_r : off_r + rows, off_c : off_c + cols] = (
            0.0 if blocked is None else blocked
        )
        if self.turn_channel:
            pending = ~np.broadcast_to(
                np.zeros(n_agents, bool) if moved is None else np.asarray(moved, bool),
                (b, n_agents),
            )
            pending = pending & (np.arange(n_agents)[None, :] != obs_idx[:, None])
            ab, aa = np.nonzero(pending)
            _count(canvas, (ab, 3, agents[ab, aa, 0] + off_r, agents[ab, aa, 1] + off_c))

        views = sliding_window_view(canvas, (h, w), axis=(2, 3))  # (B, C, rows, cols, h, w)
        full = views[bi, :, me[:, 0], me[:, 1]]  # (B, C, h, w), centred on the observer
        half = self.local_size // 2
        cr, cc = (h - 1) // 2, (w - 1) // 2
        local = _crop(full, cr - half, cc - half, self.local_size)
        if self.glimpse:
            return local, self._glimpses(full, cr, cc)
        return local, self._downsample(full)

    def _glimpses(self, full: np.ndarray, cr: int, cc: int) -> np.ndarray:
        # block sums as (g x h) @ map @ (w x g) with 0/1 block matrices; the part of a block
        # past the map counts as blocked (exact: every value is a small integer count)
        h, w = full.shape[2:]
        out = []
        for s in self.scales:
            rows, cols = _blocks(h, cr, s, self.glimpse), _blocks(w, cc, s, self.glimpse)
            pooled = rows @ full @ cols.T
            outside = s * s - rows.sum(1)[:, None] * cols.sum(1)[None, :]
            pooled[:, 2] = (pooled[:, 2] + outside) / (s * s)
            out.append(pooled)
        return np.concatenate(out, axis=1)

    def _downsample(self, full: np.ndarray) -> np.ndarray:
        k = self.downsample
        if k == 1:
            return np.ascontiguousarray(full)
        b, c, h, w = full.shape
        hp, wp = -(-h // k) * k, -(-w // k) * k
        padded = (
            np.ones((b, c, hp, wp), dtype=np.float32) * (np.arange(c) == 2)[None, :, None, None]
        )
        padded[:, :, :h, :w] = full
        out = np.zeros((b, c, hp // k, wp // k), dtype=np.float32)
        for i in range(k):  # summing k x k strided views beats reshape(...).mean() by ~10x
            for j in range(k):
                out += padded[:, :, i::k, j::k]
        return out / np.float32(k * k)


@functools.lru_cache(maxsize=64)
def _blocks(n: int, centre: int, s: int, g: int) -> np.ndarray:
    """(g, n) float32 0/1: which of n map cells fall in each of g blocks of s cells, the
    middle block centred on ``centre``."""
    edges = centre - s * g // 2 + s * np.arange(g + 1)
    cells = np.arange(n)
    m = ((cells >= edges[:-1, None]) & (cells < edges[1:, None])).astype(np.float32)
    m.setflags(write=False)  # shared by every call (cached)
    return m


def _count(canvas: np.ndarray, index: tuple[Any, ...]) -> None:
    """``canvas[index] += 1`` with repeated cells counted once each (np.add.at)."""
    # numpy's stubs type ufunc.at's index as one array, not the tuple of arrays it accepts
    np.add.at(canvas, index, 1.0)  # type: ignore[arg-type]


def _crop(full: np.ndarray, r0: int, c0: int, size: int) -> np.ndarray:
    """A size x size crop starting at (r0, c0); parts past the map are blocked padding."""
    b, c, h, w = full.shape
    out = np.zeros((b, c, size, size), dtype=np.float32)
    out[:, 2] = 1.0
    rs, cs = max(r0, 0), max(c0, 0)
    re, ce = min(r0 + size, h), min(c0 + size, w)
    out[:, :, rs - r0 : re - r0, cs - c0 : ce - c0] = full[:, :, rs:re, cs:ce]
    return out


def observe(
    batch: CoverageBatch, spec: ObservationSpec, observer: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Observations of ``observer`` (default: the agent whose turn it is) in every episode."""
    who = batch.turn if observer is None else observer
    return spec.build(
        batch.spec.rows,
        batch.spec.cols,
        batch.agents,
        batch.points,
        batch.visited,
        who,
        batch.blocked,
        batch.moved_mask(),
    )


# ------------------------------------------------------------------ symmetries
#: The 8 symmetries of a grid as (transpose, flip rows, flip cols): flips first, then the
#: transpose. The first four keep a rows x cols grid's shape; the last four swap it.
SYMMETRIES: tuple[tuple[bool, bool, bool], ...] = tuple(
    (t, fr, fc) for t in (False, True) for fr in (False, True) for fc in (False, True)
)
#: The counts of SYMMETRIES' leading entries that form a group (none, a flip, the flips, all).
SYMMETRY_COUNTS: tuple[int, ...] = (1, 2, 4, 8)


def transform_cells(
    cells: np.ndarray, rows: int, cols: int, sym: tuple[bool, bool, bool]
) -> np.ndarray:
    """Cells (..., 2) of a rows x cols grid, moved by the symmetry ``sym``."""
    t, fr, fc = sym
    r = rows - 1 - cells[..., 0] if fr else cells[..., 0]
    c = cols - 1 - cells[..., 1] if fc else cells[..., 1]
    return np.stack((c, r) if t else (r, c), axis=-1)


def _transform_maps(maps: np.ndarray, sym: tuple[bool, bool, bool]) -> np.ndarray:
    """Observer-centred maps (B, C, H, W) as seen in the grid moved by ``sym`` (as
    :func:`transform_cells` moves cells: the flips, then the transpose)."""
    t, fr, fc = sym
    maps = maps[:, :, ::-1] if fr else maps
    maps = maps[:, :, :, ::-1] if fc else maps
    return maps.transpose(0, 1, 3, 2) if t else maps


def symmetric_actions(sym: tuple[bool, bool, bool]) -> np.ndarray:
    """(4,): for each action, the action that makes the same move in the transformed grid
    (read off a 3 x 3 grid, whose centre every symmetry keeps)."""
    moved = transform_cells(1 + DELTAS, 3, 3, sym) - 1
    return (moved[:, None, :] == DELTAS[None, :, :]).all(-1).argmax(1)


def observe_symmetric(
    batch: CoverageBatch, spec: ObservationSpec, count: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Observations of the agent whose turn it is in the first ``count`` symmetric copies
    of every episode, stacked symmetry-major: local (count * B, ...), global likewise.

    ``count`` > 4 transposes the grid: a rows != cols grid then needs an ``extent``.
    """
    if not 1 <= count <= len(SYMMETRIES):
        raise WorldError(f"symmetry count must be 1..{len(SYMMETRIES)}, got {count}")
    if count == 1:
        return observe(batch, spec)  # the identity: no copies to make
    rows, cols = batch.spec.rows, batch.spec.cols
    if count > 4 and rows != cols and spec.extent is None:
        raise WorldError(
            f"{count} symmetries transpose the {rows} x {cols} grid: that needs an observation extent"
        )
    if spec.downsample == 1:
        # the maps are centred on the observer (odd sizes) and every block of a glimpse
        # or crop is centred too, so a copy's maps are the identity's maps flipped and
        # transposed, exactly (every value is a count, or the same count over s * s):
        # one build instead of one per grid shape
        local, glob = observe(batch, spec)
        first = SYMMETRIES[:count]
        return (
            np.concatenate([_transform_maps(local, sym) for sym in first]),
            np.concatenate([_transform_maps(glob, sym) for sym in first]),
        )
    # pooled maps (downsample > 1) are padded on the far side: not symmetric, built per copy
    parts = []
    for transposed in (False, True):  # one build per grid shape, its copies as one batch
        syms = [sym for sym in SYMMETRIES[:count] if sym[0] == transposed]
        if not syms:
            continue
        shape = (cols, rows) if transposed else (rows, cols)
        blocked: np.ndarray | None = None
        if batch.blocked is not None:  # per copy: (copies * B, *shape)
            copies = np.zeros((len(syms), batch.size, *shape), bool)
            no_go = np.argwhere(batch.blocked)
            for i, sym in enumerate(syms):
                cells = transform_cells(no_go, rows, cols, sym)
                copies[i, :, cells[:, 0], cells[:, 1]] = True
            blocked = copies.reshape(-1, *shape)
        parts.append(
            spec.build(
                *shape,
                np.concatenate([transform_cells(batch.agents, rows, cols, sym) for sym in syms]),
                np.concatenate([transform_cells(batch.points, rows, cols, sym) for sym in syms]),
                np.tile(batch.visited, (len(syms), 1)),
                batch.turn,
                blocked,
                batch.moved_mask(),
            )
        )
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
