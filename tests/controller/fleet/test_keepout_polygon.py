"""A config's keep-out polygon becomes rectangles that cover all of it and little else."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.fleet.keepout import config_zones, polygon_rectangles
from controller.runtime.config import KeepoutPolygon, KeepoutRect

STEP = 0.05


def _inside(points: list[tuple[float, float]], x: float, y: float) -> bool:
    """Even-odd point in polygon, the plain textbook loop (the reference)."""
    hit = False
    for (ax, ay), (bx, by) in zip(points, points[1:] + points[:1], strict=True):
        if (ay > y) != (by > y) and x < ax + (y - ay) * (bx - ax) / (by - ay):
            hit = not hit
    return hit


def _covered(zones: list[tuple[float, float, float, float]], x: float, y: float) -> bool:
    return any(x0 <= x <= x1 and y0 <= y <= y1 for x0, y0, x1, y1 in zones)


# A star-shaped polygon round a centre: radii at sorted angles (concave more often than not).
_polygon = st.lists(
    st.tuples(st.floats(0.0, 2 * math.pi), st.floats(0.1, 2.0)), min_size=3, max_size=9,
    unique_by=lambda p: round(p[0], 2),
).map(lambda ps: [(3.0 + r * math.cos(a), 2.0 + r * math.sin(a)) for a, r in sorted(ps)])  # fmt: skip


@settings(max_examples=60, deadline=None)
@given(poly=_polygon, seed=st.integers(0, 2**16))
def test_every_point_of_the_polygon_is_covered_and_little_beyond_it(
    poly: list[tuple[float, float]], seed: int
) -> None:
    zones = polygon_rectangles(tuple(poly), STEP)
    rng = np.random.default_rng(seed)
    xs, ys = [p[0] for p in poly], [p[1] for p in poly]
    for x, y in zip(rng.uniform(min(xs), max(xs), 400), rng.uniform(min(ys), max(ys), 400),
                    strict=True):  # fmt: skip
        if _inside(poly, x, y):
            assert _covered(zones, x, y), (x, y)
    # Beyond the outline by more than a square's diagonal, nothing is covered.
    edges = list(zip(poly, poly[1:] + poly[:1], strict=True))
    for x, y in zip(rng.uniform(min(xs) - 0.5, max(xs) + 0.5, 400),
                    rng.uniform(min(ys) - 0.5, max(ys) + 0.5, 400), strict=True):  # fmt: skip
        if not _inside(poly, x, y) and _distance_to_edges(edges, x, y) > STEP * math.sqrt(2):
            assert not _covered(zones, x, y), (x, y)


def _distance_to_edges(
    edges: list[tuple[tuple[float, float], tuple[float, float]]], x: float, y: float
) -> float:
    best = math.inf
    for (ax, ay), (bx, by) in edges:
        dx, dy = bx - ax, by - ay
        t = max(0.0, min(1.0, ((x - ax) * dx + (y - ay) * dy) / (dx * dx + dy * dy or 1.0)))
        best = min(best, math.hypot(x - ax - t * dx, y - ay - t * dy))
    return best


def test_an_l_shaped_zone_leaves_its_inner_corner_open() -> None:
    """Before, a polygon was kept out of by its bounding rectangle: an L round a corner
    closed the whole square it sits in."""
    ell = KeepoutPolygon(((0.0, 0.0), (2.0, 0.0), (2.0, 0.5), (0.5, 0.5), (0.5, 2.0), (0.0, 2.0)))
    zones = config_zones((ell, KeepoutRect(5.0, 5.0, 6.0, 6.0)))
    assert (5.0, 5.0, 6.0, 6.0) in zones
    assert _covered(list(zones), 0.25, 1.9) and _covered(list(zones), 1.9, 0.25)
    assert not _covered(list(zones), 1.5, 1.5)  # the open floor inside the L's corner
