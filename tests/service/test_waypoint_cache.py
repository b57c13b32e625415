"""waypoint_for works a cell's centre out once per grid (issue 16): a grid is immutable
(its no-go mask is read-only), and every check of the last line before the autopilot
still runs on every call."""

import numpy as np
import pytest

from companion.planner import UnsafeTarget, cell_centre, waypoint_for
from geo import CoverageGrid
from tests.service.test_planner import CENTRE, polygon_area


def test_cached_centre_is_the_grids_and_every_check_still_runs():
    grid = CoverageGrid.from_area(polygon_area([(0, 0), (100, 0), (0, 100)]), 20.0)
    with pytest.raises(ValueError):
        grid.nogo[0, 0] = True  # what the cache relies on
    free = [tuple(int(v) for v in rc) for rc in np.argwhere(~grid.nogo)]
    nogo = [tuple(int(v) for v in rc) for rc in np.argwhere(grid.nogo)]
    assert free and nogo
    for _ in range(2):  # the second round from the cache
        for cell in free:
            wp = waypoint_for(grid, cell, 30.0)
            assert (wp.lat, wp.lon) == grid.cell_center(*cell) == cell_centre(grid, cell)
            assert grid.contains(wp.lat, wp.lon)
            with pytest.raises(UnsafeTarget, match="altitude"):
                waypoint_for(grid, cell, 5000.0)
        for cell in nogo:
            with pytest.raises(UnsafeTarget, match="no-go"):
                waypoint_for(grid, cell, 30.0)
    other = CoverageGrid.from_origin(CENTRE[0] + 0.01, CENTRE[1], 4, 4, 20.0)
    assert cell_centre(other, (1, 1)) == other.cell_center(1, 1) != grid.cell_center(1, 1)
