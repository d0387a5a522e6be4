"""Tests the simulated world's dirt: Poisson deposits, pick-up, conservation, the dirt sensor."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.sim.body import SimBody
from controller.sim.dirt import PAPER_CELL_M, DirtField, pickup_fraction, rate_grid
from controller.sim.worldfile import build_world, load_world
from oi import commands as C
from oi.virtual_create2 import VirtualCreate2


@given(
    st.lists(
        st.tuples(
            st.floats(0.0, 30.0),  # seconds of deposit
            st.integers(0, 9),  # row
            st.integers(0, 9),  # column
            st.floats(0.0, 1.0),  # fraction picked
        ),
        min_size=1,
        max_size=30,
    ),
    st.integers(0, 2**32 - 1),
)
def test_mass_is_conserved(ops: list[tuple[float, int, int, float]], seed: int) -> None:
    rng = np.random.default_rng(seed)
    field = DirtField(np.full((10, 10), 0.5))
    for dt, r, c, frac in ops:
        field.deposit(dt, rng)
        field.pick(np.array([r, (r + 3) % 10]), np.array([c, c]), frac)
        assert field.deposited == pytest.approx(field.picked + field.remaining, rel=1e-12)
        assert (field.amount >= 0).all()


def test_deposits_are_poisson_with_the_configured_rate() -> None:
    rng = np.random.default_rng(7)
    field = DirtField(np.full((40, 40), 0.01))
    for _ in range(100):
        field.deposit(1.0, rng)
    # Integer units, mean rate x time, variance equal to the mean.
    assert np.array_equal(field.amount, np.round(field.amount))
    assert field.amount.mean() == pytest.approx(1.0, rel=0.05)
    assert field.amount.var() == pytest.approx(1.0, rel=0.15)


def test_longer_dwell_and_repeated_passes_remove_more() -> None:
    once = pickup_fraction(0.5, 0.5, 1.0)
    assert 0 < pickup_fraction(0.25, 0.5, 1.0) < once < pickup_fraction(1.0, 0.5, 1.0) < 1
    # Two passes of 0.5 s each remove as much as one pass of 1 s.
    left_twice = (1 - once) ** 2
    assert 1 - left_twice == pytest.approx(pickup_fraction(1.0, 0.5, 1.0))
    with pytest.raises(ValueError, match="efficiency"):
        pickup_fraction(0.1, 0.5, 1.5)
    with pytest.raises(ValueError, match="tau_s"):
        pickup_fraction(0.1, 0.0, 1.0)


def test_world_file_units_are_counts_per_paper_cell_per_cycle() -> None:
    floor = np.ones((16, 16), dtype=bool)  # 0.8 m x 0.8 m at 5 cm: four paper cells
    rate = rate_grid((16, 16), 0.05, (0.0, 0.0), 3600.0, 10.0, [], floor)
    per_cycle = rate * 3600.0
    block = per_cycle[:8, :8].sum()
    assert block == pytest.approx(10.0)
    assert PAPER_CELL_M == 0.4


def test_factory_dirt_lands_in_the_papers_dwell_table_range() -> None:
    world, settings = load_world()
    expect = world.dirt.rate * settings.cycle_s
    p = world.pad
    inner = expect[p:-p, p:-p]
    coarse = inner.reshape(inner.shape[0] // 8, 8, inner.shape[1] // 8, 8).sum(axis=(1, 3))
    floor = coarse > 0
    assert 0.5 < np.percentile(coarse[floor], 10) < 5  # background aisles
    assert 40 < coarse.max() < 100  # hot spots by the machines, around 65 counts


def test_vacuum_picks_dirt_and_the_sensor_counts_it() -> None:
    inner = np.zeros((40, 60), dtype=bool)
    world, _ = build_world(inner, 0.05, (0.0, 0.0))
    floor = world.free_area_mask()
    world.dirt.amount[floor] = 4.0
    world.dirt.deposited = float(world.dirt.amount.sum())
    body = SimBody(world, (0.4, 1.0, 0.0), seed=3)
    dev = VirtualCreate2(body, seed=3)
    dev.receive(
        C.start() + C.full() + C.motors(main_brush=True, vacuum=True) + C.drive_direct(150, 150)
    )
    counts = 0
    for _ in range(round(10 / 0.015)):
        dev.step(0.015)
        counts += body.sense().dirt_detect
    assert body.dirt_picked > 100
    assert counts == pytest.approx(body.dirt_picked, rel=0.15)
    d = world.dirt
    assert d.deposited == pytest.approx(d.picked + d.remaining)
    # Without brushes or vacuum nothing is picked up.
    before = d.picked
    dev.receive(C.motors())
    for _ in range(200):
        dev.step(0.015)
    assert d.picked == before
    assert math.isfinite(d.remaining)


def _dirty_patch_body(tau_s: float) -> tuple[SimBody, VirtualCreate2, np.ndarray]:
    """A robot at (0.5, 1.0) heading +x on a clean floor with one dirty 0.2 m x 0.2 m patch
    centred on its path 1 m ahead, under the legacy head (one pool, time constant tau_s)."""
    inner = np.zeros((40, 60), dtype=bool)
    world, _ = build_world(inner, 0.05, (0.0, 0.0), dirt={"head": "legacy"})
    xs = world.origin[0] + (np.arange(world.shape[1]) + 0.5) * world.resolution
    ys = world.origin[1] + (np.arange(world.shape[0]) + 0.5) * world.resolution
    X, Y = np.meshgrid(xs, ys)
    patch = (np.abs(X - 1.5) < 0.1) & (np.abs(Y - 1.0) < 0.1)
    world.dirt.amount[patch] = 10.0
    world.dirt.deposited = float(world.dirt.amount.sum())
    body = SimBody(world, (0.5, 1.0, 0.0), seed=5, pickup_tau_s=tau_s)
    dev = VirtualCreate2(body, seed=5)
    dev.receive(C.start() + C.full() + C.motors(main_brush=True, side_brush=True, vacuum=True))
    return body, dev, patch


def _run(dev: VirtualCreate2, seconds: float) -> None:
    for _ in range(round(seconds / 0.015)):
        dev.step(0.015)


@pytest.mark.parametrize("tau_s", [0.3, 0.5])
def test_one_pass_at_quarter_speed_removes_most_and_a_dwell_removes_more(tau_s: float) -> None:
    body, dev, patch = _dirty_patch_body(tau_s)
    d = body.world.dirt
    before = float(d.amount[patch].sum())
    dev.receive(C.drive_direct(250, 250))
    _run(dev, 8.0)  # 2 m: over the patch and well past it
    assert body.x > 2.0
    pass_removed = 1.0 - float(d.amount[patch].sum()) / before
    # The head is 0.2 m deep: 0.8 s over each cell, 1 - exp(-0.8 / tau).
    assert pass_removed > 1.0 - math.exp(-0.8 / tau_s) - 0.03
    assert pass_removed > 0.8
    assert pass_removed < 0.97  # one pass never takes it all
    assert d.deposited == pytest.approx(d.picked + d.remaining, rel=1e-12)

    body2, dev2, _ = _dirty_patch_body(tau_s)
    d2 = body2.world.dirt
    dev2.receive(C.drive_direct(250, 250))
    _run(dev2, 4.0)  # the axle stops at 1.5 m, the patch's centre
    dev2.receive(C.drive_direct(0, 0))
    _run(dev2, 3.0)
    assert abs(body2.x - 1.5) < 0.05
    dwell_removed = 1.0 - float(d2.amount[patch].sum()) / before
    assert dwell_removed > pass_removed
    assert dwell_removed > 0.95


def test_the_footprint_is_a_head_plus_a_side_brush_on_the_right() -> None:
    from controller.sim.dirt import MAIN_HEAD_DEPTH_M, MAIN_HEAD_WIDTH_M, footprint_cells

    res = 0.05
    for theta in (0.0, 0.7, math.pi / 2, -2.0):
        hr, hc, sr, sc = footprint_cells(0.5, 0.5, theta, res)
        head_area = hr.size * res * res
        assert head_area == pytest.approx(MAIN_HEAD_WIDTH_M * MAIN_HEAD_DEPTH_M, rel=0.25)
        cells = set(zip(hr.tolist(), hc.tolist(), strict=True))
        side = set(zip(sr.tolist(), sc.tolist(), strict=True))
        assert len(cells) == hr.size and len(side) == sr.size and not cells & side
        # Side-brush cells lie ahead and to the right of the axle (y left in the robot frame).
        c, s = math.cos(theta), math.sin(theta)
        for r, k in side:
            dx, dy = k * res, r * res
            assert c * dx + s * dy > 0.0
            assert -s * dx + c * dy < 0.0
    with pytest.raises(ValueError, match="fx"):
        footprint_cells(1.5, 0.5, 0.0, res)
    with pytest.raises(ValueError, match="resolution"):
        footprint_cells(0.5, 0.5, 0.0, 0.0)


def test_the_side_brush_widens_the_swath_on_the_right() -> None:
    def swath(side: bool) -> float:
        inner = np.zeros((40, 60), dtype=bool)
        world, _ = build_world(inner, 0.05, (0.0, 0.0))
        floor = world.free_area_mask()
        world.dirt.amount[floor] = 1.0
        world.dirt.deposited = float(world.dirt.amount.sum())
        body = SimBody(world, (0.5, 1.0, 0.0), seed=2)
        dev = VirtualCreate2(body, seed=2)
        dev.receive(
            C.start()
            + C.full()
            + C.motors(main_brush=True, side_brush=side, vacuum=True)
            + C.drive_direct(250, 250)
        )
        _run(dev, 6.0)
        # Width of the cleaned band, from the cells more than half cleaned in one column.
        col = int((1.5 - world.origin[0]) / world.resolution)
        return float(((world.dirt.amount[:, col] < 0.5) & floor[:, col]).sum()) * world.resolution

    without, with_side = swath(False), swath(True)
    assert 0.25 <= without <= 0.35
    assert 0.35 <= with_side <= 0.42


def test_footprints_in_a_batch_are_the_cells_of_one_at_a_time() -> None:
    from controller.sim.dirt import footprint_cells, footprint_masks

    rng = np.random.default_rng(11)
    fx, fy = rng.uniform(0, 1, 16), rng.uniform(0, 1, 16)
    for theta in (0.0, 0.3, -2.9, 5.0):
        (dr, dc), head, side = footprint_masks(fx, fy, theta, 0.05)
        for i in range(fx.size):
            hr, hc, sr, sc = footprint_cells(float(fx[i]), float(fy[i]), theta, 0.05)
            assert (dr[head[i]].tolist(), dc[head[i]].tolist()) == (hr.tolist(), hc.tolist())
            assert (dr[side[i]].tolist(), dc[side[i]].tolist()) == (sr.tolist(), sc.tolist())
    with pytest.raises(ValueError, match="theta"):
        footprint_masks(fx, fy, math.inf, 0.05)


def test_pick_at_takes_what_pick_flat_takes() -> None:
    a, b = DirtField(np.full((10, 10), 0.5)), DirtField(np.full((10, 10), 0.5))
    a.deposit(20.0, np.random.default_rng(2))
    b.deposit(20.0, np.random.default_rng(2))
    cells = [3, 17, 18, 44, 99]
    got_a = a.pick_at(np.array(cells), 0.3)
    got_b = b.pick_flat(cells, 0.3)
    assert got_a == pytest.approx(got_b, rel=1e-12) and got_a > 0
    np.testing.assert_array_equal(a.amount, b.amount)
    assert a.picked == pytest.approx(b.picked, rel=1e-12)
    with pytest.raises(ValueError, match="fraction"):
        a.pick_at(np.array(cells), 1.5)


def test_a_rebound_rate_is_what_falls_next() -> None:
    field = DirtField(np.full((10, 10), 0.5))
    rng = np.random.default_rng(4)
    assert field.deposit(10.0, rng) > 0
    field.rate = np.zeros((10, 10))
    assert field.deposit(10.0, rng) == 0.0
    only = np.zeros((10, 10))
    only[2, 3] = 5.0
    field.rate = only
    before = field.amount.copy()
    assert field.deposit(10.0, rng) > 0
    grew = field.amount != before
    assert grew[2, 3] and grew.sum() == 1
