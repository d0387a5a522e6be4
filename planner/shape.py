"""Region shapes the coverage tour pays for: the moves a region's dangling trees force its
tour to walk twice (:mod:`planner.partition` scores its refined starting partitions by them).

The partition's time model assumes a tour of N-1 moves (one per new cell). A region whose
graph has *dangling trees* — one-cell-wide stubs, tendrils, a half corridor whose far end is
another robot's — cannot be covered that way: a walk entering at the entry must come back out
of every dangling tree except the one it ends in. Peeling leaves (cells with at most one
neighbour in the region, the entry never) until none is left removes exactly the dangling
trees' cells; each peeled cell's edge towards the core is walked twice by any closed walk from
the entry, and an open walk saves at most one root-to-leaf chain of one tree (where it ends).
So ``peeled - longest chain`` is a lower bound on the extra moves of a covering walk that stays
inside the region (a transit through a neighbour's cells can shortcut it, rarely shorter than
turning back) and the estimate :func:`returns` gives.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


def returns(nbr: IntArray, inside: BoolArray, entry: int) -> int:
    """Extra moves the dangling trees of the region ``inside`` (a bool mask over the free
    nodes; ``nbr`` the (n, 4) neighbour table, -1 none) force on a walk entering at node
    ``entry``: peeled cells minus the longest chain a walk's end can save (module docstring)."""
    nodes = np.flatnonzero(inside)
    if len(nodes) <= 1:
        return 0
    alive = inside.copy()
    nb = nbr[nodes]
    valid = nb >= 0
    deg = np.zeros(len(inside), dtype=np.int64)
    deg[nodes] = (valid & alive[np.maximum(nb, 0)]).sum(axis=1)
    height = np.zeros(len(inside), dtype=np.int64)
    peeled = 0
    leaves = nodes[deg[nodes] <= 1]
    leaves = leaves[leaves != entry]
    while len(leaves):
        alive[leaves] = False
        peeled += len(leaves)
        lnb = nbr[leaves]
        ok = (lnb >= 0) & alive[np.maximum(lnb, 0)]
        src = np.repeat(leaves, ok.sum(axis=1))
        dst = lnb[ok]
        np.subtract.at(deg, dst, 1)
        np.maximum.at(height, dst, height[src] + 1)
        cand = np.unique(dst)
        leaves = cand[(deg[cand] <= 1) & (cand != entry)]
    return max(peeled - int(height.max()), 0)


def region_returns(
    nbr: IntArray, owner: IntArray, entry_nodes: IntArray, ids: IntArray
) -> IntArray:
    """:func:`returns` of every robot in ``ids`` (0 for an empty region)."""
    out = np.zeros(int(ids.max()) + 1 if len(ids) else 0, dtype=np.int64)
    for i in ids.tolist():
        e = int(entry_nodes[i])
        if e >= 0:
            out[i] = returns(nbr, owner == i, e)
    return out
