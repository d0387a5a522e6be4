"""Log-odds occupancy grids with vectorised ray insertion, and ROS map I/O.

Rays are sampled at half-cell steps (every cell a ray crosses is hit at least once; each cell
is counted once per scan), the cells before a return get the free update, the return's cell
the occupied one.  ``to_ros`` gives the ROS ``OccupancyGrid`` int8 convention (-1 / 0…100).

``save_map`` / ``load_map`` write and read the map_server YAML + PGM pair exactly as
``map_saver`` does (free 254, occupied 0, unknown 205; trinary thresholds 0.65 / 0.196), via
the shared :mod:`controller.mapping.mapfiles`, flipping to our bottom-up row order.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from controller.localization.se2 import transform_points
from controller.mapping.mapfiles import load_ros_map, save_ros_map

F64 = npt.NDArray[np.float64]
I8 = npt.NDArray[np.int8]

L_FREE = -0.4
L_OCC = 0.85
L_MIN, L_MAX = -4.0, 4.0


class OccupancyGrid:
    """Log-odds grid; ``logodds[iy, ix]`` covers ``origin + [ix, ix+1)·res × [iy, iy+1)·res``."""

    def __init__(
        self, shape: tuple[int, int], origin: tuple[float, float], resolution: float
    ) -> None:
        if not resolution > 0:
            raise ValueError(f"resolution must be > 0 m, got {resolution!r}")
        if min(shape) < 1:
            raise ValueError(f"shape must be positive, got {shape}")
        self.logodds = np.zeros(shape, dtype=np.float32)
        self.origin = (float(origin[0]), float(origin[1]))
        self.resolution = float(resolution)

    @classmethod
    def from_scans(
        cls, poses: F64, points: Sequence[F64], resolution: float, margin: float = 1.0
    ) -> OccupancyGrid:
        """A grid just large enough for all scans (robot-frame ``points`` at ``poses``)."""
        world = [transform_points(p, q) for p, q in zip(poses, points, strict=True)]
        allp = np.concatenate([*world, poses[:, :2]]) if world else poses[:, :2]
        lo = allp.min(axis=0) - margin
        hi = allp.max(axis=0) + margin
        shape = (
            int(np.ceil((hi[1] - lo[1]) / resolution)),
            int(np.ceil((hi[0] - lo[0]) / resolution)),
        )
        grid = cls(shape, (float(lo[0]), float(lo[1])), resolution)
        for p, w in zip(poses, world, strict=True):
            grid.insert_world(p[:2], w)
        return grid

    def insert(self, pose: F64, points: F64) -> None:
        """Insert one scan: robot-frame returns (n, 2) seen from ``pose``."""
        self.insert_world(np.asarray(pose[:2], dtype=np.float64), transform_points(pose, points))

    def insert_world(self, origin_xy: F64, ends: F64) -> None:
        if ends.shape[0] == 0:
            return
        res = self.resolution
        h, w = self.logodds.shape
        d = ends - origin_xy
        length = np.hypot(d[:, 0], d[:, 1])
        # Free space stops one cell short of the return: rays grazing a wall would otherwise
        # erase it cell by cell (the wall's neighbours are crossed far more often than hit).
        reach = np.clip(1.0 - res / np.maximum(length, 1e-9), 0.0, 1.0)
        steps = np.maximum(1, np.ceil(length * reach / (0.5 * res)).astype(np.int64))
        total = int(steps.sum())
        ray = np.repeat(np.arange(ends.shape[0]), steps)
        start = np.cumsum(steps) - steps
        frac = (np.arange(total) - np.repeat(start, steps)) / np.repeat(steps, steps)
        frac = frac * np.repeat(reach, steps)
        sx = origin_xy[0] + d[ray, 0] * frac
        sy = origin_xy[1] + d[ray, 1] * frac
        fx = np.floor((sx - self.origin[0]) / res).astype(np.int64)
        fy = np.floor((sy - self.origin[1]) / res).astype(np.int64)
        ex = np.floor((ends[:, 0] - self.origin[0]) / res).astype(np.int64)
        ey = np.floor((ends[:, 1] - self.origin[1]) / res).astype(np.int64)
        ok = (fx >= 0) & (fx < w) & (fy >= 0) & (fy < h)
        free = np.unique(fy[ok] * w + fx[ok])
        eok = (ex >= 0) & (ex < w) & (ey >= 0) & (ey < h)
        occ = np.unique(ey[eok] * w + ex[eok])
        free = np.setdiff1d(free, occ, assume_unique=True)
        flat = self.logodds.reshape(-1)
        flat[free] += L_FREE
        flat[occ] += L_OCC
        flat[free] = np.maximum(flat[free], L_MIN)
        flat[occ] = np.minimum(flat[occ], L_MAX)

    def probability(self) -> F64:
        return 1.0 / (1.0 + np.exp(-self.logodds.astype(np.float64)))

    def to_ros(self, occupied: float = 0.65, free: float = 0.196) -> I8:
        """Trinary int8 grid: 100 occupied, 0 free, -1 unknown (never observed or undecided)."""
        if not 0.0 <= free < occupied <= 1.0:
            raise ValueError(
                f"need 0 <= free < occupied <= 1, got free={free}, occupied={occupied}"
            )
        p = self.probability()
        out = np.full(p.shape, -1, dtype=np.int8)
        out[p > occupied] = 100
        out[p < free] = 0
        return out


def save_map(path_yaml: str | Path, grid: OccupancyGrid) -> Path:
    """Write ``grid`` as map_saver would (YAML + P5 PGM) through :mod:`controller.mapping.mapfiles`;
    returns the PGM path."""
    # controller.mapping.mapfiles keeps image order (row 0 at the top); our rows run bottom-up (row = y).
    return save_ros_map(path_yaml, grid.to_ros()[::-1], grid.resolution, (*grid.origin, 0.0))


def load_map(path_yaml: str | Path) -> tuple[I8, float, tuple[float, float, float]]:
    """Read a map_server YAML + image: (int8 grid -1/0/100 with row 0 at the BOTTOM, i.e.
    ``grid[iy, ix]`` as everywhere in localization; resolution; origin (x, y, yaw))."""
    occ, res, origin = load_ros_map(path_yaml)
    return np.ascontiguousarray(occ[::-1]), float(res), origin
