"""Pure pursuit's path geometry searches the closest point forward and finds the point s along."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.motion.pursuit import PurePursuit, arc_lengths

coord = st.floats(-5.0, 5.0, allow_nan=False)
# Repeated points (zero-length segments) happen when a leg starts where the robot stands.
polyline = st.lists(st.tuples(coord, coord), min_size=1, max_size=30).map(
    lambda pts: np.array(pts, dtype=np.float64)
)


def _distance_to_segments(
    points: npt.NDArray[np.float64], x: float, y: float, lo: int, hi: int
) -> tuple[float, float]:
    """Brute force: the least distance from (x, y) to segments lo..hi-1, and the arc length
    of the point where it is reached (the first such segment)."""
    cum = arc_lengths(points)
    best, best_s = math.inf, 0.0
    for j in range(lo, hi):
        a, b = points[j], points[j + 1]
        ab = b - a
        l2 = float(ab @ ab)
        t = 0.0 if l2 == 0 else min(1.0, max(0.0, float((np.array([x, y]) - a) @ ab) / l2))
        d = math.hypot(a[0] + t * ab[0] - x, a[1] + t * ab[1] - y)
        if d < best - 1e-12:
            best, best_s = d, float(cum[j]) + t * math.sqrt(l2)
    return best, best_s


@given(polyline, coord, coord, st.integers(0, 40), st.booleans())
def test_progress_is_the_closest_point_in_the_window(
    points: npt.NDArray[np.float64], x: float, y: float, start: int, with_cum: bool
) -> None:
    cum = arc_lengths(points) if with_cum else None
    seg, s = PurePursuit.progress(points, x, y, start, window=12, cum=cum)
    n = len(points) - 1
    if n <= 0:
        assert (seg, s) == (0, 0.0)
        return
    lo, hi = min(start, n - 1), min(start + 12, n)
    assert lo <= seg < hi  # forward only, within the window
    best, _ = _distance_to_segments(points, x, y, lo, hi)
    # The point it reports lies on the path at arc length s, at the least distance.
    px, py = PurePursuit.point_at(points, s)
    assert math.hypot(px - x, py - y) <= best + 1e-7
    total = float(arc_lengths(points)[-1])
    assert -1e-9 <= s <= total + 1e-9


@given(polyline, st.floats(0.0, 80.0, allow_nan=False))
def test_point_at_walks_the_path(points: npt.NDArray[np.float64], s: float) -> None:
    cum = arc_lengths(points)
    p = PurePursuit.point_at(points, s, cum)
    assert p == PurePursuit.point_at(points, s)  # the cached lengths change nothing
    if len(points) == 1 or s >= cum[-1]:
        assert p == (float(points[-1, 0]), float(points[-1, 1]))
        return
    # On the segment that holds s, as far from its start as s is from the segment's start.
    i = max(0, int(np.searchsorted(cum, s, side="right")) - 1)
    a = points[i]
    assert math.hypot(p[0] - a[0], p[1] - a[1]) <= max(0.0, s - cum[i]) + 1e-9
    assert math.dist(p, points[i + 1]) <= cum[i + 1] - max(s, cum[i]) + 1e-9


@given(polyline, coord, coord, st.integers(0, 40), st.floats(0.0, 3.0, allow_nan=False))
def test_progress_stops_at_the_horizon(
    points: npt.NDArray[np.float64], x: float, y: float, start: int, horizon: float
) -> None:
    # With a horizon, only segments that begin within it of the closest point on the start
    # segment count: a path that returns to the robot later is not taken for progress.
    cum = arc_lengths(points)
    seg, s = PurePursuit.progress(points, x, y, start, window=12, cum=cum, horizon=horizon)
    n = len(points) - 1
    if n <= 0:
        assert (seg, s) == (0, 0.0)
        return
    lo = min(start, n - 1)
    _, s0 = _distance_to_segments(points, x, y, lo, lo + 1)

    def end(slack: float) -> int:  # one past the last segment that begins in the horizon
        hi = lo + 1
        while hi < min(start + 12, n) and cum[hi] <= s0 + horizon + slack:
            hi += 1
        return hi

    # (Float sums of the lengths may differ in the last bits: a segment that begins just at
    # the horizon may go either way.)
    assert lo <= seg < end(1e-9)
    best, _ = _distance_to_segments(points, x, y, lo, end(-1e-9))
    px, py = PurePursuit.point_at(points, s)
    assert math.hypot(px - x, py - y) <= best + 1e-7
    # No horizon is the same as an endless one.
    assert PurePursuit.progress(points, x, y, start, cum=cum, horizon=1e9) == (
        PurePursuit.progress(points, x, y, start, cum=cum)
    )


def test_progress_rejects_a_negative_horizon() -> None:
    pts = np.array([(0.0, 0.0), (1.0, 0.0)])
    with pytest.raises(ValueError, match=r"horizon must be in \[0, inf\) m, got -0.1"):
        PurePursuit.progress(pts, 0.0, 0.0, 0, horizon=-0.1)
