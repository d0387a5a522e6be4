"""The paper's map division (Le, Pham, La — Algorithm 1 and Fig. 3), the baseline.

What the paper says: the dirt map is traversed column-wise from the top-left cell with
vertical priority; the running dirt sum is compared with λ_s = λ_total / r; when it passes
λ_s the region is cut, the first region accepting the cell that passes the threshold (so it
ends just above λ_s) and the next one refusing it (just below), alternating; a traversal that
hits a dead end backtracks; a cut region is removed from the graph and the next region starts
over on what is left.

Where the paper is ambiguous, and what we chose:

* Traversal order: a depth-first walk whose neighbour priority is down, up, right, left.
  On an open room that is exactly the column-wise snake of Fig. 3 (down the first column, up
  the second, …); a dead end ("snag") backtracks along the walk to the latest cell that still
  has an unvisited neighbour. Region cells are counted in order of first visit.
* "Top-left": the free cell with the smallest column, then the smallest row (column-wise).
* "Passes": the running sum *with* the next cell exceeds λ_s (strictly). Over-regions (1st,
  3rd, …) take that cell, under-regions (2nd, 4th, …) stop before it, but never end empty.
* λ_s stays λ_total / r for every region (not re-divided over what is left); the last region
  takes the rest.
* Disconnection: removing a region can split what is left. The paper's code only tests that
  the split parts are connected; we keep the largest remaining piece (by cell count, ties to
  the one holding the top-left-most cell) and fold the smaller pieces into the region just
  cut — they touch it, so it stays connected and every cell stays covered.  Folding can
  swell a region, so when a cut would fold anything the cut moves to the prefix of the same
  walk whose dirt *with what it folds* is nearest λ_s.  Folding at the paper's cut alone
  once gave the first region 2.5 × λ_s and left the third robot no cell at all (experiment
  surveys on the factory: 4 of 5 plans had a region of 0-19 cells, the others ~170).
* Several free components: each is divided on its own among the robots that start in it.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from planner.grid import Grid

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]


def snake_order(nbr: IntArray, alive: npt.NDArray[np.bool_], start: int) -> list[int]:
    """Cells reachable from ``start`` through ``alive`` cells, in the order the vertical-priority
    depth-first walk first visits them (``nbr`` columns are down, up, right, left)."""
    seen = {start}
    order = [start]
    stack = [start]
    while stack:
        c = stack[-1]
        for m in nbr[c]:
            if m >= 0 and alive[m] and int(m) not in seen:
                seen.add(int(m))
                order.append(int(m))
                stack.append(int(m))
                break
        else:
            stack.pop()  # a snag: back up to the last cell with an unvisited neighbour
    return order


def cut_region(order: list[int], dirt: FloatArray, lam_s: float, over: bool) -> list[int]:
    """The prefix of ``order`` whose dirt sum stops just above (``over``) or just below λ_s."""
    total = 0.0
    for k, c in enumerate(order):
        if total + float(dirt[c]) > lam_s:
            return order[: k + 1] if (over or k == 0) else order[:k]
        total += float(dirt[c])
    return order


def paper_regions(
    grid: Grid, nbr: IntArray, members: IntArray, dirt: FloatArray, r: int
) -> list[IntArray]:
    """Divide one free component (``members``: node numbers) into ``r`` connected regions of
    about equal dirt; returns node arrays, possibly empty when cells run out."""
    if r < 1:
        raise ValueError(f"r must be in [1, inf), got {r}")
    cells = grid.free_cells()
    alive = np.zeros(len(cells), dtype=bool)
    alive[members] = True
    if not float(dirt[members].sum()) > 0:
        # Nothing to balance (a first clean, a floor the model expects clean): every cut is
        # "equal", and the first region took the whole component while the other robots
        # had none (a survey planned this way gave all 366 factory cells to one robot of
        # three). With no dirt to share, share the cells.
        dirt = np.ones_like(dirt, dtype=np.float64)
    lam_s = float(dirt[members].sum()) / r
    regions: list[IntArray] = []
    for k in range(r):
        left = np.flatnonzero(alive)
        if len(left) == 0:
            regions.append(np.zeros(0, dtype=np.int64))
            continue
        if k == r - 1:
            regions.append(left)
            alive[left] = False
            continue
        start = int(left[np.lexsort((cells[left, 0], cells[left, 1]))[0]])
        order = snake_order(nbr, alive, start)
        region = cut_region(order, dirt, lam_s, over=(k % 2 == 0))
        region = _balanced_cut(nbr, order, region, dirt, lam_s)
        alive[region] = False
        region_arr = np.asarray(region, dtype=np.int64)
        region_arr = np.concatenate([region_arr, _fold_small_pieces(grid, alive, cells)])
        regions.append(np.sort(region_arr))
    return regions


def _folded_dirt(nbr: IntArray, order: list[int], dirt: FloatArray) -> FloatArray:
    """``out[k]``: the dirt :func:`_fold_small_pieces` would fold into a region that is the
    prefix ``order[:k]`` -- all of ``order[k:]`` but its largest 4-connected piece (0 when
    the rest is one piece).  Union-find over the walk from its end backwards, with each
    piece's size and dirt: every suffix in one pass."""
    n = len(order)
    out = np.zeros(n + 1, dtype=np.float64)
    parent: dict[int, int] = {}
    size: dict[int, int] = {}
    dsum: dict[int, float] = {}

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    best, best_size, total = -1, 0, 0.0
    for k in range(n - 1, -1, -1):
        c = int(order[k])
        parent[c], size[c], dsum[c] = c, 1, float(dirt[c])
        total += float(dirt[c])
        if best_size == 0:
            best, best_size = c, 1
        for m in nbr[c]:
            m = int(m)
            if m < 0 or m not in parent:
                continue
            a, b = find(c), find(m)
            if a == b:
                continue
            if size[a] < size[b]:
                a, b = b, a
            parent[b] = a
            size[a] += size[b]
            dsum[a] += dsum[b]
            if best in (a, b) or size[a] > best_size:
                best, best_size = a, size[a]
        out[k] = total - dsum[best]
    return out


