"""Tests that the cells an edge pass leaves partly unswept stay in the tour after it, so the
plan drives them twice and counts the second pass in the robot's time."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.edges import walk_first
from planner.grid import Grid
from planner.plan import plan
from tests.planner.test_edges import floors

Cell = tuple[int, int]


@settings(max_examples=60, deadline=None)
@given(floors(), st.integers(0, 2**31 - 1))
def test_the_cells_to_drive_again_stay_in_the_tour_and_nothing_else_changes(
    f: tuple[Grid, np.ndarray, Cell], seed: int
) -> None:
    grid, region, start = f
    again = np.random.default_rng(seed).random(grid.free.shape) < 0.3
    walk, rest = walk_first(grid, region, start)
    walk2, rest2 = walk_first(grid, region, start, again)
    assert walk2 == walk
    # The tour keeps what it had, and every cell to drive again of the region, and no other.
    assert (rest2 == (rest | (again & region & grid.free))).all()


def test_plan_drives_the_strip_cells_twice_and_counts_it() -> None:
    grid = Grid.from_strings(
        ["..........", "..##......", "..##...#..", "..........", ".........."],
        cell_size=0.3,
    )
    dirt = np.full((grid.rows, grid.cols), 5.0)
    starts = [(4, 0), (4, 9)]
    again = np.zeros(grid.free.shape, dtype=bool)
    again[0, :] = True  # the north wall's row
    once = plan(grid, dirt, starts, speed_m_s=0.3, edges=True, turn_s=1.0)
    twice = plan(grid, dirt, starts, speed_m_s=0.3, edges=True, turn_s=1.0, again=again)
    for p in twice.robots:
        seen: dict[Cell, int] = {}
        for c in p.path:
            seen[c] = seen.get(c, 0) + 1
        for c in p.region:
            if again[c]:
                assert seen[c] >= 2, (p.name, c)
    total = sum(p.time_s for p in twice.robots)
    assert total > sum(p.time_s for p in once.robots) + 0.5 * 10 * 0.3 / 0.3
