"""Submaps — local likelihood fields built from a run of consecutive scans.

A submap lives in its own frame (the local pose of its first scan).  Scans are splatted into
it as Gaussian blobs (max, not sum, so a wall seen a hundred times is no heavier than one seen
twice); it grows as returns fall outside it.  Once full it is frozen and only ever read — by
the loop-closure search — so its pyramid is built once.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from controller.localization.field import LikelihoodField, gaussian_kernel
from controller.localization.se2 import transform_points

F64 = npt.NDArray[np.float64]

_GROW = 64  # cells of headroom added on each growth so growth is rare


class Submap:
    """A growable likelihood field in the frame ``anchor`` (a pose in the local frame)."""

    def __init__(self, anchor: F64, anchor_node: int, resolution: float, sigma: float) -> None:
        if not resolution > 0:
            raise ValueError(f"resolution must be > 0 m, got {resolution!r}")
        self.anchor = np.asarray(anchor, dtype=np.float64).copy()
        self.anchor_node = anchor_node
        self.resolution = float(resolution)
        self.sigma = float(sigma)
        self.kernel, self.weights = gaussian_kernel(resolution, sigma)
        self._rad = int(np.abs(self.kernel).max()) + 1
        self.field = LikelihoodField(
            np.zeros((2 * _GROW, 2 * _GROW), dtype=np.float32),
            (-_GROW * resolution, -_GROW * resolution),
            resolution,
        )
        self.nodes: list[int] = []
        self.frozen = False
        self._centroid = np.zeros(2)

    @property
    def centre(self) -> F64:
        """Mean position of the inserted scans, in the submap frame."""
        return self._centroid

    def insert(self, node: int, pose_in_submap: F64, points: F64) -> None:
        """Add a scan taken at ``pose_in_submap`` (robot-frame ``points``, (n, 2))."""
        if self.frozen:
            raise ValueError("submap is frozen")
        wp = transform_points(pose_in_submap, points)
        k = len(self.nodes)
        self._centroid = (self._centroid * k + pose_in_submap[:2]) / (k + 1)
        self.nodes.append(node)
        if wp.shape[0] == 0:
            return
        self._ensure(wp)
        f = self.field
        res = self.resolution
        u = (wp[:, 0] - f.origin[0]) / res
        v = (wp[:, 1] - f.origin[1]) / res
        iu = np.floor(u).astype(np.int64)
        iv = np.floor(v).astype(np.int64)
        cx = iu[:, None] + self.kernel[None, :, 0]
        cy = iv[:, None] + self.kernel[None, :, 1]
        # Weight by the true distance from the return to each cell centre: sub-cell accuracy.
        ddx = (cx + 0.5 - u[:, None]) * res
        ddy = (cy + 0.5 - v[:, None]) * res
        sig2 = self.sigma**2
        val = np.exp(-0.5 * (ddx**2 + ddy**2) / sig2).astype(np.float32)
        w = f.shape[1]
        flat = f.values.reshape(-1)
        np.maximum.at(flat, (cy * w + cx).ravel(), val.ravel())
        f.invalidate()

    def _ensure(self, wp: F64) -> None:
        f = self.field
        res = self.resolution
        h, w = f.shape
        lo = np.floor((wp.min(axis=0) - np.array(f.origin)) / res).astype(int) - self._rad
        hi = np.floor((wp.max(axis=0) - np.array(f.origin)) / res).astype(int) + self._rad
        left = max(0, -int(lo[0])) + (_GROW if lo[0] < 0 else 0)
        bottom = max(0, -int(lo[1])) + (_GROW if lo[1] < 0 else 0)
        right = max(0, int(hi[0]) - (w - 1)) + (_GROW if hi[0] > w - 1 else 0)
        top = max(0, int(hi[1]) - (h - 1)) + (_GROW if hi[1] > h - 1 else 0)
        if left or bottom or right or top:
            vals = np.pad(f.values, ((bottom, top), (left, right)))
            origin = (f.origin[0] - left * res, f.origin[1] - bottom * res)
            self.field = LikelihoodField(vals, origin, res)

    def freeze(self) -> None:
        """No more scans: from now on the field and its pyramid are read-only."""
        self.frozen = True
