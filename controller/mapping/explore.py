"""The mapping survey — SLAM on one robot's laser, and frontier exploration.

:class:`SurveyMapper` wraps :class:`~controller.localization.slam.Slam` for one robot: it is
the robot's pose matcher while the map does not exist yet (the fleet's pose tracker calls
``update(scan, odom)`` on a worker thread), keeps a coarse exploration grid up to date at the
poses it returns, and at the end renders the final map from every mapped scan at the
optimised (loop-closed) poses.  Everything is in the *map frame*, which is the fleet's
frame: the mapping robot's dock pose is known, so SLAM's own frame (its first scan) is
composed onto it and the other robots' docks are valid in the map at once.

:func:`next_frontier` picks where to drive next: the nearest reachable free cleaning cell
next to unknown space (Yamauchi's frontier exploration, on the cleaning grid so that every
target is a cell the robot fits in).
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from controller.lidar.scan import Scan
from controller.localization.occupancy import OccupancyGrid
from controller.localization.se2 import compose
from controller.localization.slam import Slam, SlamConfig
from planner.grid import Grid
from planner.raster import from_occupancy, from_occupancy_placements

F64 = npt.NDArray[np.float64]
I8 = npt.NDArray[np.int8]
Cell = tuple[int, int]
Rect = tuple[float, float, float, float]

MAP_RESOLUTION_M = 0.05
# One free observation (log-odds -0.4) already counts as free: a survey sees most of the
# floor a few times, but the edge of the laser's reach only once, and map_saver's 0.196
# would leave it unknown.  One hit is enough for occupied, as in map_saver.
FREE_P = 0.45
# Beyond the robot's radius, how far whole cleaning cells stay from a no-go zone (a drop-off).
# 0.05 m was too little: a robot localized 13 cm off (a live run, `cleanfleet sim`) drove its
# front cliff sensor over the factory's pit at the zone's corner and faulted.  The localizer's
# error is up to ~15 cm in live runs, and a cliff ends that robot's mission.
KEEPOUT_MARGIN_M = 0.15
OCCUPIED_P = 0.65


class SurveyMapper:
    """SLAM plus an exploration grid for one robot; thread-safe (one lock, short sections)."""

    def __init__(
        self,
        dock: tuple[float, float, float],
        *,
        extent_m: float = 30.0,
        resolution: float = MAP_RESOLUTION_M,
        config: SlamConfig | None = None,
    ) -> None:
        if not 2.0 <= extent_m <= 500.0:
            raise ValueError(f"extent_m must be in [2, 500] m, got {extent_m!r}")
        if not 0.01 <= resolution <= 0.5:
            raise ValueError(f"resolution must be in [0.01, 0.5] m, got {resolution!r}")
        self.dock = np.asarray(dock, dtype=np.float64)
        self.resolution = resolution
        self.slam = Slam(config or SlamConfig(resolution=resolution))
        n = int(np.ceil(extent_m / resolution))
        # The exploration grid is fixed and centred on the dock, so cleaning cells derived
        # from it keep their indices while the map grows.
        half = 0.5 * n * resolution
        self.explore = OccupancyGrid((n, n), (dock[0] - half, dock[1] - half), resolution)
        self._first: F64 | None = None  # map pose of SLAM's frame (the first scan's pose)
        self._points: list[F64] = []
        self._lock = threading.Lock()
        self.scans = 0

    # -- the pose tracker's matcher interface ----------------------------------------------
    def update(self, scan: Scan, odom: F64) -> tuple[F64, float]:
        """SLAM one scan (odometry in the robot's odometry frame, which starts on its dock)."""
        od_map = compose(self.dock, np.asarray(odom, dtype=np.float64))
        # Every return, not a voxel sample: free space comes from the rays, and sparse rays
        # leave holes in which no cleaning cell is ever free.
        pts = scan.points()
        with self._lock:
            if self._first is None:
                self._first = od_map.copy()
            slam_pose = self.slam.add(scan, od_map)
            pose = compose(self._first, slam_pose)
            self._points.append(pts.astype(np.float32))
            self.explore.insert(pose, pts)
            self.scans += 1
        return pose, 1.0

    # -- maps ---------------------------------------------------------------------------------
    def exploration_map(self) -> I8:
        """The exploration grid as a ROS int8 map (row 0 at the bottom)."""
        with self._lock:
            return self.explore.to_ros(occupied=OCCUPIED_P, free=FREE_P)

    def final_map(self) -> tuple[I8, float, tuple[float, float, float]]:
        """Every mapped scan at its optimised pose: (ROS int8 grid row 0 bottom, res, origin)."""
        with self._lock:
            if self._first is None or not self._points:
                raise ValueError("no scans were mapped")
            self.slam.finish()
            poses = compose(self._first, self.slam.trajectory())
            points = list(self._points)
        grid = OccupancyGrid.from_scans(
            poses, [p.astype(np.float64) for p in points], self.resolution, margin=0.5
        )
        occ = grid.to_ros(occupied=OCCUPIED_P, free=FREE_P)
        return occ, grid.resolution, (grid.origin[0], grid.origin[1], 0.0)

    def trajectory(self) -> F64:
        with self._lock:
            if self._first is None:
                return np.zeros((0, 3))
            return compose(self._first, self.slam.trajectory())


# --- cleaning grids from occupancy --------------------------------------------------------


def cleaning_grid(
    occupancy: I8,
    resolution: float,
    origin: tuple[float, float] | tuple[float, float, float],
    *,
    cell_size: float = 0.4,
    robot_radius: float = 0.17,
    keepout: Iterable[Rect] = (),
    align: bool = False,
) -> Grid:
    """Cleaning cells of a ROS int8 map (row 0 bottom): free where the robot fits, minus the
    no-go rectangles.

    The cells start at the map's lower-left corner, unless ``align``: then the lattice goes
    where it holds the most free cells, of every whole-pixel placement (first of equals, in
    planner.raster's order).  A mapping survey's map starts wherever its scans reached, so its
    lattice falls at random against the walls and machines; half a cell off, every machine
    side loses a band of cells.  Measured on a `cleanfleet sim` map: 273 cells at the corner,
    334 at the best of 64 placements (the floor plan has 344 at its corner).  Exploration
    keeps the corner (its grid is read block by block against the map's pixels).
    """
    free_px = (np.asarray(occupancy) == 0)[::-1]  # planner grids count rows from the top
    rects = [_check_rect(r) for r in keepout]
    if not align:
        g = from_occupancy(
            free_px, resolution, origin, cell_size=cell_size, robot_radius=robot_radius
        )
        return _without_keepout(g, rects, robot_radius)
    placed = from_occupancy_placements(
        free_px, resolution, origin, cell_size=cell_size, robot_radius=robot_radius
    )
    grids = [_without_keepout(g, rects, robot_radius) for _, g in placed]
    return max(grids, key=lambda g: int(g.free.sum()))  # max keeps the first of equals


def _check_rect(rect: Rect) -> Rect:
    xmin, ymin, xmax, ymax = (float(v) for v in rect)
    if not (xmin < xmax and ymin < ymax):
        raise ValueError(
            f"keepout rectangle must have xmin < xmax and ymin < ymax, got {(xmin, ymin, xmax, ymax)}"
        )
    return xmin, ymin, xmax, ymax


def _without_keepout(g: Grid, rects: list[Rect], robot_radius: float) -> Grid:
    if not rects:
        return g
    free = g.free.copy()
    ox, oy = g.origin
    cs = g.cell_size
    rows, cols = g.rows, g.cols
    x0 = ox + np.arange(cols) * cs
    y0 = oy + (rows - 1 - np.arange(rows)) * cs  # bottom edge of each grid row
    for xmin, ymin, xmax, ymax in rects:
        # A robot centred in a cell reaches robot_radius beyond it, and its cliff sensors a
        # little further: keep whole cells that far from the zone.
        m = robot_radius + KEEPOUT_MARGIN_M
        hit_c = (x0 < xmax + m) & (x0 + cs > xmin - m)
        hit_r = (y0 < ymax + m) & (y0 + cs > ymin - m)
        free[np.ix_(hit_r, hit_c)] = False
    return Grid(free, cell_size=cs, origin=g.origin)


@dataclass(frozen=True)
class Frontier:
    grid: Grid
    start: Cell
    target: Cell
    path: list[Cell]
    frontier_cells: int


def next_frontier(
    occupancy: I8,
    resolution: float,
    origin: tuple[float, float] | tuple[float, float, float],
    robot_xy: tuple[float, float],
    *,
    cell_size: float = 0.4,
    robot_radius: float = 0.17,
    keepout: Iterable[Rect] = (),
    tried: Iterable[Cell] = (),
    unknown_frac: float = 0.2,
) -> Frontier | None:
    """The nearest reachable frontier cell (free, with a mostly-unknown 4-neighbour), or None.

    The robot's own cell may not be free on the grid yet (it starts on the dock, against a
    wall): the search starts from the free cell nearest to it.
    """
    occ = np.asarray(occupancy)
    grid = cleaning_grid(
        occ, resolution, origin, cell_size=cell_size, robot_radius=robot_radius, keepout=keepout
    )
    if grid.n_free == 0:
        return None
    ratio = round(cell_size / resolution)
    rows, cols = grid.rows, grid.cols
    # Unknown fraction and occupied flag per cleaning cell (row 0 at the top, like the grid).
    top = occ.shape[0] - rows * ratio  # grid cells align with the bottom edge of the map
    img = occ[::-1][top : top + rows * ratio, : cols * ratio]
    blocks = img.reshape(rows, ratio, cols, ratio)
    unknown = (blocks < 0).mean(axis=(1, 3))
    occupied = (blocks >= 65).any(axis=(1, 3))
    open_unknown = (unknown >= unknown_frac) & ~occupied
    pad = np.pad(open_unknown, 1, constant_values=False)
    near_unknown = pad[:-2, 1:-1] | pad[2:, 1:-1] | pad[1:-1, :-2] | pad[1:-1, 2:]
    frontier = grid.free & near_unknown
    for r, c in tried:
        if 0 <= r < rows and 0 <= c < cols:
            frontier[r, c] = False
    if not frontier.any():
        return None
    cells = grid.free_cells()
    ox, oy = grid.origin
    cx = ox + (cells[:, 1] + 0.5) * cell_size
    cy = oy + (rows - cells[:, 0] - 0.5) * cell_size
    k = int(np.argmin((cx - robot_xy[0]) ** 2 + (cy - robot_xy[1]) ** 2))
    start = (int(cells[k, 0]), int(cells[k, 1]))
    dist = grid.bfs(start)
    reach = frontier & (dist >= 0)
    if not reach.any():
        return None
    # Nearest by path length; ties in row-major order, so a run is deterministic.
    d = np.where(reach, dist, np.iinfo(np.int64).max)
    flat = int(np.argmin(d))
    target = (flat // cols, flat % cols)
    return Frontier(grid, start, target, grid.shortest_path(start, target), int(frontier.sum()))
