"""The cells an edge pass leaves partly unswept are found by the inlet's reach on a raster."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.mapping.explore import cleaning_grid
from controller.mapping.sweep import INLET_WIDTH_M, strip_cells, sweep_points
from tests.controller.mapping.test_sweep import RES, _clearance, _room

RADIUS, MARGIN = 0.17, 0.02


def _unswept_m(cx: float, cy: float, px: float, py: float, cell: float) -> float:
    """How wide a strip of the cell round (cx, cy) the inlet leaves, driven through (px, py)
    along the wall its point moved towards: sampled on a 5 mm raster of the cell, per axis the
    widest run of the cell's floor farther than half the inlet from the point."""
    s = np.arange(-cell / 2 + 0.0025, cell / 2, 0.005)
    widest = 0.0
    for c, p in ((cx, px), (cy, py)):
        out = np.abs(c + s - p) > INLET_WIDTH_M / 2 + 1e-9
        widest = max(widest, float(out.sum()) * 0.005)
    return widest


@settings(max_examples=15, deadline=None)
@given(
    st.tuples(st.integers(15, 45), st.integers(15, 60), st.integers(6, 25), st.integers(6, 25)),
    st.tuples(st.integers(0, 7), st.integers(0, 7)),
    st.sampled_from([0.05, 0.10]),
)
def test_a_cell_is_driven_again_exactly_when_its_moved_point_leaves_a_strip(
    box: tuple[int, int, int, int], shift: tuple[int, int], min_strip: float
) -> None:
    occ = _room(box, shift)
    grid = cleaning_grid(occ, RES, (0.0, 0.0, 0.0), cell_size=0.3)
    pts = sweep_points(grid, occ, RES, (0.0, 0.0), robot_radius=RADIUS, margin=MARGIN, reach=0.16)
    again = strip_cells(
        grid, pts, occ, RES, (0.0, 0.0), robot_radius=RADIUS, margin=MARGIN, min_strip=min_strip
    )
    assert again.shape == grid.free.shape and not (again & ~grid.free).any()
    for r, c in np.argwhere(grid.free):
        cx, cy = grid.center_of(r, c)
        px, py = pts[r, c]
        fits = _clearance(occ, cx, cy) >= RADIUS + MARGIN
        towards = _clearance(occ, px, py) < _clearance(occ, cx, cy)
        strip = _unswept_m(cx, cy, px, py, grid.cell_size)
        expected = fits and towards and strip >= min_strip - 0.005
        if abs(strip - min_strip) > 0.006:  # the raster's own step decides the edge case
            assert bool(again[r, c]) == expected, (r, c, strip)
    # Every room has a wall cell moved far enough to leave a 5 cm strip.
    if min_strip == 0.05:
        assert again.any()


def test_the_centres_leave_no_strip_and_bad_arguments_are_refused() -> None:
    occ = _room((20, 20, 30, 20), (3, 5))
    grid = cleaning_grid(occ, RES, (0.0, 0.0, 0.0), cell_size=0.3)
    centres = np.array([[grid.center_of(r, c) for c in range(grid.cols)] for r in range(grid.rows)])
    kw = {"robot_radius": RADIUS, "margin": MARGIN}
    assert not strip_cells(grid, centres, occ, RES, (0.0, 0.0), min_strip=0.05, **kw).any()
    with pytest.raises(ValueError, match="min_strip"):
        strip_cells(grid, centres, occ, RES, (0.0, 0.0), min_strip=0.0, **kw)
    with pytest.raises(ValueError, match="points must have shape"):
        strip_cells(grid, centres[:-1], occ, RES, (0.0, 0.0), min_strip=0.05, **kw)
