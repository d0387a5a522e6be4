"""Per-region tours — an open 4-connected path from a robot's start through every
cell of its region, plus TSP orders for sparse dirty-cell subsets.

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
  jump moved to where they fit, either way round). Turns are the secondary objective
  (``moves + turn_weight × turns``). Regions that are not 4-connected in themselves are also
  solved as a TSP over their cells with fast-tsp on a geodesic distance matrix when small
  (exact up to 20 cells) or when the caller grants a ``time_limit``.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import minimum_spanning_tree

from planner.grid import Grid

Cell = tuple[int, int]
Method = Literal["default", "paper"]
TspMethod = Literal["default", "paper", "lkh"]

PAPER_START_CITIES = 8
"""Start cities tried by the paper's nearest neighbour (the paper tries all of them)."""

SUBSET_TSP_MAX_CELLS = 1500
"""Largest disconnected region solved as a TSP over a dense geodesic matrix."""

LOCAL_RADIUS = 40
"""2-opt only reconnects cells this close (Manhattan), each try a bounded search: on ragged
floor plans the walk leaves pockets behind and returns to them over long jumps, which only
reconnections this far apart repair (on the IPA plans a radius of 4 left 1-2.5 % more moves)."""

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


# -- the padded flat lattice the walks run on ----------------------------------------------
class _Lattice:
    """Free cells as a flat padded Python list: neighbour lookups without bounds checks."""

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        self.w = grid.cols + 2
        padded = np.zeros((grid.rows + 2, grid.cols + 2), dtype=np.bool_)
        padded[1:-1, 1:-1] = grid.free
        self.free: list[bool] = padded.ravel().tolist()
        w = self.w
        self.up, self.down, self.left, self.right = -w, w, -1, 1

    def idx(self, r: int, c: int) -> int:
        return (r + 1) * self.w + (c + 1)

    def cell(self, i: int) -> Cell:
        return (i // self.w - 1, i % self.w - 1)

    def flat_mask(self, mask: npt.NDArray[np.bool_]) -> list[bool]:
        padded = np.zeros((self.grid.rows + 2, self.grid.cols + 2), dtype=np.bool_)
        padded[1:-1, 1:-1] = mask
        out: list[bool] = padded.ravel().tolist()
        return out

    def route(self, a: int, b: int, limit: int | None = None) -> list[int] | None:
        """Shortest free route a..b inclusive (A* with the Manhattan bound, which is exact on
        a 4-connected grid without walls), or None if longer than ``limit`` or unreachable."""
        if a == b:
            return [a]
        free = self.free
        w = self.w
        offs = (self.up, self.down, self.left, self.right)
        br, bc = divmod(b, w)

        def h(v: int) -> int:
            vr, vc = divmod(v, w)
            return abs(vr - br) + abs(vc - bc)

        if limit is not None and h(a) > limit:
            return None
        g = {a: 0}
        parent = {a: a}
        # Ties on f go to the deeper node (larger g) so open corridors are followed straight.
        heap = [(h(a), 0, a)]
        while heap:
            _, neg_g, u = heapq.heappop(heap)
            gu = -neg_g
            if gu != g[u]:
                continue
            if u == b:
                out = [b]
                while out[-1] != a:
                    out.append(parent[out[-1]])
                return out[::-1]
            gv = gu + 1
            for o in offs:
                v = u + o
                if free[v] and gv < g.get(v, 1 << 60):
                    fv = gv + h(v)
                    if limit is not None and fv > limit:
                        continue
                    g[v] = gv
                    parent[v] = u
                    heapq.heappush(heap, (fv, -gv, v))
        return None

    def dist(self, a: int, b: int, limit: int) -> int | None:
        r = self.route(a, b, limit)
        return None if r is None else len(r) - 1


# -- argument handling ---------------------------------------------------------------------
def _region_mask(grid: Grid, cells: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    arr = np.asarray(cells)
    if arr.dtype == np.bool_:
        if arr.shape != grid.free.shape:
            raise ValueError(
                f"cells mask must have the grid's shape {grid.free.shape}, got {arr.shape}"
            )
        mask = arr.copy()
    else:
        arr = arr.astype(np.int64).reshape(-1, 2) if arr.size else np.zeros((0, 2), np.int64)
        if arr.size and (
            arr[:, 0].min() < 0
            or arr[:, 0].max() >= grid.rows
            or arr[:, 1].min() < 0
            or arr[:, 1].max() >= grid.cols
        ):
            raise ValueError(
                f"cells must lie in rows [0, {grid.rows - 1}] and cols [0, {grid.cols - 1}]"
            )
        mask = np.zeros(grid.free.shape, dtype=np.bool_)
        mask[arr[:, 0], arr[:, 1]] = True
    if np.any(mask & ~grid.free):
        r, c = np.argwhere(mask & ~grid.free)[0]
        raise ValueError(f"cells include the blocked cell {(int(r), int(c))}")
    return mask


def _check_start(grid: Grid, start: Cell) -> Cell:
    r, c = int(start[0]), int(start[1])
    if not (0 <= r < grid.rows and 0 <= c < grid.cols):
        raise ValueError(
            f"start must lie in rows [0, {grid.rows - 1}] and cols [0, {grid.cols - 1}], got {start}"
        )
    if not grid.free[r, c]:
        raise ValueError(f"start {(r, c)} is a blocked cell")
    return (r, c)


def _check_reachable(grid: Grid, mask: npt.NDArray[np.bool_], start: Cell) -> None:
    reach = grid.bfs(start) >= 0
    if np.any(mask & ~reach):
        r, c = np.argwhere(mask & ~reach)[0]
        raise ValueError(f"cell {(int(r), int(c))} is not reachable from start {start}")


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
        cells_p = [lat.cell(i) for i in p]
        return path_length(cells_p) + turn_weight * path_turns(cells_p)

    if method == "paper":
        candidates = _paper_walks(lat, region, mask, s)
        best = min(candidates, key=score)
        return [lat.cell(i) for i in best]

    candidates = []
    cycle = _stc_cycle(grid, mask)
    if cycle is not None:
        candidates.extend(_open_from_cycle(lat, cycle, s))
    else:
        n_components = int(ndimage.label(mask, structure=_FOUR)[1])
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
    best = min(candidates, key=score)
    return [lat.cell(i) for i in best]


_FOUR = ndimage.generate_binary_structure(2, 1)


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
    while remaining:
        best = -1
        best_key: tuple[int, int, int] | None = None
        for rank, o in enumerate(offs):
            n = cur + o
            if unvisited[n]:
                key = (
                    deg[n] if warnsdorff else 0,
                    0 if (straight and o == heading) else 1,
                    rank,
                )
                if best_key is None or key < best_key:
                    best_key, best = key, n
        if best >= 0:
            heading = best - cur
            path.append(best)
            visit(best)
            cur = best
            continue
        # Stuck: breadth-first to the nearest layer holding unvisited cells.
        parent = {cur: cur}
        frontier = [cur]
        target = -1
        while frontier and target < 0:
            nxt = []
            found: list[int] = []
            for u in frontier:
                for o in offs:
                    v = u + o
                    if free[v] and v not in parent:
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


# -- local search on the visit order -------------------------------------------------------
def _two_opt(lat: _Lattice, path: list[int], region: list[bool], start: int) -> list[int]:
    """2-opt over the order of first visits with geodesic costs, moves drawn from neighbour
    lists at jumps only (most steps already cost 1, so only jumps can improve)."""
    order: list[int] = []
    seen: set[int] = set()
    for v in path:
        if v not in seen and (region[v] or v == start):
            seen.add(v)
            order.append(v)
    if len(order) < 4:
        return path
    w = lat.w
    offs = (-w, w, -1, 1)

    def manhattan(a: int, b: int) -> int:
        return abs(a // w - b // w) + abs(a % w - b % w)

    pos = {v: i for i, v in enumerate(order)}
    first_at: dict[int, int] = {}
    for k, v in enumerate(path):
        if v in pos and v not in first_at:
            first_at[v] = k
    # Between successive first visits the walk follows shortest routes, so these are geodesic.
    cost = [first_at[order[i + 1]] - first_at[order[i]] for i in range(len(order) - 1)]
    improved = True
    passes = 0
    while improved and passes < 20:
        improved = False
        passes += 1
        i = 0
        while i < len(cost):
            if cost[i] <= 1:
                i += 1
                continue
            a, b = order[i], order[i + 1]
            done = False
            for o in offs:
                x = a + o
                p = pos.get(x)
                if p is None or p == i or p == i + 1:
                    continue
                if p > i + 1:
                    # edges (a,b),(x,y) -> (a,x),(b,y); reverse order[i+1..p]
                    if p == len(order) - 1:
                        gain = cost[i] - 1
                        if gain > 0:
                            _reverse(order, cost, pos, i + 1, p)
                            cost[i] = 1
                            done = True
                            break
                        continue
                    y = order[p + 1]
                    budget = cost[i] + cost[p] - 1 - 1
                    gap = manhattan(b, y)
                    if budget < gap or gap > LOCAL_RADIUS:
                        continue
                    d_by = lat.dist(b, y, min(budget, 2 * LOCAL_RADIUS))
                    if d_by is None:
                        continue
                    _reverse(order, cost, pos, i + 1, p)
                    cost[i] = 1
                    cost[p] = d_by
                    done = True
                    break
                else:
                    # p < i: edges (x,x+),(a,b) -> (x,a),(x+,b); reverse order[p+1..i]
                    xp = order[p + 1]
                    budget = cost[p] + cost[i] - 1 - 1
                    gap = manhattan(xp, b)
                    if budget < gap or gap > LOCAL_RADIUS:
                        continue
                    d_xb = lat.dist(xp, b, min(budget, 2 * LOCAL_RADIUS))
                    if d_xb is None:
                        continue
                    _reverse(order, cost, pos, p + 1, i)
                    cost[p] = 1
                    cost[i] = d_xb
                    done = True
                    break
            if done:
                improved = True
            i += 1
    return _expand(lat, order)


def _first_visits(path: Sequence[int], region: Sequence[bool], start: int) -> list[int]:
    """The start, then each region cell in the order the path first reaches it."""
    order = [start]
    seen = {start}
    for v in path:
        if region[v] and v not in seen:
            seen.add(v)
            order.append(v)
    return order


OR_OPT_SEGMENT = 3
"""Longest run of consecutive visits Or-opt moves elsewhere in the order."""

OR_OPT_PASSES = 8
"""Or-opt sweeps over the order at most (each sweep only looks next to jumps)."""


def _or_opt(lat: _Lattice, order: list[int]) -> list[int]:
    """Or-opt on the visit order with geodesic costs: move a run of up to OR_OPT_SEGMENT visits
    next to a jump to a place where it fits better, either way round. Only runs touching a
    jump can win (a run between unit steps frees at most what re-inserting it costs), and only
    places next to a grid neighbour of the run's ends are tried, so a sweep is cheap. Every
    move shortens the path, so the search ends; ``order[0]`` (the start) never moves."""
    w = lat.w
    offs = (-w, w, -1, 1)
    n = len(order)
    if n < 3:
        return order

    def dist(a: int, b: int, limit: int) -> int | None:
        if a == b:
            return 0
        if abs(a - b) == 1 or abs(a - b) == w:
            return 1 if limit >= 1 else None
        return lat.dist(a, b, limit)

    cost = [dist(order[i], order[i + 1], 1 << 30) or 0 for i in range(n - 1)]
    for _ in range(OR_OPT_PASSES):
        pos = {v: i for i, v in enumerate(order)}
        changed = False
        i = 1
        while i < len(order):
            moved = False
            for length in range(1, OR_OPT_SEGMENT + 1):
                s_, e_ = i, i + length - 1
                if e_ >= len(order):
                    break
                last = e_ == len(order) - 1
                before = cost[s_ - 1]
                after = 0 if last else cost[e_]
                if before <= 1 and after <= 1:
                    continue
                if last:
                    removal = before
                else:
                    d_pn = dist(order[s_ - 1], order[e_ + 1], before + after)
                    removal = before + after - (d_pn if d_pn is not None else before + after)
                inner = sum(cost[s_:e_])
                best = _best_insertion(order, cost, pos, s_, e_, removal, inner, offs, dist)
                if best is None:
                    continue
                j, flip, d_in, d_out = best
                seg = order[s_ : e_ + 1]
                seg_cost = cost[s_:e_]
                # cut the run out
                if last:
                    del order[s_:]
                    del cost[s_ - 1 :]
                else:
                    assert d_pn is not None
                    del order[s_ : e_ + 1]
                    del cost[s_ - 1 : e_]
                    cost[s_ - 1] = d_pn
                if j > e_:
                    j -= length
                if flip:
                    seg, seg_cost = seg[::-1], seg_cost[::-1]
                # insert between order[j] and order[j + 1] (or at the end)
                order[j + 1 : j + 1] = seg
                if j + 1 + length < len(order):  # the run went in before order[j + 1]
                    cost[j : j + 1] = [d_in, *seg_cost, d_out]
                else:
                    cost[j:j] = [d_in, *seg_cost]
                pos = {v: k for k, v in enumerate(order)}
                moved = changed = True
                break
            if not moved:
                i += 1
        if not changed:
            break
    return order


def _best_insertion(
    order: list[int],
    cost: list[int],
    pos: dict[int, int],
    s_: int,
    e_: int,
    removal: int,
    inner: int,
    offs: Sequence[int],
    dist: Callable[[int, int, int], int | None],
) -> tuple[int, bool, int, int] | None:
    """Where the run order[s_..e_] re-inserts for the largest saving below ``removal``:
    (j, flipped, cost in, cost out) to go between order[j] and order[j + 1], or None."""
    first, last_c = order[s_], order[e_]
    n = len(order)
    best: tuple[int, int, bool, int, int] | None = None  # saving, j, flip, in, out
    for end, other, flip_after in ((first, last_c, False), (last_c, first, True)):
        for o in offs:
            u = end + o
            j0 = pos.get(u)
            if j0 is None or s_ - 1 <= j0 <= e_:
                continue
            # u then the run entering at ``end`` (after u), or the run leaving at ``end`` then u
            for j, head, tail, flip in (
                (j0, end, other, flip_after),
                (j0 - 1, other, end, not flip_after),
            ):
                if j < 0 or s_ - 1 <= j <= e_:
                    continue
                a = order[j]
                b = order[j + 1] if j + 1 < n else None
                if b is not None and s_ <= pos[b] <= e_:
                    continue
                old = cost[j] if b is not None else 0
                budget = removal + old - inner - 1  # what in + out may cost for a saving
                d_in = dist(a, head, budget)
                if d_in is None:
                    continue
                d_out = 0
                if b is not None:
                    got = dist(tail, b, budget - d_in)
                    if got is None:
                        continue
                    d_out = got
                saving = removal - (d_in + inner + d_out - old)
                if saving > 0 and (best is None or saving > best[0]):
                    best = (saving, j, flip, d_in, d_out)
    if best is None:
        return None
    return best[1], best[2], best[3], best[4]


def _reverse(order: list[int], cost: list[int], pos: dict[int, int], lo: int, hi: int) -> None:
    """Reverse order[lo..hi] in place, keeping the inner edge costs and positions in step."""
    order[lo : hi + 1] = order[lo : hi + 1][::-1]
    cost[lo:hi] = cost[lo:hi][::-1]
    for k in range(lo, hi + 1):
        pos[order[k]] = k


def _expand(lat: _Lattice, order: Sequence[int]) -> list[int]:
    """Join an order of cells into a 4-connected path along shortest routes."""
    out = [order[0]]
    w = lat.w
    for v in order[1:]:
        u = out[-1]
        if v == u:
            continue
        if abs(v - u) == 1 or abs(v - u) == w:
            out.append(v)
            continue
        route = lat.route(u, v)
        if route is None:
            raise ValueError(f"cell {lat.cell(v)} is not reachable from {lat.cell(u)}")
        out.extend(route[1:])
    return out


# -- TSP orders for sparse subsets ---------------------------------------------------------
def tsp_order(
    grid: Grid,
    cells: npt.ArrayLike,
    start: Cell,
    method: TspMethod = "default",
    *,
    time_limit: float | None = None,
) -> npt.NDArray[np.int64]:
    """Order region cells for an open path from ``start`` that minimises the sum of geodesic
    step distances between successive cells. Returns (k, 2) [row, col] (start excluded unless
    it is one of the cells, then it comes first).

    ``"default"``: fast-tsp (2-opt/Or-opt local search) on the geodesic matrix, with a dummy
    city pinning the open end at ``start``; tours of more than 20 cells depend on the time budget
    (``time_limit``, default 0.05 s + 0.5 ms per cell) and so are not bitwise reproducible.
    ``"paper"``: nearest neighbour from every start city (bounded to ``PAPER_START_CITIES``
    + the robot's start), best kept. ``"lkh"``: LKH-3 via elkai, a benchmark peer only.
    """
    if method not in ("default", "paper", "lkh"):
        raise ValueError(f"method must be 'default', 'paper' or 'lkh', got {method!r}")
    if time_limit is not None and not time_limit > 0:
        raise ValueError(f"time_limit must be in (0, inf) seconds or None, got {time_limit}")
    start = _check_start(grid, start)
    mask = _region_mask(grid, cells)
    _check_reachable(grid, mask, start)
    pts = np.argwhere(mask & ~_single(mask.shape, start))
    starts_inside = bool(mask[start])
    if len(pts) == 0:
        return np.array([start] if starts_inside else [], dtype=np.int64).reshape(-1, 2)
    nodes = np.vstack([np.array([start], dtype=np.int64), pts])
    d = grid.distance_matrix(nodes)
    if method == "paper":
        seq = _nn_open(d)
    elif method == "lkh":
        seq = _lkh_open(d)
    else:
        seq = _fast_tsp_open(d, time_limit if time_limit is not None else 0.05 + 0.0005 * len(pts))
    ordered = nodes[seq[1:]]
    if starts_inside:
        ordered = np.vstack([np.array([start], dtype=np.int64), ordered])
    return ordered.astype(np.int64)


def order_length(d: npt.NDArray[np.int64], seq: Sequence[int]) -> int:
    """Sum of ``d`` along an open sequence of node numbers."""
    s = np.asarray(seq, dtype=np.int64)
    return int(d[s[:-1], s[1:]].sum()) if len(s) > 1 else 0


def _single(shape: tuple[int, ...], cell: Cell) -> npt.NDArray[np.bool_]:
    m = np.zeros(shape, dtype=np.bool_)
    m[cell] = True
    return m


def _pinned(d: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """Closed-tour matrix whose optimum is the best open path from node 0: a dummy city costs
    nothing to reach from anywhere, and every edge at node 0 other than the dummy's costs an
    extra M > max(d), so the dummy always sits next to node 0."""
    n = d.shape[0]
    m = int(d.max()) + 1
    out = np.zeros((n + 1, n + 1), dtype=np.int64)
    out[:n, :n] = d
    out[0, 1:n] += m
    out[1:n, 0] += m
    return out


def _cut_at_dummy(cyc: Sequence[int], n: int) -> list[int]:
    """Turn a closed tour over n+1 cities (dummy = n) into the open path from node 0."""
    c = list(cyc)
    k = c.index(0)
    c = c[k:] + c[:k]
    if c[1] == n:  # dummy right after 0: walk the other way round
        c = [c[0], *c[:0:-1]]
    assert c[-1] == n
    return c[:-1]


def _fast_tsp_open(d: npt.NDArray[np.int64], budget: float) -> list[int]:
    import fast_tsp

    n = d.shape[0]
    if n <= 2:
        return list(range(n))
    big = _pinned(d)
    if int(big.max()) >= 65535:
        raise ValueError("geodesic distances exceed fast-tsp's 16-bit range")
    cyc = fast_tsp.find_tour(big.astype(np.int64).tolist(), duration_seconds=budget)
    return _cut_at_dummy(cyc, n)


def _lkh_open(d: npt.NDArray[np.int64]) -> list[int]:
    import elkai

    n = d.shape[0]
    if n <= 2:
        return list(range(n))
    cyc = elkai.DistanceMatrix(_pinned(d).tolist()).solve_tsp()
    if len(cyc) == n + 2:  # elkai repeats the first city at the end
        cyc = cyc[:-1]
    return _cut_at_dummy(cyc, n)


def _nn_open(d: npt.NDArray[np.int64]) -> list[int]:
    """The paper's nearest neighbour: a closed NN tour from each bounded start city, each
    opened at the cheapest place to attach node 0; plus the plain NN from node 0."""
    n = d.shape[0]
    best: list[int] | None = None
    best_len = -1
    picks = np.unique(np.linspace(1, n - 1, num=min(PAPER_START_CITIES, n - 1)).astype(int))
    for city in [0, *picks.tolist()]:
        seq = _nn_from(d, city)
        if city != 0:
            # seq is a cycle over all nodes incl. 0; drop 0 and open the rest where it is
            # cheapest to come in from node 0.
            cyc = [v for v in seq if v != 0]
            m = len(cyc)
            arr = np.asarray(cyc)
            # entering at cyc[k] and leaving out the edge (cyc[k-1], cyc[k])
            enter = d[0, arr] - d[np.roll(arr, 1), arr]
            k = int(np.argmin(enter))
            seq = [0] + [cyc[(k + t) % m] for t in range(m)]
        length = order_length(d, seq)
        if best is None or length < best_len:
            best, best_len = seq, length
    assert best is not None
    return best


def _nn_from(d: npt.NDArray[np.int64], first: int) -> list[int]:
    n = d.shape[0]
    left = np.ones(n, dtype=np.bool_)
    left[first] = False
    seq = [first]
    cur = first
    big = np.iinfo(np.int64).max
    for _ in range(n - 1):
        row = np.where(left, d[cur], big)
        cur = int(np.argmin(row))  # ties: the lowest index, i.e. row-major first
        left[cur] = False
        seq.append(cur)
    return seq
