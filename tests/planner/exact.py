"""The true optimum makespan of tiny floors by exhaustive search: every assignment of cells to
robots and every walk (the yardstick the lower bounds are tested against)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from planner.grid import Grid

Cell = tuple[int, int]


def walk_moves(grid: Grid, start: Cell, cells: Sequence[Cell]) -> npt.NDArray[np.float64]:
    """Per subset of ``cells`` (bit i: cells[i]) the fewest moves of a walk from ``start``
    that visits all of it: breadth-first search over (cell, cells visited) states."""
    bit = {c: 1 << i for i, c in enumerate(cells)}
    full = (1 << len(cells)) - 1
    first = (start, bit.get(start, 0))
    seen = {first: 0}
    frontier = [first]
    while frontier:
        nxt = []
        for pos, m in frontier:
            for nb in grid.neighbors(*pos):
                state = (nb, m | bit.get(nb, 0))
                if state not in seen:
                    seen[state] = seen[(pos, m)] + 1
                    nxt.append(state)
        frontier = nxt
    moves = np.full(full + 1, np.inf)
    for (_, m), d in seen.items():
        moves[m] = min(moves[m], d)
    for i in range(len(cells)):  # a walk covering a superset covers the subset too
        for m in range(full + 1):
            if not m & (1 << i):
                moves[m] = min(moves[m], moves[m | (1 << i)])
    return moves


def tiny_floor(
    rng: np.random.Generator, max_cols: int, blocked: float
) -> tuple[Grid, npt.NDArray[np.int64], Cell, npt.NDArray[np.int64]]:
    """A random floor small enough for :func:`exact_makespan`: 1-3 rows of 2..``max_cols``
    cells, each blocked with probability ``blocked`` (one at least free).  Returns the grid,
    its components, a random free cell and the free cells of that cell's component."""
    rows, cols = int(rng.integers(1, 4)), int(rng.integers(2, max_cols + 1))
    free = rng.random((rows, cols)) >= blocked
    if not free.any():
        free[0, 0] = True
    grid = Grid(free)
    comp = grid.components()
    cells = grid.free_cells()
    r, c = (int(v) for v in cells[int(rng.integers(len(cells)))])
    same = cells[comp[cells[:, 0], cells[:, 1]] == comp[r, c]]
    return grid, comp, (r, c), same


def exact_makespan(
    grid: Grid,
    starts: Sequence[Cell],
    must: npt.NDArray[np.bool_],
    dwell: npt.NDArray[np.float64],
    step_s: float,
) -> float:
    """The smallest makespan over every split of the cells to clean among the robots (each
    robot dwells at its own cells) and every walk, turns free."""
    cells = [(int(r), int(c)) for r, c in np.argwhere(must)]
    full = (1 << len(cells)) - 1
    d = np.array([float(dwell[c]) for c in cells])
    dwell_of = np.array(
        [float(sum(d[i] for i in range(len(cells)) if m >> i & 1)) for m in range(full + 1)]
    )
    best = step_s * walk_moves(grid, starts[0], cells) + dwell_of
    best[0] = 0.0
    for s in starts[1:]:
        own = step_s * walk_moves(grid, s, cells) + dwell_of
        own[0] = 0.0
        nxt = np.full(full + 1, np.inf)
        for m in range(full + 1):
            sub = m
            while True:  # every submask of m: what the new robot takes
                v = max(own[sub], best[m ^ sub])
                if v < nxt[m]:
                    nxt[m] = v
                if sub == 0:
                    break
                sub = (sub - 1) & m
        best = nxt
    return float(best[full])
