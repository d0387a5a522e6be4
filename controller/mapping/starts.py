"""Places robots' default start cells on a cleaning grid, spread as far apart as the floor allows.

Farthest-point spreading on the largest free component: the first robot at that component's
first free cell in row-major order (top left), each next one at the cell geodesically
farthest from the robots placed so far (ties to the first in row-major order).
Deterministic, and a 2-approximation of the k-centre spread.  ``cleanfleet plan`` uses it
when no ``--starts`` are given, and the planner benchmark for its instances.
"""

from __future__ import annotations

import numpy as np

from planner.grid import Grid


class TooFewCells(ValueError):
    """More robots than cells in the largest free component."""


def default_starts(grid: Grid, n: int) -> list[tuple[int, int]]:
    """Farthest-point spread of ``n`` starts over the largest free component (module doc);
    :class:`TooFewCells` if that component has fewer than ``n`` cells."""
    labels = grid.components()
    free_labels = labels[grid.free]
    largest = int(np.bincount(free_labels).argmax())
    nodes = np.flatnonzero(free_labels == largest)
    if n > len(nodes):
        raise TooFewCells(f"{n} robots but the largest free component has only {len(nodes)} cells")
    cells = grid.free_cells()
    chosen = [int(nodes[0])]
    nearest = grid.node_distances([chosen[0]])[0, nodes].astype(np.float64)
    while len(chosen) < n:
        nxt = int(nodes[int(np.argmax(nearest))])
        chosen.append(nxt)
        nearest = np.minimum(nearest, grid.node_distances([nxt])[0, nodes])
    return [(int(cells[i, 0]), int(cells[i, 1])) for i in chosen]
