"""Steps 1-3 of the default method of :mod:`planner.partition` on one free component (its
docstring gives the time model and the steps): the seeds, the starting partitions — balanced
growth, an additive-weighted geodesic Voronoi, the Voronoi from spread seeds, or a warm start
— and their refinement, the best by the score the tours will walk."""

from __future__ import annotations

import functools
import heapq
import math
from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt

from planner.diffuse import diffuse
from planner.grid import Grid, label_components
from planner.refine import _refine, _ring_table
from planner.seeds import pair_robots, spread_seeds
from planner.shape import region_returns

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]

# A starting partition whose refined estimate exceeds this multiple of the target is kept only
# where no other is within it, whatever its walked score: the partition's estimate stays within
# 1.10 x its bound wherever some starting partition reaches that (the random-floor property of
# tests/planner/test_floors.py holds it there).
_PROMISE = 1.10


def _grow_and_refine(
    grid: Grid,
    members: IntArray,
    robots: IntArray,
    start_nodes: IntArray,
    dist: FloatArray,
    w: FloatArray,
    nbr: IntArray,
    rank: IntArray,
    step_s: float,
    owner: IntArray,
    entry_nodes: IntArray,
    target: float,
    extra: FloatArray,
    whole_blocks: bool = False,
    start: tuple[IntArray, FloatArray, IntArray] | None = None,
) -> None:
    if start is not None and len(robots) > 1:
        # A warm start (partition()'s ``warm``): refined as step 3, instead of steps 1-2.
        _refine_candidates(
            grid,
            robots,
            [lambda: start],
            w,
            nbr,
            target,
            dist,
            step_s,
            extra,
            whole_blocks,
            owner,
            entry_nodes,
            members,
        )
        return
    # 1. seeds: distinct cells, a robot whose dock cell is taken walks to the nearest free one
    taken: set[int] = set()
    seeded: list[int] = []
    for i in robots:
        s = int(start_nodes[i])
        if s in taken:
            free_members = members[~np.isin(members, list(taken))]
            if len(free_members) == 0:
                continue  # more robots than cells here: this robot gets an empty region
            order = np.lexsort((rank[free_members], dist[i, free_members]))
            s = int(free_members[order[0]])
        taken.add(s)
        entry_nodes[i] = s
        seeded.append(int(i))
    if not seeded:
        return
    ids = np.asarray(seeded, dtype=np.int64)
    seeds = entry_nodes[ids]
    # What the balance counts besides the region's work: the commute and any known extra.
    commute = step_s * dist[ids, seeds] + extra[ids]
    # 2. two starting partitions, both refined, the better kept: balanced growth (robust when
    # many robots crowd a maze) and an additive-weighted Voronoi (compact regions when there
    # is room). Which one refines better depends on the map, so both are tried.
    load = np.zeros(int(ids.max()) + 1)
    load[ids] = commute + w[seeds]

    def voronoi() -> tuple[IntArray, FloatArray, IntArray]:
        d_seed = grid.node_distances(seeds).astype(np.float64)[:, members]
        vor = _weighted_voronoi(d_seed, w[members], commute)
        vor_owner = owner.copy()
        vor_owner[members] = ids[vor]
        vor_load = load.copy()
        vor_load[ids] = commute + np.bincount(vor, weights=w[members], minlength=len(ids))
        return vor_owner, vor_load, entry_nodes.copy()

    def grown() -> tuple[IntArray, FloatArray, IntArray]:
        grown_owner = owner.copy()
        grown_owner[seeds] = ids
        grown_load = load.copy()
        _grow(ids, grown_load, grown_owner, entry_nodes, dist, w, nbr, rank)
        return grown_owner, grown_load, entry_nodes.copy()

    # Built only when the ones before them were refined and missed the target.
    candidates: list[Callable[[], tuple[IntArray, FloatArray, IntArray] | None]] = [
        voronoi,
        grown,
        lambda: _spread_start(grid, members, ids, dist, w, rank, step_s, owner, entry_nodes, extra),
        *(
            functools.partial(
                _sweep_start,
                grid,
                members,
                ids,
                dist,
                w,
                rank,
                step_s,
                owner,
                entry_nodes,
                extra,
                ax,
            )
            # on whole blocks any region has a tour of N-1 moves: no stubs to keep whole
            for ax in (() if whole_blocks else (0, 1))
        ),
    ]
    _refine_candidates(
        grid,
        ids,
        candidates,
        w,
        nbr,
        target,
        dist,
        step_s,
        extra,
        whole_blocks,
        owner,
        entry_nodes,
        members,
    )


