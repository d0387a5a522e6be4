"""The dirt model of the store's readings, re-filed on today's cells."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.runtime.store import CellSeries
from planner.dirt import DirtModel
from planner.grid import Grid

F64 = npt.NDArray[np.float64]


def model_of_history(grid: Grid, series: CellSeries, session_gap: float) -> DirtModel:
    """The dirt model of the stored readings on today's cells (see :func:`history_events`)."""
    cells, times, values = history_events(grid, series)
    return DirtModel.from_events(
        (grid.rows, grid.cols), cells, times, values, session_gap=session_gap
    )


def history_events(grid: Grid, series: CellSeries) -> tuple[npt.NDArray[np.int64], F64, F64]:
    """The stored readings as passes of today's cells: (cells (K, 2), times, values).

    A reading that knows its cell's centre and size is spread over the cells of ``grid``
    its cell's square overlaps, each getting the share of the reading that its overlap is of
    the square: dirt per square metre is kept, so 0.4 m readings plan 0.3 m cells (and a
    grid laid elsewhere) at the density they measured.  A reading with a centre and no size
    (schema 2) goes whole to the cell holding the centre, one with neither (schema 1) to its
    stored (row, col).  Floor off today's grid is dropped, and shares of one cell at one time
    are summed into one pass."""
    n = len(series)
    if n == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0), np.zeros(0)
    cells = history_cells(grid, series)
    times = np.asarray(series.times, dtype=np.float64)
    values = np.asarray(series.values, dtype=np.float64)
    sized = np.zeros(n, dtype=np.bool_)
    if series.xy is not None and series.cell_m is not None:
        xy = np.asarray(series.xy, dtype=np.float64).reshape(-1, 2)
        size = np.asarray(series.cell_m, dtype=np.float64)
        sized = np.isfinite(xy).all(axis=1) & np.isfinite(size) & (size > 0)
    parts = [(cells[~sized], times[~sized], values[~sized])]
    if sized.any():
        parts.append(_spread(grid, xy[sized], size[sized], times[sized], values[sized]))
    c = np.concatenate([p[0] for p in parts])
    t = np.concatenate([p[1] for p in parts])
    v = np.concatenate([p[2] for p in parts])
    ok = (c[:, 0] >= 0) & (c[:, 0] < grid.rows) & (c[:, 1] >= 0) & (c[:, 1] < grid.cols)
    c, t, v = c[ok], t[ok], v[ok]
    if not len(t):
        return c, t, v
    keys = np.column_stack([c.astype(np.float64), t])
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    summed: F64 = np.bincount(inverse.ravel(), weights=v, minlength=len(uniq)).astype(np.float64)
    out_t: F64 = uniq[:, 2].astype(np.float64)
    return uniq[:, :2].astype(np.int64), out_t, summed


def _spread(
    grid: Grid, xy: F64, size: F64, times: F64, values: F64
) -> tuple[npt.NDArray[np.int64], F64, F64]:
    """Each reading's square (centre ``xy``, side ``size``) cut by ``grid``'s cells: the
    cells it overlaps, with the reading times the overlap's share of the square."""
    side = grid.cell_size
    ox, oy = grid.origin
    k = math.ceil(float(size.max()) / side) + 1  # cells a square spans per axis, at most
    steps = np.arange(k)

    def axis(lo: F64, hi: F64, origin: float) -> tuple[npt.NDArray[np.int64], F64]:
        first = np.floor((lo - origin) / side).astype(np.int64)
        idx = first[:, None] + steps[None, :]
        edge = origin + idx * side
        overlap = np.minimum(hi[:, None], edge + side) - np.maximum(lo[:, None], edge)
        return idx, np.clip(overlap, 0.0, None)

    half = 0.5 * size
    col, wx = axis(xy[:, 0] - half, xy[:, 0] + half, ox)
    up, wy = axis(xy[:, 1] - half, xy[:, 1] + half, oy)  # counted from the bottom, as y
    share = wy[:, :, None] * wx[:, None, :] / (size * size)[:, None, None]
    # Float slivers where the lattices line up are not floor: a share within 1e-9 of all or
    # nothing is all or nothing, so a reading on today's own grid stays whole.
    share = np.where(share > 1.0 - 1e-9, 1.0, share)
    keep = share > 1e-9
    n = len(times)
    rows = np.broadcast_to((grid.rows - 1 - up)[:, :, None], (n, k, k))
    cols = np.broadcast_to(col[:, None, :], (n, k, k))
    cells = np.column_stack([rows[keep], cols[keep]]).astype(np.int64)
    t = np.broadcast_to(times[:, None, None], (n, k, k))[keep]
    v = (values[:, None, None] * share)[keep]
    return cells, t, v


def history_cells(grid: Grid, series: CellSeries) -> npt.NDArray[np.int64]:
    """The cell of ``grid`` each stored observation belongs to: the one holding the centre
    it was recorded at (``series.xy``), so readings follow the floor when a new map lays its
    cells elsewhere; (row, col) as stored where no centre was recorded (schema 1 rows).
    (-1, -1) for a centre off this grid."""
    cells = np.array(series.cells, dtype=np.int64).reshape(-1, 2)
    if series.xy is None or not len(cells):
        return cells
    xy = np.asarray(series.xy, dtype=np.float64)
    has = np.isfinite(xy).all(axis=1)
    if not has.any():
        return cells
    out = cells.copy()
    out[has] = grid.cells_of(xy[has, 0], xy[has, 1])
    return out


@dataclass(frozen=True)
class MissionCellDirt:
    """What one mission read on one cell: the dirt (summed over its passes) and the passes."""

    mission_id: int
    started_t: float
    dirt: float
    passes: int


def cell_dirt_by_mission(
    grid: Grid,
    series: CellSeries,
    missions: Sequence[Mapping[str, Any]],
    cell: tuple[int, int],
    last: int = 10,
) -> list[MissionCellDirt]:
    """The dirt read on ``cell`` of today's grid in each of the ``last`` missions (the store's
    rows ``{"id", "started_t", "ended_t"}``), oldest first: the readings filed on today's cells
    as the planner sees them (:func:`history_events`), counted to the mission whose span holds
    their time (a mission still running, ``ended_t`` None, spans up to now)."""
    r, c = cell
    if not (0 <= r < grid.rows and 0 <= c < grid.cols):
        raise ValueError(f"cell {cell!r} is off the grid ({grid.rows} x {grid.cols})")
    if last < 1:
        raise ValueError(f"last must be >= 1, got {last!r}")
    chosen = sorted(missions, key=lambda m: float(m["started_t"]))[-last:]
    cells, times, values = history_events(grid, series)
    here = (cells[:, 0] == r) & (cells[:, 1] == c) if len(cells) else np.zeros(0, np.bool_)
    t, v = times[here], values[here]
    out = []
    for m in chosen:
        t0 = float(m["started_t"])
        t1 = math.inf if m.get("ended_t") is None else float(m["ended_t"])
        inside = (t >= t0) & (t <= t1)
        out.append(MissionCellDirt(int(m["id"]), t0, float(v[inside].sum()), int(inside.sum())))
    return out
