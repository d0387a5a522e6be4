"""Lays the dirt survey's own grid on the fleet's map, and gives the cleaning grid back after.

The survey only reads the dirt: its lanes need not overlap, and on cells coarser than the
clean's it drives fewer of them.  Its readings carry their cell's centre and size, so the
plan re-files them by area on the cleaning grid (controller.mission.history): dirt per
square metre is what they measured, whatever the cells.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Iterable
from contextlib import asynccontextmanager

from controller.fleet.fleet import Fleet
from controller.fleet.fleet_map import map_cells
from controller.fleet.gridref import GridState
from controller.fleet.options import BODY_GAP_M
from controller.mission.context import MissionContext, log
from controller.motion.cells import Cell
from controller.motion.reservations import clearance_offsets
from planner.grid import Grid


@asynccontextmanager
async def survey_grid(m: MissionContext) -> AsyncIterator[Grid]:
    """The grid the dirt survey drives: the fleet's ``survey_cell_size_m`` laid on its map
    while the block runs, then the cleaning grid again (also when the survey fails).

    Without a map of its own to lay cells on (a fleet given a grid only, as tests do) or
    with the survey's cells as large as the clean's, it is the cleaning grid itself."""
    f = m.fleet
    clean = f.grid.state()
    size = f.options.survey_cell_size_m
    assert clean.grid is not None
    if f.occupancy is None or size is None or math.isclose(size, clean.grid.cell_size):
        yield clean.grid
        return
    grid, points = await asyncio.to_thread(map_cells, f, *f.occupancy, cell_size_m=size)
    nogo = cells_under(grid, clean.grid, clean.nogo)
    log.info(
        "survey_grid",
        cell_size_m=size,
        cells=grid.n_free,
        cleaning_cells=clean.grid.n_free,
        nogo=len(nogo),
    )
    use_grid(f, GridState(grid, points, frozenset(nogo)))
    try:
        yield grid
    finally:
        use_grid(f, clean)


def use_grid(f: Fleet, state: GridState) -> None:
    """Make ``state`` the fleet's grid between two phases.  Reservations name cells of a
    grid: every robot gives its own up and holds the cell it stands in on the new one, and
    the spread that keeps two bodies apart is recomputed for the new cells' size."""
    assert state.grid is not None
    f.grid.restore(state)
    f.reservations.spread = clearance_offsets(
        state.grid.cell_size, 2.0 * f.options.robot_radius_m + BODY_GAP_M
    )
    for u in f.units.values():
        f.reservations.release_all(u.name)
        p = u.pose()
        x, y = (u.spec.dock[0], u.spec.dock[1]) if p is None else (p.x, p.y)
        try:
            cell = f.grid.cell_of(x, y)
        except ValueError:
            continue  # off the map: it reserves its way when it next drives
        if state.grid.is_free(*cell):
            f.reservations.try_reserve(u.name, cell)


def cells_under(grid: Grid, other: Grid, cells: Iterable[Cell]) -> set[Cell]:
    """The cells of ``grid`` whose square overlaps any of ``cells`` of ``other`` (no-go
    cells stay no-go on a grid of another size: none of their floor is driven)."""
    out: set[Cell] = set()
    size = grid.cell_size
    ox, oy = grid.origin
    h = 0.5 * other.cell_size - 1e-9  # touching edges are no overlap
    for r, c in cells:
        x, y = other.center_of(r, c)
        c0 = max(0, math.floor((x - h - ox) / size))
        c1 = min(grid.cols - 1, math.floor((x + h - ox) / size))
        # Rows grow downwards: row r spans y from oy + (rows - r - 1) * size.
        k0 = max(0, math.floor((y - h - oy) / size))
        k1 = min(grid.rows - 1, math.floor((y + h - oy) / size))
        out.update((grid.rows - 1 - k, cc) for k in range(k0, k1 + 1) for cc in range(c0, c1 + 1))
    return out
