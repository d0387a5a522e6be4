"""Tests the edge passes: the walk passes every wall side of a region with the wall on its
right (but a dead end's far face) and steps between 4-neighbours; planner.plan drives it
first, tours only what it left, and counts both in the robot's time."""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.edges import (
    DIRS,
    brushable_sides,
    brushed_sides,
    edge_walk,
    right_of,
    walk_first,
    wall_sides,
)
from planner.grid import Grid
from planner.plan import plan
from planner.tour import path_turns

Cell = tuple[int, int]


def _must_brush(grid: Grid, region: np.ndarray) -> set[tuple[Cell, tuple[int, int]]]:
    """Wall sides a wall-follower can have on its right: all but a dead end's far face (the
    robot meets it head on and turns back) and a lone cell's, counted here on their own."""
    out = set()
    for c, n in wall_sides(grid, region):
        nb = [
            d
            for d in DIRS
            if 0 <= c[0] + d[0] < grid.rows
            and 0 <= c[1] + d[1] < grid.cols
            and region[c[0] + d[0], c[1] + d[1]]
        ]
        if nb and nb != [(-n[0], -n[1])]:
            out.add((c, n))
    return out


def _adjacent(path: list[Cell]) -> bool:
    return all(abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 for a, b in itertools.pairwise(path))


@st.composite
def floors(draw: st.DrawFn) -> tuple[Grid, np.ndarray, Cell]:
    rows, cols = draw(st.integers(3, 10)), draw(st.integers(3, 10))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    free = rng.random((rows, cols)) > draw(st.sampled_from([0.0, 0.15, 0.3]))
    if not free.any():
        free[0, 0] = True
    grid = Grid(free, cell_size=0.3)
    cells = np.argwhere(free)
    start = tuple(int(v) for v in cells[int(rng.integers(len(cells)))])
    comp = grid.components()
    region = comp == comp[start]
    # Sometimes only part of the component is this robot's (another robot has the rest).
    if draw(st.booleans()):
        cut = int(rng.integers(0, cols))
        half = region.copy()
        half[:, cut:] = False
        if half[start]:
            region = half & (comp == comp[start])
    return grid, region, (int(start[0]), int(start[1]))


@settings(max_examples=150, deadline=None)
@given(floors())
def test_the_walk_passes_every_wall_with_the_wall_on_its_right(
    f: tuple[Grid, np.ndarray, Cell],
) -> None:
    grid, region, start = f
    walk = edge_walk(grid, region, start)
    assert walk[0] == start
    assert _adjacent(walk)
    assert all(grid.is_free(*c) for c in walk)
    brushed = brushed_sides(grid, walk)
    # Every side it claims has a wall there, on the right of a step.
    assert brushed <= wall_sides(grid, grid.free)
    # Region cells reachable from the start within the region are the walk's to brush.
    comp = Grid(region, cell_size=0.3).components()
    mine = region & (comp == comp[start])
    assert _must_brush(grid, mine) == brushable_sides(grid, mine)
    missed = {s for s in _must_brush(grid, mine) if s not in brushed}
    assert not missed, missed


def test_a_room_is_walked_round_clockwise_with_the_wall_on_the_right() -> None:
    grid = Grid.from_strings(["....", "....", "...."], cell_size=0.3)
    walk = edge_walk(grid, grid.free.copy(), (0, 0))
    sides = brushed_sides(grid, walk)
    assert sides == wall_sides(grid, grid.free)
    # From the north-west corner it heads south first: west wall on its right.
    assert walk[1] == (1, 0)
    d = (walk[1][0] - walk[0][0], walk[1][1] - walk[0][1])
    assert right_of(d) == (0, -1)


def test_walls_next_to_another_robots_cells_are_not_walls() -> None:
    grid = Grid.from_strings(["......", "......"], cell_size=0.3)
    region = np.zeros(grid.free.shape, dtype=bool)
    region[:, :3] = True
    walk = edge_walk(grid, region, (0, 0))
    # Its region's boundary with the other robot's half is crossed by no wall side.
    assert all(s[1] != (0, 1) or s[0][1] == 5 for s in brushed_sides(grid, walk))
    assert {c for c in walk} <= {(r, c) for r in range(2) for c in range(3)}


@settings(max_examples=80, deadline=None)
@given(floors())
def test_walking_the_walls_first_leaves_the_tour_only_what_it_did_not_pass(
    f: tuple[Grid, np.ndarray, Cell],
) -> None:
    grid, region, start = f
    walk, rest = walk_first(grid, region, start)
    assert walk[0] == start and _adjacent(walk)
    passed = np.zeros_like(region)
    for c in walk:
        passed[c] = True
    # Every region cell is either passed by the walk or left for the tour, never both.
    assert not (rest & passed).any()
    assert ((rest | passed) >= region).all()
    assert not (rest & ~region).any()


def test_plan_with_edges_walks_the_walls_first_and_counts_its_time() -> None:
    grid = Grid.from_strings(
        ["..........", "..##......", "..##...#..", "..........", ".........."],
        cell_size=0.3,
    )
    dirt = np.full((grid.rows, grid.cols), 5.0)
    starts = [(4, 0), (4, 9)]
    bare = plan(grid, dirt, starts, speed_m_s=0.3)
    edged = plan(grid, dirt, starts, speed_m_s=0.3, edges=True, turn_s=1.0)
    step_s = 0.3 / 0.3
    for r in edged.robots:
        region = np.zeros(grid.free.shape, dtype=bool)
        for c in r.region:
            region[c] = True
        assert _adjacent(list(r.path))
        missed = _must_brush(grid, region) - brushed_sides(grid, list(r.path))
        assert not missed, (r.name, missed)
        expect = r.moves * step_s + path_turns(list(r.path)) * 1.0 + sum(r.dwell_s)
        assert abs(r.time_s - expect) < 1e-9
        # Every region cell is driven, and its dwell spent once, on its first visit.
        assert set(r.region) <= set(r.path)
        assert sum(d > 0 for d in r.dwell_s) <= len(r.region)
        assert r.path[0] == r.start
    # The walk drives the wall cells once: the plan is longer than the bare tours by its joins
    # and its turns round corners, not by a second lap of the walls.
    bare_moves = sum(r.moves for r in bare.robots)
    assert bare_moves < sum(r.moves for r in edged.robots) < 1.6 * bare_moves
