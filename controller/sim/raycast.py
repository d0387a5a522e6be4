"""Casts rays, vectorised, in the simulated world against grid walls plus round robots.

Two exact methods, cross-checked by the tests:

* :func:`scan` (one origin, many beams: the laser) intersects the world's wall segments
  (:attr:`World.edges`, the merged boundaries of solid cells) with only the beams inside the
  angle each segment subtends, so a 682-beam scan costs a few thousand ray-segment pairs.
* :func:`cast` (any origins) walks the occupancy grid: distance-bound jumps through open
  space (:attr:`World.safe_fine`), then exact voxel traversal of the next cell boundaries of
  every ray at once.

Both find a wall on a cell boundary to float precision.  Other robots and dock towers are
circles, intersected analytically.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from controller.sim.world import World

FloatArray = npt.NDArray[np.float64]


def cast(
    world: World,
    ox: npt.ArrayLike,
    oy: npt.ArrayLike,
    angles: npt.ArrayLike,
    max_range: float,
    circles: FloatArray | None = None,
) -> FloatArray:
    """Distance (m) along each ray to the first solid cell or circle; ``inf`` beyond max_range.

    ``ox, oy, angles`` broadcast to one shape (world frame, radians CCW from +x).
    ``circles`` is an optional (m, 3) array of x, y, radius; a ray starting inside a circle
    ignores that circle (a robot does not see itself).
    """
    if not max_range > 0:
        raise ValueError(f"max_range must be > 0 m, got {max_range!r}")
    ox_b, oy_b, a_b = np.broadcast_arrays(
        np.asarray(ox, dtype=float), np.asarray(oy, dtype=float), np.asarray(angles, dtype=float)
    )
    shape = a_b.shape
    x0, y0, a = ox_b.ravel(), oy_b.ravel(), a_b.ravel()
    dx, dy = np.cos(a), np.sin(a)
    hit = _cast_grid(world, x0, y0, dx, dy, max_range)
    if circles is not None and len(circles):
        hit = np.minimum(hit, _cast_circles(x0, y0, dx, dy, circles))
    hit[hit > max_range] = np.inf
    return hit.reshape(shape)


class Fan:
    """A laser's beams in its own frame (radians CCW from its heading), sorted by angle once:
    a scan then rotates the few wall segments into the sensor frame instead of re-sorting
    the beams, and finds the beams inside each segment's angular interval."""

    def __init__(self, angles: npt.ArrayLike) -> None:
        a = np.array(angles, dtype=float).ravel()
        self.a = a
        self.n = a.size
        wa = np.mod(a, _TWO_PI)
        self.order = np.argsort(wa, kind="stable")
        ws = wa[self.order]
        self.sorted = np.concatenate((ws, ws + _TWO_PI))

    def pairs(
        self, lo: FloatArray, span: FloatArray
    ) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
        """(item, beam) for every beam whose angle lies in [lo, lo + span] (mod 2 pi) of
        each item; lo in [0, 2 pi), span in [0, pi]."""
        j0 = np.searchsorted(self.sorted, lo, side="left")
        j1 = np.minimum(np.searchsorted(self.sorted, lo + span, side="right"), j0 + self.n)
        cnt = j1 - j0
        total = int(cnt.sum())
        item = np.repeat(np.arange(cnt.size), cnt)
        starts = np.repeat(j0 - (np.cumsum(cnt) - cnt), cnt)
        beam = self.order[(starts + np.arange(total)) % self.n]
        return item, beam


_TWO_PI = 2.0 * np.pi


def scan(
    world: World,
    x: float,
    y: float,
    angles: npt.ArrayLike,
    max_range: float,
    circles: FloatArray | None = None,
) -> FloatArray:
    """Distances (m) from one point along many rays (a laser scan), exact, using the world's
    wall segments: each segment (and circle) is intersected only with the beams inside the
    angle it subtends, so a scan costs about (beams x walls seen behind each other), not
    beams x cells.  Same conventions as :func:`cast`.
    """
    if not max_range > 0:
        raise ValueError(f"max_range must be > 0 m, got {max_range!r}")
    a = np.asarray(angles, dtype=float)
    if a.size == 0:
        return np.full(a.shape, np.inf)
    return scan_fan(world, x, y, 0.0, Fan(a), max_range, circles).reshape(a.shape)


