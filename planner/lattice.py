"""Builds the lattice coverage walks and TSP orders run on, with a region's cells and start checked
against the grid, the free cells as a flat padded list with A* routes, and joining an order of
cells into a 4-connected path along shortest routes.
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from planner.grid import Grid

Cell = tuple[int, int]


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
        # (a, b) with a < b -> (steps, exact) or (a limit the distance exceeds, False)
        self._dist: dict[tuple[int, int], tuple[int, bool]] = {}

    def idx(self, r: int, c: int) -> int:
        return (r + 1) * self.w + (c + 1)

    def cell(self, i: int) -> Cell:
        return (i // self.w - 1, i % self.w - 1)

    def cells(self, order: Sequence[int]) -> list[Cell]:
        """:meth:`cell` of each index, in one numpy pass (a tour of 3,000 cells: 1 ms less)."""
        flat = np.asarray(order, dtype=np.int64)
        rows, cols = np.divmod(flat, self.w)
        return list(zip((rows - 1).tolist(), (cols - 1).tolist(), strict=True))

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
                    vr, vc = divmod(v, w)  # h(v), inlined: the search's hot loop
                    fv = gv + abs(vr - br) + abs(vc - bc)
                    if limit is not None and fv > limit:
                        continue
                    g[v] = gv
                    parent[v] = u
                    heapq.heappush(heap, (fv, -gv, v))
        return None

    def dist(self, a: int, b: int, limit: int) -> int | None:
        """Geodesic steps a..b, or None if more than ``limit`` (or unreachable). Remembered:
        the local searches ask for the same pairs again on every sweep (on a 3,000-cell region
        about three times each), and a route is a search. A None is remembered as a floor on
        the distance: a later, larger limit searches again."""
        key = (a, b) if a < b else (b, a)
        known = self._dist.get(key)
        if known is not None:
            d, exact = known
            if exact:
                return d if d <= limit else None
            if limit <= d:
                return None
        r = self.route(a, b, limit)
        if r is None:
            self._dist[key] = (limit, False)
            return None
        self._dist[key] = (len(r) - 1, True)
        return len(r) - 1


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


# -- joining an order of cells into a path ------------------------------------------------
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
