"""Per-region tours — an open 4-connected path from a robot's start through every
cell of its region (the coverage walk; TSP orders for sparse subsets are in :mod:`planner.tsp`).

Two methods:

* ``"paper"`` — the paper's nearest neighbour: from the current cell go to the geodesically
  nearest unvisited cell; ties are broken by a fixed direction priority. It is run from several
  start cities and with two priorities (vertical first, horizontal first), the best kept. The
  paper branches on every tie from every start city; that is exponential, so ours is bounded
  (``PAPER_START_CITIES`` start cities × 2 tie rules), which can only make the baseline better.
* ``"default"`` — Spanning-Tree Coverage on 2×2 blocks when the region decomposes into aligned
  blocks (a Hamiltonian cycle, so the N−1-move lower bound is met exactly); otherwise a
  Warnsdorff walk (the unvisited neighbour with the fewest unvisited neighbours first, straight
  ahead on ties, geodesic jumps when stuck) in two orientations, improved by 2-opt with
  neighbour lists on geodesic distances, then Or-opt (runs of up to three visits next to a
  jump moved to where they fit, either way round; both in :mod:`planner.localsearch`); on
  regions of at most ``DENSE_MAX_CELLS`` still above N−1, a polish on the dense geodesic
  matrix (full 2-opt, Or-opt, and the 3-opt moves at the open end that hand a long run to the
  end, either part turned round) of that walk and of a walk from the region's farthest cell
  turned round — a greedy walk that went out along a dead end early walks back over it; from
  the far end it runs out near the start instead. Turns
  are the secondary objective (``moves + turn_weight × turns``). Regions that are not
  4-connected in themselves are also solved as a TSP over their cells with fast-tsp on a
  geodesic distance matrix (:func:`planner.tsp.tsp_order`) when small (exact up to 20 cells)
  or when the caller grants a ``time_limit``.

The walks run on the padded lattice of :mod:`planner.lattice`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import minimum_spanning_tree

from planner.grid import Grid, label_components
from planner.lattice import _check_reachable, _check_start, _expand, _Lattice, _region_mask
from planner.localsearch import _dense_polish, _first_visits, _or_opt, _two_opt
from planner.tsp import PAPER_START_CITIES, tsp_order

Cell = tuple[int, int]
Method = Literal["default", "paper"]

SUBSET_TSP_MAX_CELLS = 1500
"""Largest disconnected region solved as a TSP over a dense geodesic matrix."""

DENSE_MAX_CELLS = 800
"""Largest region whose walk is also polished on its dense geodesic matrix (k^2 memory and
O(k^2) numpy per sweep; bigger regions keep the neighbour-list search)."""

FAR_WALK_OVER = 1.03
"""Above DENSE_MAX_CELLS, the walk from the far end (in :func:`tour`) is tried only on walks
this much over the N-1 floor: below that it can gain at most 3 %, for a walk and a local search
more (a tenth of a second on a region of 3,000 cells)."""

DEFAULT_TURN_WEIGHT = 0.1
"""A 90° turn counts as a tenth of a cell move: enough to break ties, never to add moves."""


# -- measuring paths -----------------------------------------------------------------------
def path_length(path: Sequence[Cell]) -> int:
    """Moves in a path (one per step between consecutive cells)."""
    return max(len(path) - 1, 0)


def path_turns(path: Sequence[Cell]) -> int:
    """Direction changes along a path of 4-adjacent cells (a U-turn counts once)."""
    if len(path) < 3:
        return 0
    a = np.asarray(path, dtype=np.int64)
    d = np.diff(a, axis=0)
    return int(np.count_nonzero(np.any(d[1:] != d[:-1], axis=1)))


# -- public entry --------------------------------------------------------------------------
def tour(
    grid: Grid,
    cells: npt.ArrayLike,
    start: Cell,
    *,
    method: Method = "default",
    seed: int = 0,
    turn_weight: float = DEFAULT_TURN_WEIGHT,
    time_limit: float | None = None,
) -> list[Cell]:
    """An open path from ``start`` through every cell of the region (``cells`` as a (k, 2)
    array of [row, col] or a bool mask of the grid's shape).

    Consecutive waypoints are 4-neighbours on free cells; transits may leave the region but
    never cross a wall. ``start`` may lie outside the region (a dock): the path walks from it.
    Deterministic for given arguments (``seed`` only orders ties). With ``time_limit`` set, a
    region that is not 4-connected in itself (a sparse subset, up to SUBSET_TSP_MAX_CELLS) is
    also solved by fast-tsp within that budget and the better tour kept; that result depends on
    the machine's speed (see :func:`tsp_order`).
    """
    if method not in ("default", "paper"):
        raise ValueError(f"method must be 'default' or 'paper', got {method!r}")
    if not (math.isfinite(turn_weight) and turn_weight >= 0):
        raise ValueError(f"turn_weight must be in [0, inf), got {turn_weight}")
    if time_limit is not None and not time_limit > 0:
        raise ValueError(f"time_limit must be in (0, inf) seconds or None, got {time_limit}")
    start = _check_start(grid, start)
    mask = _region_mask(grid, cells)
    _check_reachable(grid, mask, start)
    if not mask.any() or (mask.sum() == 1 and mask[start]):
        return [start]
    lat = _Lattice(grid)
    region = lat.flat_mask(mask)
    s = lat.idx(*start)

    def score(p: list[int]) -> float:
        # path_length + turn_weight * path_turns, on the flat indices: a step is +-1 or +-w
        # there, so a direction change is a change of the flat difference.
        d = np.diff(np.asarray(p, dtype=np.int64))
        return max(len(p) - 1, 0) + turn_weight * int(np.count_nonzero(d[1:] != d[:-1]))

    if method == "paper":
        candidates = _paper_walks(lat, region, mask, s)
        best = min(candidates, key=score)
        return lat.cells(best)

    candidates = []
    cycle = _stc_cycle(grid, mask)
    if cycle is not None:
        candidates.extend(_open_from_cycle(lat, cycle, s))
    else:
        n_components = label_components(mask)[1]
        k = int(mask.sum())
        # fast-tsp's answer depends on its time budget, so it is only used where the caller
        # accepts that (time_limit given) or where it is exact (≤ 20 cells).
        if n_components > 1 and (k <= 18 or (time_limit is not None and k <= SUBSET_TSP_MAX_CELLS)):
            order = tsp_order(
                grid, np.argwhere(mask), start, method="default", time_limit=time_limit
            )
            candidates.append(_expand(lat, [s, *[lat.idx(int(r), int(c)) for r, c in order]]))
        rng = np.random.default_rng(seed)
        orders = [
            (lat.up, lat.down, lat.left, lat.right),
            (lat.left, lat.right, lat.up, lat.down),
        ]
        if seed != 0:
            orders = [tuple(rng.permutation(np.array(o)).tolist()) for o in orders]
        walks = [
            _walk(lat, region, s, dir_order, warnsdorff=True, straight=True) for dir_order in orders
        ]
        improved = _two_opt(lat, min(walks, key=score), region, s)
        candidates.append(_expand(lat, _or_opt(lat, _first_visits(improved, region, s))))
        walk = min(candidates, key=score)
        # N-1 moves from a start inside the region (or the walk in plus N-1) cannot be beaten
        floor_moves = k - 1 + (0 if mask[start] else _steps_to(grid, mask, start))
        if len(walk) - 1 > floor_moves and (
            k <= DENSE_MAX_CELLS or len(walk) - 1 > FAR_WALK_OVER * floor_moves
        ):
            # A walk from the region's farthest cell, turned round: a greedy walk ends where
            # it runs out of cells, one that went out along a long dead end early walks back
            # over it, and from the far end it tends to run out near the start instead.
            far = _farthest(grid, mask, start)
            back = _walk(lat, region, lat.idx(*far), orders[0], warnsdorff=True, straight=True)
            rev = [s, *[v for v in _first_visits(back, region, back[0])[::-1] if v != s]]
            back = _expand(lat, rev)
            if k <= DENSE_MAX_CELLS:  # both polished on one dense geodesic matrix
                first = [_first_visits(p, region, s) for p in (walk, back)]
                candidates.extend(_dense(grid, lat, first, floor_moves))
            else:
                improved = _two_opt(lat, back, region, s)
                candidates.append(_expand(lat, _or_opt(lat, _first_visits(improved, region, s))))
    best = min(candidates, key=score)
    return lat.cells(best)


def _farthest(grid: Grid, mask: npt.NDArray[np.bool_], start: Cell) -> Cell:
    """The cell of ``mask`` farthest from ``start`` in geodesic steps (the first in row order
    on ties)."""
    d = np.where(mask, grid.bfs(start), -1)
    r, c = np.unravel_index(int(np.argmax(d)), d.shape)
    return (int(r), int(c))


def _steps_to(grid: Grid, mask: npt.NDArray[np.bool_], start: Cell) -> int:
    """Geodesic steps from ``start`` to the nearest cell of ``mask``."""
    d = grid.bfs(start)
    return int(d[mask & (d >= 0)].min())


def _dense(grid: Grid, lat: _Lattice, orders: list[list[int]], floor_moves: int) -> list[list[int]]:
    """The orders (the start, then every region cell once; all over the same cells) polished
    in turn by full 2-opt, Or-opt and the end moves on one geodesic matrix of the cells, as
    paths; stops after the first that reaches ``floor_moves`` (no path is shorter)."""
    base = orders[0]
    cells = np.array([lat.cell(i) for i in base], dtype=np.int64)
    d = grid.distance_matrix(cells)
    index = {v: j for j, v in enumerate(base)}
    out = []
    for order in orders:
        polished = _dense_polish(d, [index[v] for v in order])
        out.append(_expand(lat, [base[i] for i in polished]))
        if len(out[-1]) - 1 <= floor_moves:
            break
    return out


# -- greedy walks --------------------------------------------------------------------------
def _walk(
    lat: _Lattice,
    region: list[bool],
    start: int,
    dir_order: Sequence[int],
    *,
    warnsdorff: bool,
    straight: bool,
) -> list[int]:
    """Greedy walk visiting every region cell: step to an unvisited neighbour if there is one
    (Warnsdorff: fewest unvisited neighbours first; then straight on; then ``dir_order``),
    else jump along a shortest route to the nearest unvisited cell."""
    unvisited = list(region)
    offs = tuple(dir_order)
    free = lat.free
    reg = np.asarray(region, dtype=np.int64)
    deg_a = np.zeros_like(reg)
    for o in offs:
        # Region cells never touch the padding, so the wrap-around of roll is harmless.
        deg_a += np.roll(reg, -o)
    deg: list[int] = (deg_a * reg).tolist()
    remaining = int(reg.sum())

    def visit(i: int) -> None:
        nonlocal remaining
        if unvisited[i]:
            unvisited[i] = False
            remaining -= 1
            for o in offs:
                deg[i + o] -= 1

    path = [start]
    visit(start)
    cur = start
    heading = 0
    seen = [0] * len(free)
    parent = [0] * len(free)
    stamp = 0
    # The key (unvisited degree, not straight on, rank) packed in one int, lowest first: the
    # rank and the straight bit fit below 8, the degree above (the walk's hot loop).
    ranked = tuple((o, rank) for rank, o in enumerate(offs))
    deg_weight = 8 if warnsdorff else 0
    while remaining:
        best = -1
        best_key = 1 << 30
        for o, rank in ranked:
            n = cur + o
            if unvisited[n]:
                key = deg[n] * deg_weight + rank + (0 if (straight and o == heading) else 4)
                if key < best_key:
                    best_key, best = key, n
        if best >= 0:
            heading = best - cur
            path.append(best)
            # visit(best), inlined: the walk's hot loop (best is unvisited)
            unvisited[best] = False
            remaining -= 1
            for o in offs:
                deg[best + o] -= 1
            cur = best
            continue
        # Stuck: breadth-first to the nearest layer holding unvisited cells. A cell is seen in
        # this search when its stamp is this search's (one list for every search of the walk,
        # no set or dict built per search).
        stamp += 1
        seen[cur] = stamp
        frontier = [cur]
        target = -1
        while frontier and target < 0:
            nxt = []
            found: list[int] = []
            for u in frontier:
                for o in offs:
                    v = u + o
                    if free[v] and seen[v] != stamp:
                        seen[v] = stamp
                        parent[v] = u
                        nxt.append(v)
                        if unvisited[v]:
                            found.append(v)
            if found:
                target = min(found, key=lambda v: deg[v]) if warnsdorff else found[0]
            frontier = nxt
        if target < 0:
            raise ValueError("region cells unreachable from start")  # checked before; defensive
        route = [target]
        while route[-1] != cur:
            route.append(parent[route[-1]])
        route.reverse()
        path.extend(route[1:])
        heading = route[-1] - route[-2]
        visit(target)
        cur = target
    return path


def _paper_walks(
    lat: _Lattice, region: list[bool], mask: npt.NDArray[np.bool_], start: int
) -> list[list[int]]:
    """The paper's nearest neighbour from bounded start cities and two tie rules."""
    cells = np.argwhere(mask)
    picks = np.linspace(0, len(cells) - 1, num=min(PAPER_START_CITIES, len(cells)))
    cities = [start] + [lat.idx(int(r), int(c)) for r, c in cells[np.unique(picks.astype(int))]]
    out = []
    seen = set()
    for city in cities:
        if city in seen:
            continue
        seen.add(city)
        lead = lat.route(start, city)
        assert lead is not None  # reachability checked by the caller
        for dir_order in (
            (lat.up, lat.down, lat.left, lat.right),
            (lat.left, lat.right, lat.up, lat.down),
        ):
            sub = list(region)
            for i in lead[:-1]:
                # Cells crossed on the way to the start city are cleaned on the way.
                sub[i] = False
            walk = _walk(lat, sub, city, dir_order, warnsdorff=False, straight=False)
            out.append(lead[:-1] + walk)
    return out


# -- spanning-tree coverage ----------------------------------------------------------------
def _stc_cycle(grid: Grid, mask: npt.NDArray[np.bool_]) -> list[Cell] | None:
    """A Hamiltonian cycle of the region by Spanning-Tree Coverage, if the region is a union of
    aligned 2×2 blocks whose block graph is connected (for some alignment); else None."""
    rows, cols = mask.shape
    k = int(mask.sum())
    if k < 4 or k % 4:
        return None
    for dr in (0, 1):
        for dc in (0, 1):
            h = (rows - dr) // 2
            w = (cols - dc) // 2
            if h < 1 or w < 1:
                continue
            core = mask[dr : dr + 2 * h, dc : dc + 2 * w]
            blocks = core.reshape(h, 2, w, 2)
            full: npt.NDArray[np.bool_] = np.asarray(blocks.all(axis=(1, 3)), dtype=np.bool_)
            if int(full.sum()) * 4 != k:
                continue
            cycle = _stc_on_blocks(full, dr, dc)
            if cycle is not None:
                return cycle
    return None


def _stc_on_blocks(full: npt.NDArray[np.bool_], dr: int, dc: int) -> list[Cell] | None:
    bid = np.full(full.shape, -1, dtype=np.int64)
    bid[full] = np.arange(int(full.sum()))
    n = int(full.sum())
    right = full[:, :-1] & full[:, 1:]
    down = full[:-1, :] & full[1:, :]
    a = np.concatenate([bid[:, :-1][right], bid[:-1, :][down]])
    b = np.concatenate([bid[:, 1:][right], bid[1:, :][down]])
    # Horizontal tree edges slightly cheaper: long straight spines, fewer turns when covering.
    wts = np.concatenate([np.full(int(right.sum()), 1.0), np.full(int(down.sum()), 1.001)])
    if n > 1:
        g = csr_matrix((wts, (a, b)), shape=(n, n))
        tree = minimum_spanning_tree(g).tocoo()
        if tree.nnz != n - 1:
            return None  # the blocks are not connected
        t_a, t_b = tree.row, tree.col
    else:
        t_a = t_b = np.zeros(0, dtype=np.int64)
    br, bc = np.argwhere(full).T
    # Each block starts as a 4-cycle of its cells; a tree edge between two blocks swaps the
    # two facing sides for two bridging edges, merging the cycles (a tree keeps it one cycle).
    adj: dict[Cell, set[Cell]] = {}

    def link(p: Cell, q: Cell) -> None:
        adj.setdefault(p, set()).add(q)
        adj.setdefault(q, set()).add(p)

    def unlink(p: Cell, q: Cell) -> None:
        adj[p].discard(q)
        adj[q].discard(p)

    def cells_of(i: int) -> tuple[Cell, Cell, Cell, Cell]:
        r0, c0 = dr + 2 * int(br[i]), dc + 2 * int(bc[i])
        return (r0, c0), (r0, c0 + 1), (r0 + 1, c0 + 1), (r0 + 1, c0)

    for i in range(n):
        tl, tr, brc, bl = cells_of(i)
        link(tl, tr)
        link(tr, brc)
        link(brc, bl)
        link(bl, tl)
    for i, j in zip(t_a.tolist(), t_b.tolist(), strict=True):
        if (br[i], bc[i]) > (br[j], bc[j]):
            i, j = j, i
        _, atr, abr, abl = cells_of(i)
        btl, btr, _, bbl = cells_of(j)
        if br[i] == br[j]:  # j right of i
            unlink(atr, abr)
            unlink(btl, bbl)
            link(atr, btl)
            link(abr, bbl)
        else:  # j below i
            unlink(abl, abr)
            unlink(btl, btr)
            link(abl, btl)
            link(abr, btr)
    first = min(adj)
    cycle = [first]
    prev, cur = first, min(adj[first])
    while cur != first:
        cycle.append(cur)
        a_, b_ = adj[cur]
        prev, cur = cur, (b_ if a_ == prev else a_)
    if len(cycle) != 4 * n:
        return None
    return cycle


def _open_from_cycle(lat: _Lattice, cycle: list[Cell], start: int) -> list[list[int]]:
    """Open paths: walk from start to the nearest cycle cell, then round the cycle (both ways)."""
    idx = [lat.idx(r, c) for r, c in cycle]
    pos = {v: i for i, v in enumerate(idx)}
    if start in pos:
        entries = [pos[start]]
        lead = [start]
    else:
        d = lat.grid.bfs(lat.cell(start))
        cyc = np.asarray(cycle)
        dist = d[cyc[:, 0], cyc[:, 1]]
        best = int(dist.min())
        entries = np.flatnonzero(dist == best).tolist()[:4]
        lead = []
    out = []
    n = len(idx)
    for e in entries:
        head = lead if lead else lat.route(start, idx[e])
        assert head is not None
        fwd = [idx[(e + t) % n] for t in range(n)]
        bwd = [idx[(e - t) % n] for t in range(n)]
        out.append(head[:-1] + fwd)
        out.append(head[:-1] + bwd)
    return out