def scan_fan(
    world: World,
    x: float,
    y: float,
    heading: float,
    fan: Fan,
    max_range: float,
    circles: FloatArray | None = None,
) -> FloatArray:
    """:func:`scan` of the beams ``fan`` from a sensor at (x, y) facing ``heading`` (rad):
    the ranges of ``fan.a + heading``, in ``fan``'s order.  A laser keeps its fan."""
    if not max_range > 0:
        raise ValueError(f"max_range must be > 0 m, got {max_range!r}")
    out = np.full(fan.n, np.inf)
    if fan.n == 0:
        return out
    # Segments and circles share one beam lookup and one reduction: per numpy call overhead,
    # not arithmetic, is what a scan costs.
    lo_parts: list[FloatArray] = []
    span_parts: list[FloatArray] = []
    n_seg = 0
    seg = world.edges
    if len(seg):
        ax, ay, bx, by = seg[:, 0] - x, seg[:, 1] - y, seg[:, 2] - x, seg[:, 3] - y
        # Nearest point of each segment: skip those wholly out of range.
        ex, ey = bx - ax, by - ay
        L2 = ex * ex + ey * ey
        # minimum/maximum, not np.clip: the same values without clip's Python-level overhead.
        u = np.minimum(np.maximum(-(ax * ex + ay * ey) / np.where(L2 > 0, L2, 1.0), 0.0), 1.0)
        near = (ax + u * ex) ** 2 + (ay + u * ey) ** 2 <= max_range * max_range
        ax, ay, ex, ey = ax[near], ay[near], ex[near], ey[near]
        start = np.arctan2(ay, ax)
        span = (np.arctan2(ay + ey, ax + ex) - start + np.pi) % _TWO_PI - np.pi
        # Walk every segment counter-clockwise from lo over span >= 0, in the sensor frame.
        lo_parts.append(
            np.mod(np.mod(np.where(span < 0, start + span, start), _TWO_PI) - heading, _TWO_PI)
        )
        span_parts.append(np.abs(span))
        n_seg = ax.size
    if circles is not None and len(circles):
        cx, cy, r = circles[:, 0] - x, circles[:, 1] - y, circles[:, 2]
        d = np.hypot(cx, cy)
        # Circles out of range, or around the origin (a robot does not see itself).
        keep = (d - r <= max_range) & (d > r)
        cx, cy, r, d = cx[keep], cy[keep], r[keep], d[keep]
        half = np.arcsin(r / d)
        lo_parts.append(np.mod(np.mod(np.arctan2(cy, cx) - half, _TWO_PI) - heading, _TWO_PI))
        span_parts.append(2 * half)
    if not lo_parts:
        return out
    lo = lo_parts[0] if len(lo_parts) == 1 else np.concatenate(lo_parts)
    spans = span_parts[0] if len(span_parts) == 1 else np.concatenate(span_parts)
    item, beam = fan.pairs(lo, spans)
    if item.size == 0:
        return out
    # pairs() lists items in order, so segment pairs come first.
    k = int(np.searchsorted(item, n_seg))
    a = fan.a[beam] + heading
    bdx, bdy = np.cos(a), np.sin(a)
    t = np.empty(item.size)
    if k:
        si = item[:k]
        sx, sy = ex[si], ey[si]
        den = bdx[:k] * sy - bdy[:k] * sx
        num = ax[si] * sy - ay[si] * sx
        ts = np.divide(num, den, out=np.full(k, np.inf), where=den != 0)
        t[:k] = np.where(ts >= 0, ts, np.inf)
    if k < item.size:
        ci = item[k:] - n_seg
        b = cx[ci] * bdx[k:] + cy[ci] * bdy[k:]
        disc = b * b - (d[ci] ** 2 - r[ci] ** 2)
        t[k:] = np.where(disc >= 0, b - np.sqrt(np.maximum(disc, 0.0)), np.inf)
    np.minimum.at(out, beam, t)
    out[out > max_range] = np.inf
    return out


_JUMPS = 3  # distance-bound jumps between traversal chunks
_CHUNK_CELLS = 16  # cell boundaries per axis examined per chunk


def _cast_grid(
    world: World,
    x0: FloatArray,
    y0: FloatArray,
    dx: FloatArray,
    dy: FloatArray,
    max_range: float,
) -> FloatArray:
    res = world.resolution
    rows, cols = world.occupied.shape
    occ = world.occupied.ravel()
    fine = world.fine
    safe = world.safe_fine.ravel()
    gx0, gy0 = world.origin
    n = x0.size
    out = np.full(n, np.inf)
    # Cell units: position (u, v) = (u0 + t*du, v0 + t*dv) with t in metres.
    u0, v0 = (x0 - gx0) / res, (y0 - gy0) / res
    du, dv = dx / res, dy / res
    with np.errstate(divide="ignore"):
        iu = np.where(du != 0, 1.0 / du, 0.0)
        iv = np.where(dv != 0, 1.0 / dv, 0.0)
    su = np.where(du > 0, 1, 0)
    sv = np.where(dv > 0, 1, 0)
    zu, zv = du == 0, dv == 0  # parallel to an axis: never crosses its boundaries
    idx = np.arange(n)
    t = np.zeros(n)
    # A ray starting in a solid cell hits at 0.
    c0 = occ[v0.astype(np.intp) * cols + u0.astype(np.intp)]
    out[c0] = 0.0
    live = ~c0
    state = tuple(a[live] for a in (idx, u0, v0, du, dv, iu, iv, su, sv, zu, zv, t))
    with np.errstate(over="ignore", invalid="ignore"):
        return _traverse(out, occ, safe, (rows, cols, fine), max_range, state)


