"""Chooses region seeds spread over a free component for balance, wherever the robots start,
and pairs the robots with them (a starting partition of :mod:`planner.partition`).

Growing every region from its robot's start fails when the starts are not where the work is:
docks side by side, a robot left in a pocket, a strip along a bench or a room's corner. A
region grown from such a start is boxed in by its neighbours (it ends as a one-row strip) or
all regions fan out of one corner, and the refinement then has to push the whole floor's load
across the others, move by move. Here the seeds come from the floor instead:

1. farthest-point seeds (the first the cell farthest from the robots' starts), then a few
   geodesic Lloyd rounds: each seed moves to the cell of its Voronoi region nearest the
   region's work-weighted centroid, so the regions are compact and of like size;
2. the robots are paired with the regions minimising the total commute (an assignment): the
   commute is work the fleet adds, so its sum is what pushes the mean load up;
3. an additive-weighted Voronoi from the seeds, the offsets evening ``commute + work`` (the
   commute is counted from each robot's start to its seed: the time model of
   :mod:`planner.partition` charges it to the robot's time);
4. each robot enters its region at the region cell nearest its start, walking across other
   regions to get there.
"""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt

from planner.grid import Grid

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]

# Lloyd rounds at most; seeds usually settle in 3-6.
_LLOYD_ROUNDS = 8
# Up to this many robots the pairing tries every permutation (7! = 5040 sums) rather than
# import scipy.optimize, which costs a command-line start-up about a quarter of a second.
_PERMUTE_MAX = 7


def spread_seeds(
    grid: Grid, members: IntArray, dist_from_starts: FloatArray, w: FloatArray, k: int
) -> tuple[IntArray, FloatArray]:
    """``k`` seed nodes spread over ``members`` (one free component) and their distances
    (k, n_free) — step 1 of the module docstring. ``dist_from_starts`` is (robots, n_free)
    steps, inf where unreachable."""
    if k < 1 or len(members) < k:
        raise ValueError(f"k must be in [1, {len(members)}] for this component, got {k}")
    cells = grid.free_cells().astype(np.float64)
    near_start = dist_from_starts[:, members].min(axis=0)
    seeds = [int(members[int(np.argmax(near_start))])]
    nearest = grid.node_distances(seeds)[0, members].astype(np.float64)
    while len(seeds) < k:
        nxt = int(members[int(np.argmax(nearest))])
        seeds.append(nxt)
        nearest = np.minimum(nearest, grid.node_distances([nxt])[0, members])
    seed_arr = np.asarray(seeds, dtype=np.int64)
    d = grid.node_distances(seed_arr).astype(np.float64)
    xy = cells[members]
    wm = w[members] + 1e-9  # cells of no work still pull their region's centre a little
    for _ in range(_LLOYD_ROUNDS):
        lab = np.argmin(d[:, members], axis=0)
        moved = seed_arr.copy()
        for j in range(k):
            mine = np.flatnonzero(lab == j)
            if len(mine) == 0:
                continue
            centre = (xy[mine] * wm[mine, None]).sum(axis=0) / wm[mine].sum()
            best = mine[int(np.argmin(((xy[mine] - centre) ** 2).sum(axis=1)))]
            moved[j] = members[best]
        if len(set(moved.tolist())) < k or np.array_equal(moved, seed_arr):
            break
        seed_arr = moved
        d = grid.node_distances(seed_arr).astype(np.float64)
    return seed_arr, d


def pair_robots(dist_from_starts: FloatArray, seeds: IntArray) -> IntArray:
    """The seed index for each robot (rows of ``dist_from_starts``) minimising the total
    commute (step 2 of the module docstring)."""
    commute = np.where(np.isfinite(c := dist_from_starts[:, seeds]), c, 1e12)
    k = len(seeds)
    if commute.shape[0] == k <= _PERMUTE_MAX:
        perms = np.array(list(itertools.permutations(range(k))), dtype=np.int64).reshape(-1, k)
        totals = commute[np.arange(k), perms].sum(axis=1)
        # the first (lexicographic) permutation of least total: a deterministic tie-break
        out_p: IntArray = perms[int(np.argmin(totals))].astype(np.int64)
        return out_p
    from scipy.optimize import linear_sum_assignment

    rows, cols = linear_sum_assignment(commute)
    out = np.empty(len(rows), dtype=np.int64)
    out[rows] = cols
    return out
