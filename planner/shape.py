"""Region shapes the coverage tour pays for: the moves a region's dangling trees force its
tour to walk twice, and a smoothing pass that hands one-cell tendrils to the neighbour they
poke into (used by :mod:`planner.partition` after refinement).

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


def smooth(
    nbr: IntArray,
    owner: IntArray,
    entry_nodes: IntArray,
    members: IntArray,
    w: npt.NDArray[np.float64],
    load: npt.NDArray[np.float64],
    step_s: float,
) -> int:
    """Hand one-cell tendrils to the region they poke into, in place, among the ``members``
    (one free component); returns cells moved.

    A leaf of region A (one A-neighbour, not A's entry) that has at least two neighbours in a
    region B goes to B: A keeps its connectivity (a leaf is no cut cell), B gains a cell that
    is no leaf of B, and A's tour no longer walks in and back out for it (one return saved, see
    :func:`returns`). The move is made only when B's load after it stays below the larger of
    the pair's loads before it plus that saved return, so the balance the refinement reached
    is kept. Tendrils peel from the tip inwards; every move lowers the count of (region, leaf)
    pairs, so it ends."""
    entries = set(int(e) for e in entry_nodes.tolist() if e >= 0)
    valid = nbr >= 0
    moved = 0
    for _ in range(len(owner)):
        lab_nb = np.where(valid, owner[np.maximum(nbr, 0)], -2)
        own = (lab_nb == owner[:, None]).sum(axis=1)
        leaves = members[(owner[members] >= 0) & (own[members] == 1)]
        changed = False
        for c in leaves.tolist():
            a = int(owner[c])
            if c in entries:
                continue
            # the labels as they are now: earlier moves of this sweep may have changed them
            labs = owner[nbr[c][nbr[c] >= 0]]
            if int((labs == a).sum()) != 1:
                continue
            counts = np.bincount(labs[labs != a], minlength=0) if np.any(labs != a) else None
            if counts is None or counts.max() < 2:
                continue
            b = int(counts.argmax())
            if load[b] + w[c] > max(load[a], load[b]) + step_s:
                continue
            owner[c] = b
            load[a] -= w[c]
            load[b] += w[c]
            moved += 1
            changed = True
        if not changed:
            break
    return moved
