"""Likelihood fields — the smoothed grids scans are scored against.

A field holds, per cell, how well a laser return fits there (1 on a wall, falling off as a
Gaussian of the distance to it, 0 far away).  It is what both the correlative search (cell
look-ups, max-pooled pyramids for branch-and-bound bounds) and the Gauss–Newton refinement
(bilinear interpolation with gradients, as in Hector SLAM) read.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy import ndimage

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


class LikelihoodField:
    """A grid of fit values in [0, 1]; ``values[iy, ix]`` covers world
    ``x ∈ origin_x + [ix, ix+1)·res``, ``y ∈ origin_y + [iy, iy+1)·res``.

    The outermost ring of cells is always 0 so that clipped look-ups outside the grid score 0.
    """

    def __init__(self, values: F32, origin: tuple[float, float], resolution: float) -> None:
        if not resolution > 0:
            raise ValueError(f"resolution must be > 0 m, got {resolution!r}")
        if values.ndim != 2 or min(values.shape) < 3:
            raise ValueError(f"values must be a 2-D grid of at least 3x3, got {values.shape}")
        self.values = np.ascontiguousarray(values, dtype=np.float32)
        self.values[0, :] = self.values[-1, :] = 0.0
        self.values[:, 0] = self.values[:, -1] = 0.0
        self.origin = (float(origin[0]), float(origin[1]))
        self.resolution = float(resolution)
        self._pyramid: list[F32] = [self.values]

    @property
    def shape(self) -> tuple[int, int]:
        h, w = self.values.shape
        return h, w

    def invalidate(self) -> None:
        """Drop cached pyramid levels after ``values`` changed in place."""
        self._pyramid = [self.values]

    def level(self, k: int) -> F32:
        """Level k of the max pyramid: ``P_k[y, x] = max(values[y:y+2^k, x:x+2^k])``.

        Full resolution at every level (Cartographer's precomputation grids), so the bound for
        a block of translations is one look-up per point.
        """
        if k < 0:
            raise ValueError(f"level must be >= 0, got {k}")
        while len(self._pyramid) <= k:
            prev = self._pyramid[-1]
            half = 1 << (len(self._pyramid) - 1)
            nxt = prev.copy()
            np.maximum(nxt[:-half, :], prev[half:, :], out=nxt[:-half, :])
            np.maximum(nxt[:, :-half], nxt[:, half:].copy(), out=nxt[:, :-half])
            self._pyramid.append(nxt)
        return self._pyramid[k]

    def cells(self, pts: F64) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """Integer cell (ix, iy) of world points (n, 2), unclipped."""
        r = self.resolution
        ix = np.floor((pts[..., 0] - self.origin[0]) / r).astype(np.int64)
        iy = np.floor((pts[..., 1] - self.origin[1]) / r).astype(np.int64)
        return ix, iy

    def lookup(self, pts: F64) -> F64:
        """Nearest-cell value at world points (n, 2); 0 outside the grid."""
        ix, iy = self.cells(pts)
        h, w = self.shape
        np.clip(ix, 0, w - 1, out=ix)
        np.clip(iy, 0, h - 1, out=iy)
        return self.values[iy, ix].astype(np.float64)

    def bilinear(self, pts: F64) -> tuple[F64, F64, F64]:
        """Value and world-frame gradient (d/dx, d/dy) at world points (n, 2), interpolated
        between cell centres; 0 with zero gradient outside the grid."""
        r = self.resolution
        u = (pts[:, 0] - self.origin[0]) / r - 0.5
        v = (pts[:, 1] - self.origin[1]) / r - 0.5
        h, w = self.shape
        u = np.clip(u, 0.0, w - 1.001)
        v = np.clip(v, 0.0, h - 1.001)
        i0 = u.astype(np.int64)
        j0 = v.astype(np.int64)
        fu = u - i0
        fv = v - j0
        vals = self.values
        f00 = vals[j0, i0].astype(np.float64)
        f10 = vals[j0, i0 + 1].astype(np.float64)
        f01 = vals[j0 + 1, i0].astype(np.float64)
        f11 = vals[j0 + 1, i0 + 1].astype(np.float64)
        a = f00 + fu * (f10 - f00)
        b = f01 + fu * (f11 - f01)
        val = a + fv * (b - a)
        dx = ((1 - fv) * (f10 - f00) + fv * (f11 - f01)) / r
        dy = (b - a) / r
        return val, dx, dy


def gaussian_kernel(resolution: float, sigma: float) -> tuple[npt.NDArray[np.int64], F32]:
    """Cell offsets (k, 2) and weights of a truncated Gaussian splat of std ``sigma`` metres."""
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0 m, got {sigma!r}")
    rad = max(1, int(np.ceil(2.5 * sigma / resolution)))
    d = np.arange(-rad, rad + 1)
    dx, dy = np.meshgrid(d, d, indexing="xy")
    w = np.exp(-0.5 * ((dx * resolution) ** 2 + (dy * resolution) ** 2) / sigma**2)
    keep = w > 0.01
    return np.column_stack((dx[keep], dy[keep])), w[keep].astype(np.float32)


def field_from_occupied(
    occupied: npt.NDArray[np.bool_], origin: tuple[float, float], resolution: float, sigma: float
) -> LikelihoodField:
    """The likelihood field of a known map: a Gaussian of the distance to the nearest occupied
    cell (the AMCL/Hector likelihood field), with a one-cell zero border added around it."""
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0 m, got {sigma!r}")
    pad = np.pad(occupied, 1 + int(np.ceil(3 * sigma / resolution)), constant_values=False)
    if pad.any():
        d = ndimage.distance_transform_edt(~pad) * resolution
        vals = np.exp(-0.5 * (d / sigma) ** 2).astype(np.float32)
        vals[d > 3 * sigma] = 0.0
    else:
        vals = np.zeros(pad.shape, dtype=np.float32)
    n = 1 + int(np.ceil(3 * sigma / resolution))
    return LikelihoodField(
        vals, (origin[0] - n * resolution, origin[1] - n * resolution), resolution
    )