def _refine_candidates(
    grid: Grid,
    ids: IntArray,
    candidates: Sequence[Callable[[], tuple[IntArray, FloatArray, IntArray] | None]],
    w: FloatArray,
    nbr: IntArray,
    target: float,
    dist: FloatArray,
    step_s: float,
    extra: FloatArray,
    whole_blocks: bool,
    owner: IntArray,
    entry_nodes: IntArray,
    members: IntArray,
) -> None:
    """Step 3 on each starting partition in turn (until one reaches the target), the best by
    its walked score written into ``owner`` and ``entry_nodes``."""
    best: tuple[float, IntArray, FloatArray, IntArray] | None = None
    best_key = (True, math.inf)
    for make in candidates:
        made = make()
        if made is None:
            continue
        cand_owner, cand_load, cand_entry = made
        # 3. refinement by subtree transfers
        if len(ids) > 1:
            _refine(
                grid, ids, cand_load, cand_owner, cand_entry, w, nbr, target, dist, step_s, extra
            )
            if whole_blocks:
                # where subtree moves stall, single blocks can still go (see _polish)
                _refine(
                    grid,
                    ids,
                    cand_load,
                    cand_owner,
                    cand_entry,
                    w,
                    nbr,
                    target,
                    dist,
                    step_s,
                    extra,
                    peel=True,
                )
        # scored as the tours will walk: the returns the regions' dangling trees force
        walked = cand_load[ids] + step_s * region_returns(nbr, cand_owner, cand_entry, ids)[ids]
        score = float(walked.max())
        key = (float(cand_load[ids].max()) > _PROMISE * target, score)
        if best is None or key < best_key:
            best, best_key = (score, cand_owner, cand_load, cand_entry), key
        if score <= target:
            break  # already at the bound: the others cannot do better
    assert best is not None
    if best[0] > target and len(ids) > 2:
        best = _polish(grid, ids, best, w, nbr, target, dist, step_s, extra, whole_blocks)
    if best[0] > target and len(ids) > 1 and not whole_blocks:
        best = _pulled(grid, ids, best, w, nbr, target, dist, step_s, extra)
    owner[members] = best[1][members]
    entry_nodes[ids] = best[3][ids]


def _pulled(
    grid: Grid,
    ids: IntArray,
    best: tuple[float, IntArray, FloatArray, IntArray],
    w: FloatArray,
    nbr: IntArray,
    target: float,
    dist: FloatArray,
    step_s: float,
    extra: FloatArray,
) -> tuple[float, IntArray, FloatArray, IntArray]:
    """The best partition with the commutes cleaned on the way (:func:`_pull_entries`) and
    refined again, where that lowers the walked score; else ``best``."""
    owner, load, entry = best[1].copy(), best[2].copy(), best[3].copy()
    if not _pull_entries(grid, ids, load, owner, entry, w, nbr, dist, step_s):
        return best
    _refine(grid, ids, load, owner, entry, w, nbr, target, dist, step_s, extra)
    walked = load[ids] + step_s * region_returns(nbr, owner, entry, ids)[ids]
    if float(walked.max()) < best[0]:
        return float(walked.max()), owner, load, entry
    return best


def _pull_entries(
    grid: Grid,
    ids: IntArray,
    load: FloatArray,
    owner: IntArray,
    entry: IntArray,
    w: FloatArray,
    nbr: IntArray,
    dist: FloatArray,
    step_s: float,
) -> bool:
    """Clean the commutes on the way: a robot whose entry lies ``d`` steps from its start takes
    the cell before its entry on a shortest path from its start (one step nearer), when that
    cell's region stays connected without it and is left a cell; the cell becomes its entry.
    Its load changes by the cell's work less the step it no longer commutes (its dwell), the
    donor's falls by the cell's work: the fleet's total falls by one step per cell taken, which
    the commute estimate spent walking over cells another robot cleans. The load rises by the dwell only; the loads are evened by refining afterwards (and the
    caller keeps the result only where its walked score is lower). Returns whether any cell was taken."""
    ring = _ring_table(grid)
    taken = False
    for a in sorted(ids.tolist(), key=lambda i: -float(dist[i, entry[i]])):
        roots = {int(entry[i]) for i in ids.tolist()}
        while dist[a, entry[a]] > 0:
            e = int(entry[a])
            prev = [int(v) for v in nbr[e] if v >= 0 and dist[a, v] == dist[a, e] - 1]
            own = [p for p in prev if owner[p] == a]
            if own:  # already its cell: the entry just moves nearer, a step less commute
                roots.discard(e)
                roots.add(own[0])
                entry[a] = own[0]
                load[a] -= step_s
                taken = True
                continue
            pick = None
            for p in prev:
                b = int(owner[p])
                if b < 0 or p in roots or not _removable(p, b, owner, ring):
                    continue
                pick = p
                break
            if pick is None:
                break
            b = int(owner[pick])
            owner[pick] = a
            load[a] += float(w[pick]) - step_s
            load[b] -= float(w[pick])
            roots.discard(e)
            roots.add(pick)
            entry[a] = pick
            taken = True
    return taken


