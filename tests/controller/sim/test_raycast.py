"""Ray casting in the simulated world against analytic scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.sim.raycast import cast, scan
from controller.sim.worldfile import build_world

W, H = 4.0, 3.0  # a square room: walls on cell boundaries at x = 0, W and y = 0, H


def square_room():  # type: ignore[no-untyped-def]
    inner = np.zeros((round(H / 0.05), round(W / 0.05)), dtype=bool)
    world, _ = build_world(inner, 0.05, (0.0, 0.0))
    return world


ROOM = square_room()


def analytic(x: float, y: float, a: np.ndarray) -> np.ndarray:
    dx, dy = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        tx = np.where(dx > 0, (W - x) / dx, np.where(dx < 0, -x / dx, np.inf))
        ty = np.where(dy > 0, (H - y) / dy, np.where(dy < 0, -y / dy, np.inf))
    return np.minimum(tx, ty)


positions = st.tuples(
    st.floats(0.2, W - 0.2), st.floats(0.2, H - 0.2), st.floats(-math.pi, math.pi)
)


@given(positions)
def test_scan_matches_the_square_room(p: tuple[float, float, float]) -> None:
    x, y, heading = p
    a = heading + (np.arange(44, 726) - 384) * (2 * math.pi / 1024)
    expect = analytic(x, y, a)
    got = scan(ROOM, x, y, a, 10.0)
    np.testing.assert_allclose(got, expect, rtol=0, atol=1e-9)


@given(positions)
def test_grid_traversal_matches_the_square_room(p: tuple[float, float, float]) -> None:
    x, y, heading = p
    a = heading + np.linspace(-math.pi, math.pi, 97)
    np.testing.assert_allclose(cast(ROOM, x, y, a, 10.0), analytic(x, y, a), rtol=0, atol=1e-9)


def test_axis_aligned_rays_on_cell_boundaries() -> None:
    # Exactly on a boundary, exactly along an axis: the cases that break naive traversal.
    a = np.array([0.0, math.pi / 2, math.pi, -math.pi / 2, -math.pi])
    for x, y in [(1.0, 1.0), (2.0, 1.5), (0.5, 0.25)]:
        expect = analytic(x, y, a)
        np.testing.assert_allclose(scan(ROOM, x, y, a, 10.0), expect, atol=1e-9)
        np.testing.assert_allclose(cast(ROOM, x, y, a, 10.0), expect, atol=1e-9)


def test_max_range_and_round_robots() -> None:
    x, y = 1.0, 1.5
    a = np.array([0.0, math.pi])
    r = scan(ROOM, x, y, a, 2.0)
    assert math.isinf(r[0]) and r[1] == 1.0  # 3 m to the east wall is beyond 2 m
    other = np.array([[2.0, 1.5, 0.17]])
    r = scan(ROOM, x, y, a, 10.0, other)
    assert r[0] == pytest.approx(1.0 - 0.17) and r[1] == pytest.approx(1.0)
    # A robot does not see the circle it stands in.
    own = np.array([[x, y, 0.17]])
    np.testing.assert_allclose(scan(ROOM, x, y, a, 10.0, own), analytic(x, y, a))


def test_scan_agrees_with_traversal_among_obstacles() -> None:
    inner = np.zeros((60, 80), dtype=bool)
    world, _ = build_world(
        inner,
        0.05,
        (0.0, 0.0),
        obstacles=[[1.0, 1.0, 1.6, 1.3], [2.5, 0.5, 2.7, 2.5]],
        walls=[[0.3, 2.7, 3.5, 1.9]],
    )
    rng = np.random.default_rng(3)
    a = np.linspace(-math.pi, math.pi, 682, endpoint=False)
    for _ in range(20):
        x, y = rng.uniform(0.2, 3.8), rng.uniform(0.2, 2.8)
        if not world.is_free(x, y):
            continue
        np.testing.assert_allclose(scan(world, x, y, a, 6.0), cast(world, x, y, a, 6.0), atol=1e-9)


def test_a_kept_fan_turned_by_the_heading_scans_as_absolute_angles() -> None:
    from controller.sim.raycast import Fan, scan_fan

    inner = np.zeros((60, 80), dtype=bool)
    world, _ = build_world(inner, 0.05, (0.0, 0.0), obstacles=[[1.0, 1.0, 1.6, 1.3]])
    rel = (np.arange(44, 726) - 384) * (2 * math.pi / 1024)  # the URG-04LX's steps
    fan = Fan(rel)
    rng = np.random.default_rng(5)
    circles = np.array([[2.0, 2.0, 0.17], [3.0, 0.6, 0.06]])
    for _ in range(30):
        x, y, th = rng.uniform(0.2, 3.8), rng.uniform(0.2, 2.8), rng.uniform(-4.0, 4.0)
        if not world.is_free(x, y):
            continue
        got = scan_fan(world, x, y, th, fan, 6.0, circles)
        np.testing.assert_allclose(got, scan(world, x, y, rel + th, 6.0, circles), atol=1e-9)
        np.testing.assert_allclose(got, cast(world, x, y, rel + th, 6.0, circles), atol=1e-9)
    with pytest.raises(ValueError, match="max_range"):
        scan_fan(world, 1.0, 1.0, 0.0, fan, 0.0)