def _balanced_cut(
    nbr: IntArray, order: list[int], region: list[int], dirt: FloatArray, lam_s: float
) -> list[int]:
    """``region`` (a prefix of ``order``, the walk over every cell still alive) when cutting
    it folds no dirt (the rest is one piece, or its pockets are clean); else the prefix whose
    dirt, with the pockets its removal cuts off folded in, is nearest λ_s (ties to the one
    nearest the paper's own cut)."""
    if len(region) >= len(order):
        return region
    folded = _folded_dirt(nbr, order, dirt)
    if folded[len(region)] == 0.0:
        return region
    # Prefix lengths 1 .. len(order) - 1: some cell must be left for the next regions.
    ks = np.arange(1, len(order))
    sums = np.cumsum(dirt[np.asarray(order, dtype=np.int64)])
    gap = np.abs(sums[ks - 1] + folded[ks] - lam_s)
    best = ks[np.lexsort((np.abs(ks - len(region)), gap))[0]]
    return order[: int(best)]


def _fold_small_pieces(grid: Grid, alive: npt.NDArray[np.bool_], cells: IntArray) -> IntArray:
    """Kill every remaining piece but the largest; return the killed nodes."""
    left = np.flatnonzero(alive)
    if len(left) == 0:
        return np.zeros(0, dtype=np.int64)
    sub = grid.adjacency[left][:, left]
    n_pieces, piece = connected_components(sparse.csr_matrix(sub), directed=False)
    if n_pieces == 1:
        return np.zeros(0, dtype=np.int64)
    sizes = np.bincount(piece)
    # Ties go to the piece holding the top-left-most cell (the lexsort order's first hit).
    first = np.lexsort((cells[left, 0], cells[left, 1]))
    first_piece_rank = np.full(n_pieces, len(left))
    for pos, idx in enumerate(first):
        if first_piece_rank[piece[idx]] == len(left):
            first_piece_rank[piece[idx]] = pos
    keep = int(np.lexsort((first_piece_rank, -sizes))[0])
    killed: IntArray = left[piece != keep].astype(np.int64)
    alive[killed] = False
    return killed
