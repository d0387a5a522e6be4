"""SE(2) pose algebra on (x, y, theta) arrays, vectorised over leading axes."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Poses = npt.NDArray[np.float64]


def wrap(a: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Angles wrapped to [-pi, pi)."""
    return np.asarray((np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi)


def compose(a: npt.ArrayLike, b: npt.ArrayLike) -> Poses:
    """a ⊕ b: the pose b, given in the frame of a, expressed in a's parent frame."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack((x, y, wrap(a[..., 2] + b[..., 2])), axis=-1)


def inverse(a: npt.ArrayLike) -> Poses:
    """a⁻¹."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -c * a[..., 0] - s * a[..., 1]
    y = s * a[..., 0] - c * a[..., 1]
    return np.stack((x, y, wrap(-a[..., 2])), axis=-1)


def between(a: npt.ArrayLike, b: npt.ArrayLike) -> Poses:
    """a⁻¹ ⊕ b: b expressed in the frame of a."""
    return compose(inverse(a), b)


def transform_points(pose: npt.ArrayLike, pts: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Points (n, 2) in the frame of ``pose`` expressed in its parent frame."""
    p = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(p[2]), np.sin(p[2])
    out = np.empty_like(pts)
    out[:, 0] = p[0] + c * pts[:, 0] - s * pts[:, 1]
    out[:, 1] = p[1] + s * pts[:, 0] + c * pts[:, 1]
    return out
