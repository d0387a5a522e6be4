"""Rasterises an occupancy image (a free-pixel mask) into a cleaning :class:`~planner.grid.Grid`,
at one whole-pixel placement of the cell lattice or at all of them.

Conventions as in :mod:`planner.grid`: row 0 is the top row, ``origin`` the world (x, y) of the
map's lower-left corner, as in ROS.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from planner.grid import Grid

BoolArray = npt.NDArray[np.bool_]


# -- rasterising an occupancy image to cleaning cells -------------------------------------
def from_occupancy(
    free_px: BoolArray,
    resolution: float,
    origin: tuple[float, float] | tuple[float, float, float] = (0.0, 0.0),
    cell_size: float = 0.4,
    robot_radius: float = 0.17,
    offset_px: tuple[int, int] = (0, 0),
) -> Grid:
    """Rasterise a free-pixel mask (row 0 = top) into cleaning cells of ``cell_size`` metres.

    The rule, exactly:

    1. Cells are aligned to the map's lower-left corner (the ROS origin) moved right and up by
       ``offset_px`` = (dx, dy) whole pixels; only whole cells are kept, so the ``dx`` pixel
       columns on the left, the ``dy`` pixel rows at the bottom and a partial strip at the top
       and right edges belong to no cell. A pixel belongs to the cell containing its centre.
    2. A pixel is *safe* when no non-free pixel centre lies within ``robot_radius`` of its
       centre, counting everything outside the image as non-free (the free set eroded by a
       disc of the robot's radius: where the robot's centre may be). Pixels outside the cells
       still count here: the lattice's placement does not change where the robot fits.
    3. A cell is free iff every pixel of its footprint is free, and the pixels nearest its
       centre (1, 2 or 4 of them) are safe, so the robot fits when centred on the cell even
       where ``robot_radius`` exceeds half a cell.

    The grid's origin is the lattice's lower-left corner, ``origin + offset_px * resolution``.
    The origin's yaw (a third element) is ignored, as AMCL does.
    """
    px = _check_raster(free_px, resolution, origin, cell_size, robot_radius)
    n = lattice_offsets(resolution, cell_size)
    dx, dy = offset_px
    if not all(isinstance(v, (int, np.integer)) and 0 <= v < n for v in (dx, dy)):
        raise ValueError(f"offset_px must be two whole pixels in 0..{n - 1}, got {offset_px}")
    return _cells(
        px, _safe_pixels(px, resolution, robot_radius), resolution, origin, cell_size, dx, dy
    )


def lattice_offsets(resolution: float, cell_size: float) -> int:
    """How many distinct whole-pixel placements a cell lattice has along each axis (the pixels
    across a cell, rounded up): ``offset_px`` of :func:`from_occupancy` runs over 0..n-1."""
    return max(1, math.ceil(cell_size / resolution - 1e-9))


def from_occupancy_placements(
    free_px: BoolArray,
    resolution: float,
    origin: tuple[float, float] | tuple[float, float, float] = (0.0, 0.0),
    cell_size: float = 0.4,
    robot_radius: float = 0.17,
) -> list[tuple[tuple[int, int], Grid]]:
    """:func:`from_occupancy` at every whole-pixel placement of the lattice, ``(offset_px,
    grid)`` with ``dy`` the outer loop: where the walls fall against the cells decides how many
    whole cells a map holds (a lattice half a cell off the machines loses a band along each).
    The distance transform, the costly part, is computed once for all of them."""
    px = _check_raster(free_px, resolution, origin, cell_size, robot_radius)
    safe = _safe_pixels(px, resolution, robot_radius)
    n = lattice_offsets(resolution, cell_size)
    out = []
    for dy in range(n):
        for dx in range(n):
            if not _whole_cells(px.shape[0] - dy, px.shape[1] - dx, cell_size / resolution):
                continue  # this placement leaves no whole cell
            out.append(((dx, dy), _cells(px, safe, resolution, origin, cell_size, dx, dy)))
    return out


def _check_raster(
    free_px: BoolArray,
    resolution: float,
    origin: tuple[float, float] | tuple[float, float, float],
    cell_size: float,
    robot_radius: float,
) -> BoolArray:
    px = np.asarray(free_px)
    if px.ndim != 2 or px.dtype != np.bool_:
        raise ValueError(f"free_px must be a 2-D bool array, got {px.dtype} {px.shape}")
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution must be in (0, inf) m/px, got {resolution}")
    if not (math.isfinite(cell_size) and cell_size >= resolution):
        raise ValueError(f"cell_size must be in [{resolution}, inf) m, got {cell_size}")
    if not (math.isfinite(robot_radius) and robot_radius >= 0):
        raise ValueError(f"robot_radius must be in [0, inf) m, got {robot_radius}")
    if len(origin) not in (2, 3):
        raise ValueError(f"origin must be (x, y) or (x, y, yaw), got {origin}")
    h, w = px.shape
    if not _whole_cells(h, w, cell_size / resolution):
        raise ValueError(
            f"map of {w}x{h} px at {resolution} m/px is smaller than one {cell_size} m cell"
        )
    return px


def _whole_cells(h: int, w: int, ratio: float) -> bool:
    return math.floor(w / ratio + 1e-9) >= 1 and math.floor(h / ratio + 1e-9) >= 1


def _safe_pixels(px: BoolArray, resolution: float, robot_radius: float) -> BoolArray:
    """Pixels with no non-free pixel centre (outside the image counting as non-free) within
    ``robot_radius``: the Euclidean distance transform's ``dist * resolution > robot_radius``,
    computed as an erosion by the disc, one row offset at a time with running sums along the
    rows (no scipy.ndimage, whose import costs a command-line start-up about half a second)."""
    blocked = ~np.pad(px, 1, constant_values=False)
    rows, cols = blocked.shape
    reach = math.floor(robot_radius / resolution) + 1
    unsafe = np.zeros_like(blocked)
    for dy in range(-reach, reach + 1):
        if abs(dy) >= rows:
            continue
        dx = np.arange(reach + 1)
        # The same test as on a distance transform: offsets not farther than the radius.
        within = ~(np.sqrt(dx * dx + dy * dy) * resolution > robot_radius)
        if not within.any():
            continue
        half = int(dx[within].max())
        src = blocked[max(dy, 0) : rows + min(dy, 0)]
        # blocked pixels in the window [x - half, x + half] of each row, by prefix sums
        csum = np.zeros((src.shape[0], cols + 2 * half + 1), dtype=np.int32)
        np.cumsum(np.pad(src, ((0, 0), (half, half))), axis=1, out=csum[:, 1:])
        hits = csum[:, 2 * half + 1 :] - csum[:, :cols]
        unsafe[max(-dy, 0) : rows - max(dy, 0)] |= hits > 0
    safe: BoolArray = ~unsafe[1:-1, 1:-1]
    return safe


def _cells(
    px_full: BoolArray,
    safe_full: BoolArray,
    resolution: float,
    origin: tuple[float, float] | tuple[float, float, float],
    cell_size: float,
    dx: int,
    dy: int,
) -> Grid:
    ratio = cell_size / resolution
    # The lattice starts dx pixels right of and dy pixels above the map's lower-left corner:
    # cut those off (row 0 is the top, so the bottom rows are the last ones).
    px = px_full[: px_full.shape[0] - dy, dx:]
    safe = safe_full[: safe_full.shape[0] - dy, dx:]
    h, w = px.shape
    if not _whole_cells(h, w, ratio):
        raise ValueError(
            f"offset_px ({dx}, {dy}) leaves less than one whole {cell_size} m cell of a "
            f"{px_full.shape[1]}x{px_full.shape[0]} px map"
        )
    cols = math.floor(w / ratio + 1e-9)
    rows = math.floor(h / ratio + 1e-9)
    # Pixel column i has its centre at (i + 0.5) px; k counts pixel rows from the bottom.
    ci = np.floor((np.arange(w) + 0.5) / ratio).astype(np.int64)
    k_from_bottom = h - 1 - np.arange(h)
    rk = np.floor((k_from_bottom + 0.5) / ratio).astype(np.int64)
    keep_c = ci < cols
    keep_r = rk < rows
    sub = px[np.ix_(keep_r, keep_c)]
    cell_c = ci[keep_c]
    cell_r = rows - 1 - rk[keep_r]  # grid row, top = 0
    flat = (cell_r[:, None] * cols + cell_c[None, :]).ravel()
    blocked = np.bincount(flat, weights=(~sub).ravel().astype(np.float64), minlength=rows * cols)
    count = np.bincount(flat, minlength=rows * cols)
    footprint_free = (blocked == 0) & (count > 0)

    # Centre of cell (r, c) in pixel-index coordinates (pixel i's centre is at i).
    cx = (np.arange(cols) + 0.5) * ratio - 0.5
    ck = (np.arange(rows) + 0.5) * ratio - 0.5  # from the bottom, for grid row rows-1-r
    cy = (h - 1) - ck[::-1]  # image row of the centre for grid rows 0..rows-1
    centre_safe = np.ones((rows, cols), dtype=np.bool_)
    for ys in (np.floor(cy + 1e-9), np.ceil(cy - 1e-9)):
        for xs in (np.floor(cx + 1e-9), np.ceil(cx - 1e-9)):
            yi = np.clip(ys.astype(np.int64), 0, h - 1)
            xi = np.clip(xs.astype(np.int64), 0, w - 1)
            centre_safe &= safe[np.ix_(yi, xi)]
    free = footprint_free.reshape(rows, cols) & centre_safe
    # The kept cells start at the lattice's lower-left corner.
    ox = float(origin[0]) + dx * resolution
    oy = float(origin[1]) + dy * resolution
    return Grid(free, cell_size=float(cell_size), origin=(ox, oy))
