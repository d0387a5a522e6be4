"""TSP orders for sparse subsets visit every cell once, and fast-tsp is no worse than the paper's
nearest neighbour."""

from __future__ import annotations

import numpy as np

from planner.grid import Grid
from planner.tsp import tsp_order


def test_tsp_order_subsets() -> None:
    rng = np.random.default_rng(5)
    g = Grid(rng.random((20, 20)) >= 0.2)
    comp = g.components()
    reach = comp == np.bincount(comp[comp >= 0]).argmax()
    cells = np.argwhere(reach & (rng.random((20, 20)) < 0.15))
    start = tuple(int(v) for v in np.argwhere(reach)[0])

    def cost(order: np.ndarray) -> int:
        seq = np.vstack([np.array([start]), order])
        d = g.distance_matrix(seq)
        return int(sum(d[i, i + 1] for i in range(len(seq) - 1)))

    ours = tsp_order(g, cells, start, "default", time_limit=0.2)
    paper = tsp_order(g, cells, start, "paper")
    for order in (ours, paper):
        cells_set = {tuple(c) for c in cells.tolist()} - {start}
        assert {tuple(c) for c in order.tolist()} - {start} == cells_set
    assert cost(ours) <= cost(paper)
