"""Tests the returns a region's dangling trees force on its tour (planner/shape.py) and the
dense 2-opt / Or-opt polish of a walk (planner/localsearch.py)."""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.grid import Grid
from planner.localsearch import _dense_polish
from planner.partition import neighbour_table
from planner.shape import returns
from planner.tour import path_length, tour


def _returns_of(free: np.ndarray, entry: tuple[int, int]) -> int:
    g = Grid(free)
    return returns(neighbour_table(g), np.ones(g.n_free, dtype=bool), int(g.node_of[entry]))


def test_a_block_has_no_returns_and_a_stub_costs_its_length() -> None:
    free = np.zeros((6, 8), dtype=bool)
    free[0:2, 0:4] = True  # a 2 x 4 block
    assert _returns_of(free, (0, 0)) == 0
    free[1, 4:8] = True  # a 4-cell stub off the block: a walk may end in it
    assert _returns_of(free, (0, 0)) == 0
    free[2:6, 0] = True  # a second stub, 4 cells: one of the two is walked in and back out
    assert _returns_of(free, (0, 0)) == 4
    # the same region entered at the far end of a stub: that stub is walked once, on the way in
    assert _returns_of(free, (5, 0)) == 0


def test_returns_bound_the_best_tour_on_trees() -> None:
    # a comb: a 7-cell spine with 3-cell teeth at columns 0, 3 and 6, entered at (0, 1). On a
    # tree every edge is walked twice but those on the path to where the walk ends: 2 * 15
    # moves less the farthest cell's 8 steps = N-1 + 7.
    free = np.zeros((4, 7), dtype=bool)
    free[0, :] = True
    for c in (0, 3, 6):
        free[1:4, c] = True
    r = _returns_of(free, (0, 1))
    g = Grid(free)
    cells = np.argwhere(free)
    moves = path_length(tour(g, cells, (0, 1)))
    assert r == 7
    assert moves >= len(cells) - 1 + r


@settings(max_examples=30)
@given(st.integers(4, 9), st.integers(4, 9), st.integers(0, 2**31 - 1))
def test_dense_polish_keeps_the_start_and_never_lengthens(rows: int, cols: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    free = rng.random((rows, cols)) > 0.25
    g = Grid(free)
    if g.n_free < 4:
        return
    comp = g.components()
    biggest = np.bincount(comp[free]).argmax()
    cells = np.argwhere(free & (comp == biggest))
    d = g.distance_matrix(cells)
    order = rng.permutation(len(cells)).tolist()
    order.remove(0)
    order = [0, *order]
    out = _dense_polish(d, order)
    assert out[0] == 0 and sorted(out) == list(range(len(cells)))

    def length(o: list[int]) -> int:
        return int(sum(d[a, b] for a, b in itertools.pairwise(o)))

    assert length(out) <= length(order)
    assert length(_dense_polish(d, out)) == length(out)  # a fixed point (deterministic)
