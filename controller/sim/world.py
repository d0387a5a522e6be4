"""Models the simulated world's floor geometry, cliffs, docks and true dirt field.

The floor is an occupancy grid (``True`` = solid) in the world frame: x right, y up, metres;
cell ``(row k, col i)`` covers ``origin + [i, i+1) x [k, k+1)`` times ``resolution`` exactly as
a ROS map does (row 0 at the bottom).  The grid is padded with a solid border so that nothing
ever leaves the map and no lookup needs a bounds check.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from controller.sim.dirt import DirtField

BoolGrid = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]

ROBOT_RADIUS_M = 0.17
TILE_M = 0.5  # edge index tiles; the reach of cheap local queries


@dataclass(frozen=True)
class DockSpec:
    """A charging dock, given by the pose a robot has when it sits on the contacts.

    ``theta`` is the docked robot's heading: it faces the dock's back plate (and the wall),
    so the IR beams leave the dock in the direction ``theta + pi``.
    """

    name: str
    x: float
    y: float
    theta: float


@dataclass
class World:
    """Everything static about a floor plus its (changing) dirt."""

    occupied: BoolGrid  # padded, True = solid
    resolution: float
    origin: tuple[float, float]  # world position of the padded grid's lower-left corner
    cliff: BoolGrid  # same shape, True = drop-off (free floor the robot must not cross)
    docks: list[DockSpec]
    dirt: DirtField
    name: str = "world"
    pad: int = 0
    # Conservative free distance (m) from any point of a cell to the nearest solid cell.
    safe_step: FloatArray = field(init=False, repr=False)
    # The same bound on a grid ``fine`` times finer: a tighter step for the ray caster.
    fine: int = field(init=False, repr=False)
    safe_fine: FloatArray = field(init=False, repr=False)
    cliff_step: FloatArray = field(init=False, repr=False)
    # How far (m, cell centres) each drop-off cell lies inside the drop: a wheel falls in only
    # once it is well over the edge, a cliff sensor sees the drop at once.
    cliff_depth: FloatArray = field(init=False, repr=False)
    # Boundaries between solid and free cells as merged segments (x1, y1, x2, y2), metres.
    edges: FloatArray = field(init=False, repr=False)
    # The edges near each tile, as plain tuples: per-robot queries are a handful of segments,
    # cheaper in Python than any numpy call.
    _tiles: list[list[tuple[float, float, float, float]]] = field(init=False, repr=False)
    _tile_cols: int = field(init=False, repr=False)
    _tile_rows: int = field(init=False, repr=False)
    # Scalars of the hot cell lookups, unpacked once.
    _grid: tuple[float, float, float, int, int] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.resolution > 0:
            raise ValueError(f"resolution must be > 0 m, got {self.resolution!r}")
        if self.cliff.shape != self.occupied.shape:
            raise ValueError(
                f"cliff grid {self.cliff.shape} must match occupancy {self.occupied.shape}"
            )
        if self.dirt.amount.shape != self.occupied.shape:
            raise ValueError(
                f"dirt grid {self.dirt.amount.shape} must match occupancy {self.occupied.shape}"
            )
        # Distance between cell centres, minus both half-diagonals: a lower bound on the
        # distance from any point in a free cell to any point of a solid one.
        rows, cols = self.occupied.shape
        self._grid = (float(self.origin[0]), float(self.origin[1]), self.resolution, rows, cols)
        edt = ndimage.distance_transform_edt(~self.occupied) * self.resolution
        self.safe_step = np.maximum(edt - math.sqrt(2.0) * self.resolution, 0.0)
        cells = self.occupied.size
        self.fine = 4 if cells <= 250_000 else 2 if cells <= 2_000_000 else 1
        up = np.repeat(np.repeat(self.occupied, self.fine, axis=0), self.fine, axis=1)
        fres = self.resolution / self.fine
        fedt = ndimage.distance_transform_edt(~up) * fres
        self.safe_fine = np.maximum(fedt - math.sqrt(2.0) * fres, 0.0).astype(np.float32)
        self.edges = solid_edges(self.occupied, self.resolution, self.origin)
        self._index_edges()
        if self.cliff.any():
            cedt = ndimage.distance_transform_edt(~self.cliff) * self.resolution
            self.cliff_step = np.maximum(cedt - math.sqrt(2.0) * self.resolution, 0.0)
            self.cliff_depth = ndimage.distance_transform_edt(self.cliff) * self.resolution
        else:
            self.cliff_step = np.full(self.cliff.shape, np.inf)
            self.cliff_depth = np.zeros(self.cliff.shape)

    @property
    def grid_scalars(self) -> tuple[float, float, float, int, int]:
        """(origin x, origin y, resolution, rows, cols) of the padded grid, for hot loops."""
        return self._grid

    @property
    def shape(self) -> tuple[int, int]:
        rows, cols = self.occupied.shape
        return int(rows), int(cols)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the unpadded map."""
        rows, cols = self.shape
        ox, oy = self.origin
        p = self.pad * self.resolution
        return (ox + p, oy + p, ox + cols * self.resolution - p, oy + rows * self.resolution - p)

    def cell_of(
        self, x: npt.ArrayLike, y: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
        """(rows, cols) of world points, clipped into the padded grid (the border is solid)."""
        rows, cols = self.shape
        c = np.floor((np.asarray(x, dtype=float) - self.origin[0]) / self.resolution)
        r = np.floor((np.asarray(y, dtype=float) - self.origin[1]) / self.resolution)
        return (
            np.clip(r, 0, rows - 1).astype(np.intp),
            np.clip(c, 0, cols - 1).astype(np.intp),
        )

    def _cell(self, x: float, y: float) -> tuple[int, int]:
        ox, oy, res, rows, cols = self._grid
        c = math.floor((x - ox) / res)
        r = math.floor((y - oy) / res)
        if c < 0:
            c = 0
        elif c >= cols:
            c = cols - 1
        if r < 0:
            r = 0
        elif r >= rows:
            r = rows - 1
        return r, c

    def free_bound(self, x: float, y: float) -> float:
        """A lower bound (m) on the distance from (x, y) to any solid cell; cheap, scalar."""
        return float(self.safe_step[self._cell(x, y)])

    def cliff_bound(self, x: float, y: float) -> float:
        """A lower bound (m) on the distance from (x, y) to any drop-off cell."""
        return float(self.cliff_step[self._cell(x, y)])

    def cliff_point(self, x: float, y: float) -> bool:
        return bool(self.cliff[self._cell(x, y)])

    def drop_depth(self, x: float, y: float) -> float:
        """How far (m) inside a drop-off the point is; 0 on the floor."""
        return float(self.cliff_depth[self._cell(x, y)])

    def is_free(self, x: float, y: float) -> bool:
        r, c = self.cell_of(x, y)
        return not bool(self.occupied[r, c])

    def _index_edges(self) -> None:
        rows, cols = self.shape
        w, h = cols * self.resolution, rows * self.resolution
        tc, tr = math.ceil(w / TILE_M), math.ceil(h / TILE_M)
        tiles: list[list[tuple[float, float, float, float]]] = [[] for _ in range(tc * tr)]
        ox, oy = self.origin
        for x1, y1, x2, y2 in self.edges.tolist():
            # Every tile whose square, grown by TILE_M, touches the segment's box.
            c0 = max(math.floor((min(x1, x2) - ox) / TILE_M) - 1, 0)
            c1 = min(math.floor((max(x1, x2) - ox) / TILE_M) + 1, tc - 1)
            r0 = max(math.floor((min(y1, y2) - oy) / TILE_M) - 1, 0)
            r1 = min(math.floor((max(y1, y2) - oy) / TILE_M) + 1, tr - 1)
            for r in range(r0, r1 + 1):
                for c in range(c0, c1 + 1):
                    tiles[r * tc + c].append((x1, y1, x2, y2))
        self._tiles, self._tile_cols, self._tile_rows = tiles, tc, tr

    def near_edges(self, x: float, y: float) -> list[tuple[float, float, float, float]]:
        """Every edge within TILE_M of (x, y) (and maybe a few more)."""
        ox, oy = self._grid[0], self._grid[1]
        tc = self._tile_cols
        c = min(max(math.floor((x - ox) / TILE_M), 0), tc - 1)
        r = min(max(math.floor((y - oy) / TILE_M), 0), self._tile_rows - 1)
        return self._tiles[r * tc + c]

    def clearance(self, x: float, y: float, search: float = 0.3) -> tuple[float, float]:
        """Exact distance (m) from a point to the nearest solid cell within ``search`` (at most
        TILE_M), and the direction (rad, world frame) towards that nearest point; ``(search,
        nan)`` if none is that close, ``(0, nan)`` inside a solid cell."""
        if not 0 < search <= TILE_M:
            raise ValueError(f"search must be in (0, {TILE_M}] m, got {search!r}")
        cell = self._cell(x, y)
        # A solid cell's bound is 0, so a point this far from walls is in a free cell.
        if self.safe_step[cell] >= search:
            return search, math.nan
        if self.occupied[cell]:
            return 0.0, math.nan
        best, bx, by = search * search, math.nan, math.nan
        for x1, y1, x2, y2 in self.near_edges(x, y):
            # Edges are axis-aligned: clamp the point onto the segment.
            nx = min(max(x, min(x1, x2)), max(x1, x2))
            ny = min(max(y, min(y1, y2)), max(y1, y2))
            d2 = (nx - x) ** 2 + (ny - y) ** 2
            if d2 < best:
                best, bx, by = d2, nx, ny
        if math.isnan(bx):
            return search, math.nan
        return math.sqrt(best), math.atan2(by - y, bx - x)

    def line_of_sight(self, x1: float, y1: float, x2: float, y2: float) -> bool:
        """No edge crosses the straight line between two free points."""
        length = math.hypot(x2 - x1, y2 - y1)
        steps = max(1, math.ceil(length / (0.5 * TILE_M)))
        seen: set[tuple[float, float, float, float]] = set()
        dx, dy = x2 - x1, y2 - y1
        for i in range(steps + 1):
            f = i / steps
            for e in self.near_edges(x1 + f * dx, y1 + f * dy):
                if e in seen:
                    continue
                seen.add(e)
                ex, ey = e[2] - e[0], e[3] - e[1]
                den = dx * ey - dy * ex
                if den == 0:
                    continue
                ax, ay = e[0] - x1, e[1] - y1
                t = (ax * ey - ay * ex) / den
                u = (ax * dy - ay * dx) / den
                if 0 <= t <= 1 and 0 <= u <= 1:
                    return False
        return True

    def ray_edges(self, x: float, y: float, angle: float, reach: float) -> float:
        """Distance along one short ray (reach <= TILE_M) to the first edge; inf if none."""
        if not 0 < reach <= TILE_M:
            raise ValueError(f"reach must be in (0, {TILE_M}] m, got {reach!r}")
        best = first_edge(self.near_edges(x, y), x, y, math.cos(angle), math.sin(angle))
        return best if best <= reach else math.inf

    def cliff_at(self, x: npt.ArrayLike, y: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        r, c = self.cell_of(x, y)
        return np.asarray(self.cliff[r, c], dtype=bool)

    def free_area_mask(self) -> BoolGrid:
        """Floor a robot can clean: not solid and not a drop-off."""
        return ~self.occupied & ~self.cliff


def first_edge(
    edges: list[tuple[float, float, float, float]], x: float, y: float, dx: float, dy: float
) -> float:
    """Distance from (x, y) along the unit direction (dx, dy) to the first of ``edges``; inf
    if the ray misses them all.  Callers with several rays from one point share ``edges``."""
    best = math.inf
    for x1, y1, x2, y2 in edges:
        ex, ey = x2 - x1, y2 - y1
        den = dx * ey - dy * ex
        if den == 0:
            continue
        ax, ay = x1 - x, y1 - y
        t = (ax * ey - ay * ex) / den
        u = (ax * dy - ay * dx) / den
        if 0 <= t < best and 0 <= u <= 1:
            best = t
    return best


def _runs(
    marks: BoolGrid,
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """(line, first, last + 1) of every run of True along axis 1."""
    padded = np.pad(marks, ((0, 0), (1, 1)))
    d = np.diff(padded.astype(np.int8), axis=1)
    sl, sc = np.nonzero(d == 1)
    _el, ec = np.nonzero(d == -1)
    # nonzero scans row-major, so starts and ends pair up in order.
    return sl, sc, ec


def solid_edges(occupied: BoolGrid, resolution: float, origin: tuple[float, float]) -> FloatArray:
    """Every boundary between a solid and a free cell, merged into maximal straight segments."""
    occ = occupied
    ox, oy = origin
    # Horizontal boundaries: between row r-1 and r, for r in 1..rows-1.
    h = occ[1:, :] != occ[:-1, :]
    line, c0, c1 = _runs(h)
    y = oy + (line + 1) * resolution
    hseg = np.column_stack((ox + c0 * resolution, y, ox + c1 * resolution, y))
    v = occ[:, 1:] != occ[:, :-1]
    line, r0, r1 = _runs(v.T)
    x = ox + (line + 1) * resolution
    vseg = np.column_stack((x, oy + r0 * resolution, x, oy + r1 * resolution))
    return np.vstack((hseg, vseg)).astype(np.float64)
