"""Balance a partition globally by diffusion: the load each pair of neighbouring regions must
pass, from a Laplacian solve on the region graph, handed on as subtrees, heaviest potential
first.

The refinement of :mod:`planner.refine` moves load only where a move lowers the largest load
it touches. When one part of a floor holds more work per robot than another (two halves of a
map joined by a narrow passage, ten robots on each side), every region between them is near
the mean, no pairwise move helps, and a chain must thread the whole way across. Diffusion
looks at all regions at once: with ``L`` the Laplacian of the region graph (edge weight: the
cells of contact) and ``e`` each region's load minus the mean, the potentials ``phi`` solving
``L phi = e`` give the flow ``f_ab = A_ab (phi_a - phi_b)`` whose net outflow at every region is
exactly its excess. The flow runs from high to low potential, so it has no cycle: regions are
visited in decreasing ``phi``, each first receives what flows into it, then hands each
lower neighbour a subtree of its spanning tree (rooted at its entry, so both regions stay
connected) of about the weight the flow asks. Subtrees are lumpy, so a few rounds are run and
the refinement polishes after; the caller keeps the result only if it is better.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from planner.refine import _Tree

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]

# Rounds of solve-and-hand-on (each corrects what the lumpy subtrees missed).
_ROUNDS = 3
# A subtree is handed on only if it is at most this many times the flow asked.
_OVERSHOOT = 1.5


def diffuse(
    ids: IntArray,
    load: FloatArray,
    owner: IntArray,
    entry_nodes: IntArray,
    w: FloatArray,
    nbr: IntArray,
) -> None:
    """Even ``load`` over the regions of ``ids`` by diffusion (module docstring), in place of
    ``owner`` and ``load``; entries stay (their commutes do not change)."""
    ids = ids[entry_nodes[ids] >= 0]
    r = len(ids)
    if r < 2:
        return
    index = np.full(int(ids.max()) + 1, -1, dtype=np.int64)
    index[ids] = np.arange(r)
    for _ in range(_ROUNDS):
        mine = np.flatnonzero(np.isin(owner, ids))
        nb = nbr[mine]
        ok = nb >= 0
        a = np.repeat(owner[mine], 4)[ok.ravel()]
        b = owner[nb[ok]]
        cross = (b >= 0) & (b != a) & np.isin(b, ids)
        adj = np.zeros((r, r))
        np.add.at(adj, (index[a[cross]], index[b[cross]]), 1.0)
        lap = np.diag(adj.sum(axis=1)) - adj
        excess = load[ids] - float(load[ids].mean())
        if float(excess.max()) <= 1e-9 * max(float(load[ids].mean()), 1e-9):
            return
        phi = np.linalg.lstsq(lap, excess, rcond=None)[0]
        moved = False
        for k in np.argsort(-phi, kind="stable").tolist():
            donor = int(ids[k])
            lower = [j for j in np.flatnonzero(adj[k] > 0).tolist() if phi[j] < phi[k]]
            if not lower:
                continue
            tree = _Tree(nbr, owner, donor, int(entry_nodes[donor]), w)
            for j in sorted(lower, key=lambda j: -(adj[k, j] * (phi[k] - phi[j]))):
                want = float(adj[k, j] * (phi[k] - phi[j]))
                local = _closest_subtree(tree, owner, nbr, int(ids[j]), want)
                if local is None:
                    continue
                s = float(tree.sub[local])
                owner[tree.subtree(local)] = int(ids[j])
                load[donor] -= s
                load[int(ids[j])] += s
                tree = tree.without(local)
                moved = True
        if not moved:
            return


def _closest_subtree(
    tree: _Tree, owner: IntArray, nbr: IntArray, to: int, want: float
) -> int | None:
    """The local subtree (not the root) touching region ``to`` whose weight is nearest
    ``want``, none above ``_OVERSHOOT * want``."""
    local = np.arange(len(tree.nodes))
    local = local[local != tree.root_local]
    if len(local) == 0 or want <= 0:
        return None
    nb = nbr[tree.nodes[local]]
    touches = ((nb >= 0) & (owner[np.maximum(nb, 0)] == to)).any(axis=1)
    cand = local[touches]
    if len(cand) == 0:
        return None
    s = tree.sub[cand]
    fit = np.where(s <= _OVERSHOOT * want, np.abs(s - want), np.inf)
    k = int(np.argmin(fit))
    return None if not np.isfinite(fit[k]) else int(cand[k])