def _traverse(
    out: FloatArray,
    occ: npt.NDArray[np.bool_],
    safe: npt.NDArray[np.floating[Any]],
    shape: tuple[int, int, int],
    max_range: float,
    state: tuple[npt.NDArray[Any], ...],
) -> FloatArray:
    """The marching loop of :func:`_cast_grid` over the rays still in flight."""
    rows, cols, fine = shape
    fcols = cols * fine
    idx, u0, v0, du, dv, iu, iv, su, sv, zu, zv, t = state
    k = np.arange(_CHUNK_CELLS)
    while idx.size:
        # Skip open space: the bound never carries a ray into a solid cell.
        for _ in range(_JUMPS):
            fu = u0 + t * du
            fv = v0 + t * dv
            t = t + safe[(fv * fine).astype(np.intp) * fcols + (fu * fine).astype(np.intp)]
        # Then exact voxel traversal over the next _CHUNK_CELLS boundaries of each axis, all
        # at once: the cell entered at every boundary crossing, the first solid one wins.
        fu = u0 + t * du
        fv = v0 + t * dv
        # The k-th boundary ahead: floor + 1 + k moving up, floor - k moving down.
        bu = np.floor(fu)[:, None] + (su[:, None] + k[None, :] * (2 * su[:, None] - 1))
        bv = np.floor(fv)[:, None] + (sv[:, None] + k[None, :] * (2 * sv[:, None] - 1))
        tu = np.where(zu[:, None], np.inf, t[:, None] + (bu - fu[:, None]) * iu[:, None])
        tv = np.where(zv[:, None], np.inf, t[:, None] + (bv - fv[:, None]) * iv[:, None])
        # Crossing a u boundary enters column bu (moving +) or bu - 1 (moving -).
        cu_u = (bu - 1 + su[:, None]).astype(np.intp)
        cv_u = np.floor(v0[:, None] + tu * dv[:, None])
        cv_v = (bv - 1 + sv[:, None]).astype(np.intp)
        cu_v = np.floor(u0[:, None] + tv * du[:, None])
        ok_u = tu > t[:, None] - 1e-12
        ok_v = tv > t[:, None] - 1e-12
        cv_u = np.clip(cv_u, 0, rows - 1).astype(np.intp)
        cu_v = np.clip(cu_v, 0, cols - 1).astype(np.intp)
        cu_u = np.clip(cu_u, 0, cols - 1)
        cv_v = np.clip(cv_v, 0, rows - 1)
        hit_u = np.where(ok_u & occ[cv_u * cols + cu_u], tu, np.inf).min(axis=1)
        hit_v = np.where(ok_v & occ[cv_v * cols + cu_v], tv, np.inf).min(axis=1)
        hit = np.minimum(hit_u, hit_v)
        # The chunk is exact up to the nearer of the two axes' last boundary.
        reach = np.minimum(tu[:, -1], tv[:, -1])
        found = hit <= reach
        out[idx[found]] = hit[found]
        t = np.where(found, hit, reach)
        keep = ~found & (t <= max_range)
        idx, u0, v0, du, dv, iu, iv, su, sv, zu, zv, t = (
            a[keep] for a in (idx, u0, v0, du, dv, iu, iv, su, sv, zu, zv, t)
        )
    return out


def _cast_circles(
    x0: FloatArray, y0: FloatArray, dx: FloatArray, dy: FloatArray, circles: FloatArray
) -> FloatArray:
    cx = circles[:, 0][None, :] - x0[:, None]
    cy = circles[:, 1][None, :] - y0[:, None]
    r2 = (circles[:, 2] ** 2)[None, :]
    b = cx * dx[:, None] + cy * dy[:, None]
    c = cx * cx + cy * cy - r2
    disc = b * b - c
    with np.errstate(invalid="ignore"):
        t = b - np.sqrt(disc)
    ok = (disc >= 0) & (c > 0) & (t >= 0)
    t = np.where(ok, t, np.inf)
    return np.asarray(t.min(axis=1), dtype=np.float64)
