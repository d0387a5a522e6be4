"""Where in each cleaning cell the robot drives — hugging walls and machines.

A robot that drives through the *centres* of 0.4 m cells never brings its cleaning head
(0.30 m wide under the axle) closer to a machine than the edge of the last free cell, which
depending on how the grid falls on the floor is anything from 0.05 to 0.45 m.  That band is
where a factory's dirt collects (it falls off the machines), and a run that only visited
centres left more than half of the cleanable floor's dirt in it.

:func:`sweep_points` moves the point a cell is driven through, for cells that border an
obstacle, towards that obstacle as far as the robot fits with ``margin`` to spare — measured
from the point to the nearest obstacle pixel's edge — and keeps it inside the cell, so
``cell_of`` of the point is still the cell.  A cell whose centre lies closer to an obstacle
than that moves the other way, to the nearest point of the cell with the margin.  Cells in
the open, near a dock or near a no-go zone keep their centre: the dock needs its approach
straight, and a drop-off is not in the laser's map.

A point moved towards a wall by ``s`` takes its inlet ``s`` away from the cell's far side: a
lane beside it that keeps its centre leaves a strip never under the inlet (measured on the
factory's arm (c): 29 % of the floor 30-50 cm from the machines never passed, against 7 %
at 15-30 cm; the dirt left there was 5.6 of the 14.8 points left).  So the lane beside a
moved point follows it (:func:`_follow`), as far as the lanes' overlap (inlet width less cell
size) lets each next lane stay joined to the one after: with lanes exactly as wide as the
inlet there is no overlap to spend and the strip cannot be closed by moving points, only by
another pass.

Candidate points lie on the map's pixel lattice round the cell's centre, so the clearance a
point keeps is the margin plus up to a pixel, depending on how the grid falls on the map
(docs/physics.md §5).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from planner.grid import Grid

F64 = npt.NDArray[np.float64]
Rect = tuple[float, float, float, float]

#: Smallest shift worth making (m): below it the centre does as well.
MIN_SHIFT_M = 0.03
#: The point stays this far inside its cell's edges (m), so it never reads as a neighbour.
INSIDE_M = 0.04
#: The Create 2's main head (inlet) width (m), under the axle.
INLET_WIDTH_M = 0.30


def sweep_points(
    grid: Grid,
    occupancy: npt.NDArray[np.int8],
    resolution: float,
    origin: tuple[float, float] | tuple[float, float, float],
    *,
    robot_radius: float,
    margin: float = 0.05,
    avoid: Iterable[tuple[float, float]] = (),
    avoid_radius: float = 0.8,
    keepout: Iterable[Rect] = (),
    keepout_clear: float = 0.6,
    reach: float = 0.0,
    inlet_width: float = INLET_WIDTH_M,
) -> F64:
    """Per cell (rows, cols, 2): the (x, y) the robot drives through; the centre unless moved.

    ``occupancy`` is a ROS int8 map (row 0 at the bottom; 0 free, anything else an obstacle
    or unknown).  ``avoid`` are points (docks) within ``avoid_radius`` of which cells keep
    their centre, as do cells within ``keepout_clear`` of a ``keepout`` rectangle.

    ``reach`` (m) lets the point leave its cell by up to that much across an edge shared
    with a cell the grid does not hold (partly covered by a machine, or off the map): the
    grid keeps only wholly free cells, so the floor of those partial cells — a band up to a
    cell wide along every machine — is otherwise never under the head.  Never across an edge
    to a held cell: that floor is its own cell's.  With ``reach`` > 0 ``cell_of`` of a point
    may be such a partial neighbour.

    ``inlet_width`` (m) is the head's width: the lanes beside a moved point follow it by what
    their overlap (``inlet_width`` less the cell size) cannot absorb (module docstring).
    """
    for name, v in (
        ("resolution", resolution),
        ("robot_radius", robot_radius),
        ("margin", margin),
        ("avoid_radius", avoid_radius),
        ("keepout_clear", keepout_clear),
        ("reach", reach),
        ("inlet_width", inlet_width),
    ):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be in [0, inf), got {v!r}")
    if resolution <= 0:
        raise ValueError(f"resolution must be in (0, inf) m, got {resolution!r}")
    occ = np.asarray(occupancy)
    if occ.ndim != 2:
        raise ValueError(f"occupancy must be a 2-D map, got shape {occ.shape}")
    clearance = _clearance(occ, resolution, origin)
    need = robot_radius + margin

    cs = grid.cell_size
    out = np.zeros((grid.rows, grid.cols, 2))
    for r in range(grid.rows):
        for c in range(grid.cols):
            out[r, c] = grid.center_of(r, c)
    # Candidate offsets inside a cell, on the map's pixel lattice.
    half = 0.5 * cs - INSIDE_M
    far = 0.5 * cs + reach
    # On the lattice round the centre; the per-cell bounds below cut it to the cell (or past
    # an edge to a partial neighbour).
    n = int(np.floor(far / resolution + 1e-9))
    steps = np.arange(-n, n + 1) * resolution
    dx, dy = np.meshgrid(steps, steps)
    dx, dy = dx.ravel(), dy.ravel()
    at_centre = int(np.flatnonzero((dx == 0.0) & (dy == 0.0))[0])  # the lattice holds it
    avoid_pts = [(float(x), float(y)) for x, y in avoid]
    rects = [tuple(float(v) for v in r) for r in keepout]
    free = grid.free
    # By a dock or a no-go zone: keeps its centre, and no lane follows into it.
    fixed = np.zeros(free.shape, dtype=bool)
    for r, c in np.argwhere(free):
        cx, cy = out[r, c]
        fixed[r, c] = any(
            (cx - ax) ** 2 + (cy - ay) ** 2 <= avoid_radius**2 for ax, ay in avoid_pts
        ) or any(
            x0 - keepout_clear <= cx <= x1 + keepout_clear
            and y0 - keepout_clear <= cy <= y1 + keepout_clear
            for x0, y0, x1, y1 in rects
        )

    def held(nr: int, nc: int) -> bool:
        return 0 <= nr < grid.rows and 0 <= nc < grid.cols and bool(free[nr, nc])

    for r, c in np.argwhere(free):
        r, c = int(r), int(c)
        # Row r - 1 is north (+y), column c + 1 east (+x).
        north, south, west, east = held(r - 1, c), held(r + 1, c), held(r, c - 1), held(r, c + 1)
        if north and south and west and east:
            continue  # open floor on every side: no wall or machine to come closer to
        if reach > 0:
            lo_x, hi_x = -(half if west else far), half if east else far
            lo_y, hi_y = -(half if south else far), half if north else far
            box = (
                (dx >= lo_x - 1e-9)
                & (dx <= hi_x + 1e-9)
                & (dy >= lo_y - 1e-9)
                & (dy <= hi_y + 1e-9)
            )
        else:
            box = (np.abs(dx) <= half + 1e-9) & (np.abs(dy) <= half + 1e-9)
        cx, cy = out[r, c]
        if fixed[r, c]:
            continue
        if reach > 0:
            # Never off the grid (its partial top and right strips are dropped): every point
            # still has a cell, held or not.
            gx, gy = grid.origin
            box &= (cx + dx >= gx + INSIDE_M) & (cx + dx <= gx + grid.cols * cs - INSIDE_M)
            box &= (cy + dy >= gy + INSIDE_M) & (cy + dy <= gy + grid.rows * cs - INSIDE_M)
        d = clearance(cx + dx, cy + dy)
        centre_d = float(d[at_centre])
        ok = (d >= need) & box
        if not ok.any():
            continue  # the robot fits nowhere in reach with the margin: leave the centre
        if centre_d < need:
            # Closer to an obstacle than the margin at the centre: the nearest point inside
            # the cell that has it.  (A robot driving past a machine with no play bumps it,
            # skips the cell after its retries, and the next clean round tries it again.)
            inner = ok & (np.abs(dx) <= half + 1e-9) & (np.abs(dy) <= half + 1e-9)
            if inner.any():
                k = int(np.argmin(np.where(inner, np.hypot(dx, dy), np.inf)))
                out[r, c] = (cx + dx[k], cy + dy[k])
            continue
        # Closest to an obstacle while it fits; of equals, the one nearest the centre.
        key = np.where(ok, d, np.inf) + 1e-6 * np.hypot(dx, dy)
        k = int(np.argmin(key))
        if centre_d - d[k] >= MIN_SHIFT_M:
            out[r, c] = (cx + dx[k], cy + dy[k])
    overlap = inlet_width - cs
    if overlap > 1e-6:  # lanes exactly as wide as the inlet: nothing to spend
        _follow(grid, out, fixed, overlap, half, lambda x, y: clearance(x, y) >= need)
    return out


def strip_cells(
    grid: Grid,
    points: F64,
    occupancy: npt.NDArray[np.int8],
    resolution: float,
    origin: tuple[float, float] | tuple[float, float, float],
    *,
    robot_radius: float,
    margin: float,
    min_strip: float,
    inlet_width: float = INLET_WIDTH_M,
) -> npt.NDArray[np.bool_]:
    """The cells whose moved point leaves a strip of their own floor at least ``min_strip``
    wide out of the inlet's reach, and whose centre the robot fits at with ``margin``.

    Driven through a point moved ``s`` towards a wall along an axis, the inlet spans
    ``s - (inlet_width - cell) / 2`` less of the cell's far side than from the centre; the
    lane beside it covers its own cell, not that strip (module docstring).  A second pass
    through the centre sweeps it.  A point moved *away* from an obstacle (the centre too
    close to it) has no strip worth a pass: its far side is where the robot does not fit.
    """
    if not (np.isfinite(min_strip) and min_strip > 0):
        raise ValueError(f"min_strip must be in (0, inf) m, got {min_strip!r}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape != (grid.rows, grid.cols, 2):
        raise ValueError(f"points must have shape {(grid.rows, grid.cols, 2)}, got {pts.shape}")
    clearance = _clearance(np.asarray(occupancy), resolution, origin)
    need = robot_radius + margin
    cs = grid.cell_size
    out = np.zeros((grid.rows, grid.cols), dtype=bool)
    cells = np.argwhere(grid.free)
    if not len(cells):
        return out
    centres = np.array([grid.center_of(int(r), int(c)) for r, c in cells])
    moved = pts[cells[:, 0], cells[:, 1]]
    strip = np.abs(moved - centres).max(axis=1) - 0.5 * (inlet_width - cs)
    at_centre = clearance(centres[:, 0], centres[:, 1])
    at_point = clearance(moved[:, 0], moved[:, 1])
    keep = (strip >= min_strip - 1e-9) & (at_centre >= need) & (at_point < at_centre)
    out[cells[keep, 0], cells[keep, 1]] = True
    return out


def _follow(
    grid: Grid,
    out: F64,
    fixed: npt.NDArray[np.bool_],
    overlap: float,
    half: float,
    fits: Callable[[F64, F64], npt.NDArray[np.bool_]],
) -> None:
    """Moves the lanes beside every moved point after it, in place (module docstring).

    A point moved by ``s`` along an axis leaves its inlet's far edge ``s`` inside its cell;
    the next cell back along that axis must come ``s - overlap`` after it for its inlet to
    meet that edge, the one after that ``s - 2 overlap``, and so on until nothing is left to
    make up.  A cell keeps its own point when it is fixed (dock, no-go zone), moved the other
    way already (a corridor between two walls: both cannot be met), moved as far already, or
    the robot would not fit there; and no point leaves ``half`` of its centre.
    """
    centres = np.zeros_like(out)
    for r in range(grid.rows):
        for c in range(grid.cols):
            centres[r, c] = grid.center_of(r, c)
    moved = out - centres  # the sweep's own shifts, which start the chains
    # (axis of the point, step in (row, col) against a positive shift): x grows with the
    # column, y against the row.
    for axis, back in ((0, (0, -1)), (1, (1, 0))):
        for r, c in np.argwhere(grid.free):
            s = float(moved[r, c, axis])
            if abs(s) < MIN_SHIFT_M:
                continue
            sign = 1.0 if s > 0 else -1.0
            dr, dc = back[0] * int(sign), back[1] * int(sign)
            need = abs(s) - overlap
            nr, nc = int(r) + dr, int(c) + dc
            while need > 1e-9 and grid.is_free(nr, nc) and not fixed[nr, nc]:
                own = float(out[nr, nc, axis] - centres[nr, nc, axis]) * sign
                if own < -1e-9 or own >= need - 1e-9:
                    break
                t = min(need, half)
                p = out[nr, nc].copy()
                p[axis] = centres[nr, nc, axis] + sign * t
                if not bool(fits(p[:1], p[1:])[0]):
                    break
                out[nr, nc] = p
                need = t - overlap
                nr, nc = nr + dr, nc + dc


def _clearance(
    occ: npt.NDArray[np.int8],
    resolution: float,
    origin: tuple[float, float] | tuple[float, float, float],
) -> Callable[[F64, F64], F64]:
    """From points (x, y) to the nearest obstacle pixel's edge (m); -1 off the map."""
    ox, oy = float(origin[0]), float(origin[1])
    # The nearest non-free pixel to every pixel; a point's clearance is its distance to that
    # pixel's square (the transform's own figure, centre to centre, is up to a pixel more:
    # placed by it, 72 of the factory's 609 points had under 3 cm of play, one lay inside a
    # machine).
    _, nearest = ndimage.distance_transform_edt(occ == 0, return_indices=True)
    near_r, near_c = nearest[0], nearest[1]

    def clearance(x: F64, y: F64) -> F64:
        px = np.floor((x - ox) / resolution).astype(np.int64)
        py = np.floor((y - oy) / resolution).astype(np.int64)
        inside = (px >= 0) & (px < occ.shape[1]) & (py >= 0) & (py < occ.shape[0])
        out = np.full(x.shape, -1.0)
        qx = ox + (near_c[py[inside], px[inside]] + 0.5) * resolution
        qy = oy + (near_r[py[inside], px[inside]] + 0.5) * resolution
        h = 0.5 * resolution
        out[inside] = np.hypot(
            np.maximum(np.abs(x[inside] - qx) - h, 0.0), np.maximum(np.abs(y[inside] - qy) - h, 0.0)
        )
        return out

    return clearance
