"""For the dirt bound, water-filling head time over cells is optimal, monotone, and inverts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.eval.dirtbound import head_time_for, least_remaining, single_pass_remaining

TAU = 0.5

cells = st.integers(1, 12).flatmap(
    lambda n: st.tuples(
        st.lists(st.floats(0.0, 80.0), min_size=n, max_size=n),
        # A cell's cleanable floor: none, or some 5 cm pixels of a 0.4 m cell.
        st.lists(st.one_of(st.just(0.0), st.floats(0.0025, 0.16)), min_size=n, max_size=n),
    )
)


def left_with(d: np.ndarray, a: np.ndarray, t: np.ndarray) -> float:
    return float(np.where(a > 0, d * np.exp(-t / TAU), d).sum() / d.sum())


@given(cells, st.floats(0.0, 5.0), st.lists(st.floats(0.0, 1.0), min_size=12, max_size=12))
def test_no_spreading_of_the_same_head_time_leaves_less(
    da: tuple[list[float], list[float]], head: float, weights: list[float]
) -> None:
    d, a = np.array(da[0]), np.array(da[1])
    if d.sum() <= 0:
        assert least_remaining(d, a, TAU, head) == 0.0
        return
    best = least_remaining(d, a, TAU, head)
    # Any other spreading of the same head time (m² s) over the cells with floor.
    w = np.array(weights[: d.size]) * (a > 0)
    if w.sum() > 1e-6:
        t = np.zeros_like(d)
        t[a > 0] = head * w[a > 0] / float((w * a)[a > 0].sum())
        assert best <= left_with(d, a, t) + 1e-9
    unreachable = float(d[a <= 0].sum() / d.sum())
    assert unreachable - 1e-12 <= best <= 1.0 + 1e-12


@given(cells, st.floats(0.0, 3.0), st.floats(0.0, 3.0))
def test_more_head_time_never_leaves_more(
    da: tuple[list[float], list[float]], h1: float, h2: float
) -> None:
    d, a = np.array(da[0]), np.array(da[1])
    lo, hi = sorted((h1, h2))
    assert least_remaining(d, a, TAU, hi) <= least_remaining(d, a, TAU, lo) + 1e-9


@given(cells, st.floats(0.005, 0.5))
def test_head_time_for_is_the_least_that_reaches_the_fraction(
    da: tuple[list[float], list[float]], frac: float
) -> None:
    d, a = np.array(da[0]), np.array(da[1])
    need = head_time_for(d, a, TAU, frac)
    if d.sum() <= 0 or need == 0.0:
        assert least_remaining(d, a, TAU, 0.0) <= frac
        return
    if math.isinf(need):
        assert float(d[a <= 0].sum() / d.sum()) >= frac
        return
    assert least_remaining(d, a, TAU, need) <= frac + 1e-6
    assert least_remaining(d, a, TAU, 0.98 * need) > frac - 1e-6


def test_one_cell_is_plain_exponential_decay() -> None:
    # 0.16 m² for 0.5 s of head time per m² ... t = H / A seconds over the whole cell.
    assert least_remaining(np.array([40.0]), np.array([0.16]), TAU, 0.08) == pytest.approx(
        math.exp(-0.5 / TAU)
    )
    assert head_time_for(np.array([40.0]), np.array([0.16]), TAU, 0.02) == pytest.approx(
        0.16 * TAU * math.log(50.0), rel=1e-6
    )


def test_bad_input_names_the_argument() -> None:
    d, a = np.array([1.0, 2.0]), np.array([0.1, 0.1])
    with pytest.raises(ValueError, match="one value per cell"):
        least_remaining(d, a[:1], TAU, 1.0)
    with pytest.raises(ValueError, match="dirt"):
        least_remaining(-d, a, TAU, 1.0)
    with pytest.raises(ValueError, match="area"):
        least_remaining(d, a * np.nan, TAU, 1.0)
    with pytest.raises(ValueError, match="tau_s"):
        least_remaining(d, a, 0.0, 1.0)
    with pytest.raises(ValueError, match="head_m2s"):
        least_remaining(d, a, TAU, -1.0)
    with pytest.raises(ValueError, match="fraction"):
        head_time_for(d, a, TAU, 0.0)


DEPTH, CELL, SPEED = 0.2, 0.4, 0.25


@given(cells, st.lists(st.floats(0.0, 4.0), min_size=12, max_size=12))
def test_a_driven_dwell_plan_leaves_no_less_than_the_water_filling_bound(
    da: tuple[list[float], list[float]], dwell: list[float]
) -> None:
    d, a = np.array(da[0]), np.array(da[1])
    w = np.array(dwell[: d.size])
    got = single_pass_remaining(d, a, TAU, w, cell_m=CELL, speed_m_s=SPEED, head_depth_m=DEPTH)
    if d.sum() <= 0:
        assert got == 0.0
        return
    # The plan's head time per cell is its seconds under the head times its floor: the
    # optimal spread of that much head time cannot leave more.
    t = DEPTH / SPEED + DEPTH * w / CELL
    assert got == pytest.approx(left_with(d, a, t), abs=1e-12)
    assert least_remaining(d, a, TAU, float((a * t).sum())) <= got + 1e-9


@given(cells, st.floats(0.0, 3.0), st.floats(0.0, 3.0))
def test_longer_dwell_never_leaves_more(
    da: tuple[list[float], list[float]], w1: float, w2: float
) -> None:
    d, a = np.array(da[0]), np.array(da[1])
    lo, hi = sorted((w1, w2))

    def left(w: float) -> float:
        return single_pass_remaining(d, a, TAU, np.full(d.size, w), cell_m=CELL, speed_m_s=SPEED)

    assert left(hi) <= left(lo) + 1e-12


def test_single_pass_without_dwell_leaves_one_pass_share() -> None:
    d, a = np.array([10.0, 30.0, 5.0]), np.array([0.16, 0.16, 0.0])
    got = single_pass_remaining(d, a, TAU, np.zeros(3), cell_m=CELL, speed_m_s=SPEED)
    # 0.8 s under the head at 0.25 m/s leaves exp(-1.6); the unreachable 5 all stays.
    assert got == pytest.approx((40.0 * math.exp(-1.6) + 5.0) / 45.0)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"cell_m": 0.0, "speed_m_s": 0.25}, "cell_m must be"),
        ({"cell_m": 0.4, "speed_m_s": math.nan}, "speed_m_s must be"),
    ],
)
def test_single_pass_rejects_bad_geometry(kw: dict[str, float], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        single_pass_remaining(np.ones(2), np.ones(2), TAU, np.zeros(2), **kw)


def test_single_pass_rejects_bad_dwell() -> None:
    with pytest.raises(ValueError, match="one value per cell"):
        single_pass_remaining(np.ones(2), np.ones(2), TAU, np.zeros(3), cell_m=0.4, speed_m_s=0.25)
    with pytest.raises(ValueError, match="dwell_s must be finite"):
        single_pass_remaining(
            np.ones(2), np.ones(2), TAU, np.array([1.0, -1.0]), cell_m=0.4, speed_m_s=0.25
        )