def _removable(x: int, b: int, owner: IntArray, ring: IntArray) -> bool:
    """Whether region ``b`` stays connected without cell ``x`` (its region neighbours of the
    four meet around it through the ring of eight: the simple-cell test of
    :func:`planner.refine._best_peel`) and keeps another cell."""
    fg = ring[x] >= 0
    fg &= owner[np.maximum(ring[x], 0)] == b
    edges = fg[0::2]
    corners = fg[1::2]
    links = edges & corners & np.roll(edges, -1)
    return int(edges.sum()) >= 1 and int(edges.sum() - links.sum()) == 1


def _polish(
    grid: Grid,
    ids: IntArray,
    best: tuple[float, IntArray, FloatArray, IntArray],
    w: FloatArray,
    nbr: IntArray,
    target: float,
    dist: FloatArray,
    step_s: float,
    extra: FloatArray,
    whole_blocks: bool,
) -> tuple[float, IntArray, FloatArray, IntArray]:
    """Where pairwise moves stalled above the target: the best refined partition evened
    globally by diffusion (:mod:`planner.diffuse`: one part of the floor holding more work per
    robot than another) and refined again — and, on whole blocks, refined with single-block
    peel moves too, with and without the diffusion. The best walked score wins, the given
    partition included (so this never makes it worse)."""
    tries = ([(False, True)] if whole_blocks else []) + [(True, whole_blocks)]
    for spread, peel in tries:
        owner, load, entry = best[1].copy(), best[2].copy(), best[3].copy()
        if spread:
            diffuse(ids, load, owner, entry, w, nbr)
        _refine(grid, ids, load, owner, entry, w, nbr, target, dist, step_s, extra, peel=peel)
        walked = load[ids] + step_s * region_returns(nbr, owner, entry, ids)[ids]
        if float(walked.max()) < best[0]:
            best = (float(walked.max()), owner, load, entry)
    return best


def _sweep_start(
    grid: Grid,
    members: IntArray,
    ids: IntArray,
    dist: FloatArray,
    w: FloatArray,
    rank: IntArray,
    step_s: float,
    owner: IntArray,
    entry_nodes: IntArray,
    extra: FloatArray,
    axis: int,
) -> tuple[IntArray, FloatArray, IntArray] | None:
    """The starting partition that sweeps the floor row by row (``axis`` 0) or column by
    column (1) and cuts it into equal work, paired with the robots by least total commute, or
    None where some part is not connected. Shelf rows of narrow aisles are why: regions grown
    or refined from a tree cut every aisle they share in two, each half a stub its tour walks
    in and back out of, where a sweep keeps the aisles whole but at its cuts."""
    cells = grid.free_cells()[members]
    order = np.lexsort((cells[:, 1 - axis], cells[:, axis]))
    csum = np.cumsum(w[members][order])
    k = len(ids)
    if k < 2 or csum[-1] <= 0:
        return None
    part = np.minimum((csum / csum[-1] * k - 1e-9).astype(np.int64), k - 1)
    lab = np.empty(len(members), dtype=np.int64)
    lab[order] = part
    mask = np.zeros(grid.free.shape, dtype=bool)
    firsts = np.empty(k, dtype=np.int64)
    for j in range(k):
        mine = members[lab == j]
        if len(mine) == 0:
            return None
        mask[:] = False
        mask[grid.free] = np.isin(np.arange(grid.n_free), mine)
        if label_components(mask)[1] != 1:
            return None
        firsts[j] = mine[0]
    seeds_of = pair_robots(dist[ids], firsts)
    regions = [members[lab == seeds_of[a]] for a in range(k)]
    return _take_regions(regions, ids, owner, entry_nodes, dist, w, rank, step_s, extra)


