"""Tests where a map's cleaning grid lays its lattice of cells, its no-go zones, the fleet's
adoption of it (controller.mapping.explore.cleaning_grid, controller.fleet.fleet_map.map_cells), and
stored readings finding their floor on a grid laid elsewhere
(controller.mission.history.history_cells)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.fleet.fleet_map import map_cells
from controller.fleet.options import FleetOptions
from controller.mapping.explore import KEEPOUT_MARGIN_M, _without_keepout, cleaning_grid
from controller.mission.history import history_cells
from controller.runtime.store import CellSeries
from planner.raster import from_occupancy, from_occupancy_placements

RES = 0.05
# Machines (row, col, h, w) in px on a lattice 4 px from the corner.
BOXES = [(4 + 8 * i, 4 + 8 * j, 8, 8) for i in (1, 4) for j in (1, 4, 7)]
ORIGIN = (-0.37, 0.21, 0.0)  # a mapping survey's origin lies wherever its scans reached


def _hall(
    machines: list[tuple[int, int, int, int]], size: tuple[int, int] = (70, 96), wall: int = 2
) -> Any:
    """A walled hall (ROS order, row 0 at the bottom) with machines (row, col, h, w) in px."""
    occ = np.zeros(size, dtype=np.int8)
    occ[:wall, :] = occ[-wall:, :] = 100
    occ[:, :wall] = occ[:, -wall:] = 100
    for r, c, h, w in machines:
        occ[r : r + h, c : c + w] = 100
    return occ


machines = st.lists(
    st.tuples(st.integers(4, 55), st.integers(4, 80), st.integers(4, 16), st.integers(4, 16)),
    max_size=3,
)


@settings(max_examples=20, deadline=None)
@given(machines, st.booleans())
def test_aligned_grid_is_the_best_placement_and_keeps_out_of_the_zone(
    boxes: list[tuple[int, int, int, int]], zone_on: bool
) -> None:
    occ = _hall(boxes)
    zone = (1.5, 1.0, 2.2, 1.6)
    keepout = [zone] if zone_on else []
    corner = cleaning_grid(occ, RES, ORIGIN, keepout=keepout)
    best = cleaning_grid(occ, RES, ORIGIN, keepout=keepout, align=True)
    assert best.free.sum() >= corner.free.sum()
    # The most cells any placement holds once the zone is cut out, and the first of equals.
    counts = []
    for _, g in from_occupancy_placements((occ == 0)[::-1], RES, ORIGIN):
        counts.append((int(_without_keepout(g, keepout, 0.17).free.sum()), g.origin))
    top = max(n for n, _ in counts)
    assert best.free.sum() == top
    assert best.origin == next(o for n, o in counts if n == top)
    # The lattice moved by whole pixels, less than a cell.
    for v, o in zip(best.origin, ORIGIN[:2], strict=True):
        steps = (v - o) / RES
        assert steps == pytest.approx(round(steps)) and 0 <= round(steps) < 8
    # No free cell within the robot's reach and the margin of the zone.
    m = 0.17 + KEEPOUT_MARGIN_M
    for r, c in np.argwhere(best.free):
        x0 = best.origin[0] + c * best.cell_size
        y0 = best.origin[1] + (best.rows - 1 - r) * best.cell_size
        if zone_on:
            overlaps = x0 < zone[2] + m and x0 + 0.4 > zone[0] - m
            overlaps &= y0 < zone[3] + m and y0 + 0.4 > zone[1] - m
            assert not overlaps


def test_a_map_half_a_cell_off_its_machines_gets_its_cells_back() -> None:
    # Walls and machines on a 0.4 m lattice that starts 0.2 m (4 px) from the map's corner,
    # as a mapping survey's map may well start: at the corner every side loses a band.
    occ = _hall(BOXES, size=(72, 96), wall=4)
    corner = cleaning_grid(occ, RES, ORIGIN)
    best = cleaning_grid(occ, RES, ORIGIN, align=True)
    # 8 x 11 cells inside the walls, 6 of them machines; at the corner a row and a column
    # are lost to the walls and each machine takes four cells instead of one.
    assert int(best.free.sum()) == 8 * 11 - 6
    assert int(corner.free.sum()) < int(best.free.sum())
    assert best.origin == pytest.approx((ORIGIN[0] + 4 * RES, ORIGIN[1] + 4 * RES))
    # Deterministic: the same map gives the same cells (a stored map after a restart).
    again = cleaning_grid(occ.copy(), RES, ORIGIN, align=True)
    assert again == best and again.origin == best.origin


def test_the_fleet_adopts_the_aligned_grid_unless_told_not_to() -> None:
    occ = _hall(BOXES, size=(72, 96), wall=4)
    dock = SimpleNamespace(spec=SimpleNamespace(dock=(0.5, 0.6, 0.0)))
    fleet: Any = SimpleNamespace(options=FleetOptions(), units={"r1": dock})
    grid, points = map_cells(fleet, occ, RES, ORIGIN)
    cell = fleet.options.cell_size_m
    assert grid == cleaning_grid(occ, RES, ORIGIN, cell_size=cell, align=True)
    assert points is not None and points.shape == (grid.rows, grid.cols, 2)
    for r, c in np.argwhere(grid.free):
        # Every sweep point in its own cell, or reaching into a neighbour the grid holds not.
        pr, pc = grid.cell_of(*points[r, c])
        assert (pr, pc) == (r, c) or (abs(pr - r) + abs(pc - c) == 1 and not grid.free[pr, pc])
    fleet.options = FleetOptions(align_grid=False, hug_margin_m=0.0)
    grid0, points0 = map_cells(fleet, occ, RES, ORIGIN)
    assert grid0 == cleaning_grid(
        occ, RES, ORIGIN, cell_size=cell
    ) and grid0.origin == pytest.approx(ORIGIN[:2])
    assert points0 is None


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 7), st.integers(0, 7))
def test_readings_follow_their_floor_to_a_grid_laid_elsewhere(dx: int, dy: int) -> None:
    occ = _hall(BOXES, size=(72, 96), wall=4)
    free_px = (occ == 0)[::-1]
    old = cleaning_grid(occ, RES, ORIGIN)  # the corner, as schema-1 code laid it
    new = from_occupancy(free_px, RES, ORIGIN, offset_px=(dx, dy))
    cells = [tuple(int(v) for v in rc) for rc in np.argwhere(old.free)]
    xy = np.array([old.center_of(r, c) for r, c in cells])
    n = len(cells)
    legacy = [(1, 2), (3, 4)]  # rows written before centres were stored
    series = CellSeries(
        np.array(cells + legacy + [(0, 0)], dtype=np.int64),
        np.arange(n + 3, dtype=np.float64),
        np.ones(n + 3),
        ("r1",) * (n + 3),
        np.vstack((xy, np.full((2, 2), np.nan), [[-5.0, -5.0]])),
    )
    got = history_cells(new, series)
    for k, (x, y) in enumerate(xy):
        assert tuple(got[k]) == new.cell_of(x, y)  # the new cell holding the old centre
    assert [tuple(v) for v in got[n : n + 2]] == legacy  # kept as stored
    assert tuple(got[-1]) == (-1, -1)  # off the new grid: dropped by the caller
    # On the grid it was recorded on, a reading keeps its cell.
    assert np.array_equal(history_cells(old, series)[:n], np.array(cells))
