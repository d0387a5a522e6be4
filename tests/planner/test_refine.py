"""Tests the refinement's region trees: built from the neighbour table and updated in place
when a subtree is handed away, every node's interval is its subtree, connected, with its
weight."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from scipy import ndimage

from planner.grid import Grid
from planner.partition import neighbour_table
from planner.refine import _Tree

FOUR = ndimage.generate_binary_structure(2, 1)


def check_tree(grid: Grid, t: _Tree, w: np.ndarray) -> None:
    cells = grid.free_cells()
    assert np.isclose(t.sub[t.root_local], w[t.nodes].sum())
    for x in range(len(t.nodes)):
        sub = t.subtree(x)
        assert t.nodes[x] in sub
        assert np.isclose(t.sub[x], w[sub].sum())
        mask = np.zeros(grid.free.shape, dtype=bool)
        mask[cells[sub, 0], cells[sub, 1]] = True
        assert ndimage.label(mask, structure=FOUR)[1] == 1
        # what is left without it still holds the root and is connected
        if x != t.root_local:
            rest = np.zeros_like(mask)
            left = np.setdiff1d(t.nodes, sub)
            rest[cells[left, 0], cells[left, 1]] = True
            assert ndimage.label(rest, structure=FOUR)[1] == 1


@given(st.integers(0, 2**31 - 1), st.integers(3, 9), st.integers(3, 9))
def test_trees_stay_trees_as_subtrees_leave(seed: int, rows: int, cols: int) -> None:
    rng = np.random.default_rng(seed)
    free = rng.random((rows, cols)) >= 0.25
    grid = Grid(free if free.any() else np.ones((rows, cols), dtype=bool))
    comp = grid.components()[grid.free]
    owner = np.where(comp == np.bincount(comp).argmax(), 0, -1).astype(np.int64)
    w = rng.random(grid.n_free) + 0.5
    nbr = neighbour_table(grid)
    root = int(rng.choice(np.flatnonzero(owner == 0)))
    t = _Tree(nbr, owner, 0, root, w)
    check_tree(grid, t, w)
    for _ in range(3):
        others = [x for x in range(len(t.nodes)) if x != t.root_local]
        if not others:
            break
        x = int(rng.choice(others))
        owner[t.subtree(x)] = 1
        t = t.without(x)
        check_tree(grid, t, w)
        assert np.array_equal(np.sort(t.nodes), np.flatnonzero(owner == 0))
        assert t.nodes[t.root_local] == root
        fresh = _Tree(nbr, owner, 0, root, w)
        assert np.isclose(fresh.sub[fresh.root_local], t.sub[t.root_local])
