"""GridRef.reading_cell_of files a dirt reading past a held cell's edge under that cell."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.fleet.gridref import GridRef
from planner.grid import Grid

# 4 x 5 cells of 0.4 m; the held cells are '.', the partial ones (machines) '#'.
ROWS = ["#####", "#..##", "#...#", "#####"]
GRID = Grid(np.array([[ch == "." for ch in row] for row in ROWS]), cell_size=0.4)
REF = GridRef(GRID)


def test_held_cell_is_its_own() -> None:
    x, y = GRID.center_of(1, 1)
    assert REF.reading_cell_of(x, y) == (1, 1)


def test_reach_past_an_edge_files_under_the_held_cell() -> None:
    # (1, 3) is partial; (1, 2) is held to its west.  A point 0.08 m past their shared edge.
    cx, cy = GRID.center_of(1, 2)
    assert REF.reading_cell_of(cx + 0.2 + 0.08, cy) == (1, 2)
    # Above (2, 3), held, 0.05 m into the partial (1, 3): the nearer edge wins.
    x3, y3 = GRID.center_of(2, 3)
    assert REF.reading_cell_of(x3 + 0.15, y3 + 0.2 + 0.05) == (2, 3)


def test_deep_in_a_partial_cell_stays_there() -> None:
    # The centre of a partial cell is half a cell from every edge: no held cell claims it.
    x, y = GRID.center_of(1, 3)
    assert REF.reading_cell_of(x, y) == (1, 3)
    x0, y0 = GRID.center_of(0, 0)
    assert REF.reading_cell_of(x0, y0) == (0, 0)


def test_off_the_map_raises() -> None:
    with pytest.raises(ValueError, match="x must be in"):
        REF.reading_cell_of(-0.1, 0.5)


def _past_edge(x: float, y: float, cell: tuple[int, int], toward: tuple[int, int]) -> float:
    """How far (x, y), inside ``cell``, is from the edge ``cell`` shares with ``toward``."""
    cx, cy = GRID.center_of(*cell)
    half = 0.5 * GRID.cell_size
    dr, dc = toward[0] - cell[0], toward[1] - cell[1]
    return {
        (-1, 0): cy + half - y,
        (1, 0): y - (cy - half),
        (0, -1): x - (cx - half),
        (0, 1): cx + half - x,
    }[(dr, dc)]


@given(
    st.floats(0.0, GRID.cols * 0.4, exclude_max=True),
    st.floats(0.0, GRID.rows * 0.4, exclude_max=True),
)
def test_reading_cell_is_held_or_the_point_is_deep(x: float, y: float) -> None:
    own = GRID.cell_of(x, y)
    got = REF.reading_cell_of(x, y)
    if GRID.free[own]:
        assert got == own
        return
    held = [
        n
        for n in (
            (own[0] - 1, own[1]),
            (own[0] + 1, own[1]),
            (own[0], own[1] - 1),
            (own[0], own[1] + 1),
        )
        if GRID.is_free(*n)
    ]
    near = {n: _past_edge(x, y, own, n) for n in held}
    close = {n: d for n, d in near.items() if d < 0.2 - 1e-9}
    if not close:
        assert got == own
    else:
        # The nearest held neighbour's edge, never a cell the point is not beside.
        assert got in close
        assert close[got] == min(close.values())