def _spread_start(
    grid: Grid,
    members: IntArray,
    ids: IntArray,
    dist: FloatArray,
    w: FloatArray,
    rank: IntArray,
    step_s: float,
    owner: IntArray,
    entry_nodes: IntArray,
    extra: FloatArray,
) -> tuple[IntArray, FloatArray, IntArray]:
    """The starting partition grown from seeds spread over the floor, not from the starts
    (see :mod:`planner.seeds`): owner, load and entry cell per robot."""
    seeds, d_seeds = spread_seeds(grid, members, dist[ids], w, len(ids))
    seeds_of = pair_robots(dist[ids], seeds)
    commute = step_s * dist[ids, seeds[seeds_of]] + extra[ids]
    lab = _weighted_voronoi(d_seeds[seeds_of][:, members], w[members], commute)
    regions = [members[lab == a] for a in range(len(ids))]
    return _take_regions(regions, ids, owner, entry_nodes, dist, w, rank, step_s, extra)


def _take_regions(
    regions: Sequence[IntArray],
    ids: IntArray,
    owner: IntArray,
    entry_nodes: IntArray,
    dist: FloatArray,
    w: FloatArray,
    rank: IntArray,
    step_s: float,
    extra: FloatArray,
) -> tuple[IntArray, FloatArray, IntArray]:
    """A starting partition of robot ``ids[a]`` taking ``regions[a]``: owner, load and entry
    cell per robot.  Each enters at its region's cell nearest its start (the walk there may
    cross the others'), and its load counts that walk, its extra and its region's work."""
    out_owner = owner.copy()
    out_entry = entry_nodes.copy()
    load = np.zeros(len(dist))
    for i, region in zip(ids.tolist(), regions, strict=True):
        out_owner[region] = i
        e = int(region[np.lexsort((rank[region], dist[i, region]))[0]])
        out_entry[i] = e
        load[i] = step_s * float(dist[i, e]) + float(extra[i]) + float(w[region].sum())
    return out_owner, load, out_entry


def _grow(
    ids: IntArray,
    load: FloatArray,
    owner: IntArray,
    entry_nodes: IntArray,
    dist: FloatArray,
    w: FloatArray,
    nbr: IntArray,
    rank: IntArray,
) -> None:
    """Grow the regions from their seeds until the component is claimed; a robot boxed in by
    others stops growing (the refinement feeds it later)."""
    frontier: dict[int, list[tuple[float, int, int]]] = {int(i): [] for i in ids}

    def push(i: int, c: int) -> None:
        for m in nbr[c]:
            if m >= 0 and owner[m] < 0:
                heapq.heappush(frontier[i], (float(dist[i, m]), int(rank[m]), int(m)))

    for i in ids:
        push(int(i), int(entry_nodes[i]))
    robots_heap = [(float(load[i]), int(i)) for i in ids]
    heapq.heapify(robots_heap)
    while robots_heap:
        _, i = heapq.heappop(robots_heap)
        fr = frontier[i]
        while fr and owner[fr[0][2]] >= 0:
            heapq.heappop(fr)
        if not fr:
            continue
        _, _, c = heapq.heappop(fr)
        owner[c] = i
        load[i] += float(w[c])
        push(i, c)
        heapq.heappush(robots_heap, (float(load[i]), i))


def _weighted_voronoi(d: FloatArray, w: FloatArray, commute: FloatArray) -> IntArray:
    """Region (row of ``d``) of every cell: argmin_i d[i, c] + b_i, the offsets b chosen to
    even ``commute + sum(w)``. Such regions are connected and hold their seed: a cell's
    predecessor on its seed's shortest path scores one less for that seed and at most one less
    for any other. Offsets that would cost a robot its own seed are never kept."""
    r, n = d.shape
    seeds = np.argmin(d, axis=1)
    radius = math.sqrt(n / r)
    b = np.zeros(r)
    best_b, best_max = b.copy(), math.inf
    alpha = 1.0
    for _ in range(80):
        lab = np.argmin(d + b[:, None], axis=0)
        if np.all(lab[seeds] == np.arange(r)):
            loads = commute + np.bincount(lab, weights=w, minlength=r)
            mx = float(loads.max())
            if mx < best_max:
                best_b, best_max = b.copy(), mx
            mean = float(loads.mean())
            if mean <= 0 or mx - float(loads.min()) <= 1e-9 * mean:
                break
            b = b + alpha * radius * (loads - mean) / mean
        else:
            b = best_b + 0.5 * (b - best_b)  # overshot: back off towards the last good offsets
        alpha *= 0.94
    out: IntArray = np.argmin(d + best_b[:, None], axis=0).astype(np.int64)
    return out
