"""Finds TSP orders for sparse subsets of cells, each an open path from the robot's start
through the cells that minimises the sum of geodesic step distances, by fast-tsp (the default),
the paper's nearest neighbour, or LKH-3 (a benchmark peer); open paths are pinned at the start
by a dummy city on a closed-tour matrix.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import numpy.typing as npt

from planner.grid import Grid
from planner.lattice import _check_reachable, _check_start, _region_mask

Cell = tuple[int, int]
TspMethod = Literal["default", "paper", "lkh"]

PAPER_START_CITIES = 8
"""Start cities tried by the paper's nearest neighbour (the paper tries all of them)."""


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
