"""Holds the fleet's shared cleaning grid, the cells every robot plans, reserves and drives
through."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from controller.motion.cells import Cell
from planner.grid import Grid

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class GridState:
    """A grid with where its cells are driven through and its no-go cells: what a phase on
    a grid of its own (the dirt survey's) swaps in and gives back."""

    grid: Grid | None
    points: F64 | None
    nogo: frozenset[Cell]


class GridRef:
    """The fleet's current cleaning grid, shared by every agent (None until a map exists)."""

    def __init__(self, grid: Grid | None = None) -> None:
        self.grid = grid
        self.nogo: set[Cell] = set()
        self._points: F64 | None = None
        self._points_grid: Grid | None = None

    def require(self) -> Grid:
        if self.grid is None:
            raise ValueError("no map yet: survey first")
        return self.grid

    def set_points(self, points: F64 | None) -> None:
        """Where each cell of the current grid is driven through (controller.mapping.sweep), or None
        for the centres.  A later grid (exploration replaces it) falls back to centres."""
        g = self.require()
        if points is not None and points.shape != (g.rows, g.cols, 2):
            raise ValueError(f"points must have shape {(g.rows, g.cols, 2)}, got {points.shape}")
        self._points, self._points_grid = points, g

    def state(self) -> GridState:
        points = self._points if self._points_grid is self.grid else None
        return GridState(self.grid, points, frozenset(self.nogo))

    def restore(self, state: GridState) -> None:
        """Make ``state`` the current grid (its points and no-go cells with it)."""
        self.grid = state.grid
        self.nogo = set(state.nogo)
        self._points, self._points_grid = None, None
        if state.points is not None:
            self.set_points(state.points)

    def center_of(self, r: int, c: int) -> tuple[float, float]:
        """The point the robot drives through in cell (r, c)."""
        g = self.require()
        if self._points is not None and self._points_grid is g:
            p = self._points[r, c]
            return float(p[0]), float(p[1])
        return g.center_of(r, c)

    def plain_center_of(self, r: int, c: int) -> tuple[float, float]:
        """The centre of cell (r, c), wherever its driven point was moved."""
        return self.require().center_of(r, c)

    def cell_of(self, x: float, y: float) -> Cell:
        return self.require().cell_of(x, y)

    def reading_cell_of(self, x: float, y: float) -> Cell:
        """The cell a dirt reading taken at (x, y) belongs to: the cell under the point when
        the grid holds it, else the held 4-neighbour whose edge is nearest, when the point is
        less than half a cell past that edge.

        A robot reaching past a machine-side cell (``hug_reach_m``) reads the partial cell's
        floor as part of that cell's pass; filed under the partial cell, the reading is lost
        to the planner, which only plans held cells.  Measured on one experiment survey:
        53 of 840 visits and 840 of 7,788 counts (11 %) went to partial cells, the dirtiest
        floor there is (15.8 counts a visit against 8.8 on held cells).
        """
        g = self.require()
        r, c = g.cell_of(x, y)
        if g.free[r, c]:
            return r, c
        cx, cy = g.center_of(r, c)
        half = 0.5 * g.cell_size
        best, best_d = (r, c), half - 1e-9  # the centre itself is no edge's
        # Row index grows downwards: up (-1) is +y.
        for dr, dc, past in (
            (-1, 0, (cy + half) - y),
            (1, 0, y - (cy - half)),
            (0, -1, x - (cx - half)),
            (0, 1, (cx + half) - x),
        ):
            n = (r + dr, c + dc)
            # ``past``: how far the point is inside (r, c) from the edge shared with n.
            if g.is_free(*n) and past < best_d:
                best, best_d = n, past
        return best

    def neighbors(self, r: int, c: int) -> list[Cell]:
        if self.grid is None:
            return []
        return [n for n in self.grid.neighbors(r, c) if n not in self.nogo]

    def nearest_free(self, x: float, y: float) -> Cell:
        """The free cell whose centre is nearest to (x, y)."""
        g = self.require()
        cells = g.free_cells()
        if len(cells) == 0:
            raise ValueError("the grid has no free cell")
        ox, oy = g.origin
        cx = ox + (cells[:, 1] + 0.5) * g.cell_size
        cy = oy + (g.rows - cells[:, 0] - 0.5) * g.cell_size
        k = int(np.argmin((cx - x) ** 2 + (cy - y) ** 2))
        return int(cells[k, 0]), int(cells[k, 1])
