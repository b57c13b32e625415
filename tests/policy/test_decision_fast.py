"""The fast decision path (issue 16) computes what the plain one did: the symmetric copies
of an observation as flips of one build, the numpy network's batched convolutions."""

import numpy as np
import pytest

from world.core import CoverageBatch, WorldSpec
from world.observation import (
    SYMMETRIES,
    ObservationSpec,
    observe_symmetric,
    transform_cells,
)


def reference_copies(batch: CoverageBatch, spec: ObservationSpec, count: int):
    """Each symmetric copy built from its own transformed episode (the definition)."""
    rows, cols = batch.spec.rows, batch.spec.cols
    local, glob = [], []
    for sym in SYMMETRIES[:count]:
        shape = (cols, rows) if sym[0] else (rows, cols)
        blocked = None
        if batch.blocked is not None:
            blocked = np.zeros(shape, bool)
            cells = transform_cells(np.argwhere(batch.blocked), rows, cols, sym)
            blocked[cells[:, 0], cells[:, 1]] = True
        lo, gl = spec.build(
            *shape,
            transform_cells(batch.agents, rows, cols, sym),
            transform_cells(batch.points, rows, cols, sym),
            batch.visited,
            batch.turn,
            blocked,
            batch.moved_mask(),
        )
        local.append(lo)
        glob.append(gl)
    return np.concatenate(local), np.concatenate(glob)


def random_batch(rows, cols, agents, points, episodes, seed, nogo=True):
    rng = np.random.default_rng(seed)
    blocked = None
    if nogo:
        blocked = np.zeros((rows, cols), bool)
        blocked[rng.integers(0, rows, 3), rng.integers(0, cols, 3)] = True
    spec = WorldSpec(rows, cols, agents, points)
    b = CoverageBatch.random(spec, episodes, rng, blocked)
    b.visited[:, 0] = True  # a visited point must vanish from every copy
    b.agents[:, 1] = b.agents[:, 0]  # two drones in one cell count twice
    b.turn = 2
    return b


SPECS = [
    ObservationSpec(local_size=5),  # full-resolution global map (the 10x10 model's)
    ObservationSpec(local_size=7, extent=12, glimpse=5, scales=(3, 9)),  # any32's kind
    ObservationSpec(local_size=3, extent=9, turn_channel=True),
    ObservationSpec(local_size=3, downsample=2, extent=9),  # pooled: built per copy
]


@pytest.mark.parametrize("spec", SPECS, ids=["full", "glimpse", "turn", "pooled"])
@pytest.mark.parametrize("grid", [(8, 8), (7, 9)], ids=["square", "oblong"])
@pytest.mark.parametrize("count", [2, 4, 8])
def test_symmetric_copies_equal_the_copies_built_one_by_one(spec, grid, count):
    rows, cols = grid
    if count > 4 and rows != cols and spec.extent is None:
        pytest.skip("refused: covered by tests/world/test_observation.py")
    b = random_batch(rows, cols, 4, 5, 3, seed=count + rows)
    local, glob = observe_symmetric(b, spec, count)
    want_local, want_glob = reference_copies(b, spec, count)
    assert local.shape == want_local.shape and glob.shape == want_glob.shape
    assert np.array_equal(local, want_local) and np.array_equal(glob, want_glob)
