"""Tests the calibrated head: the straight-line calibration, the floor types, mass balance."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.sim.body import SimBody
from controller.sim.dirt import (
    FLOOR_HEADS,
    DirtField,
    FloorHead,
    FloorKind,
    HeadKind,
    HeadModel,
)
from controller.sim.worldfile import build_world
from oi import commands as C
from oi.virtual_create2 import VirtualCreate2

TICK_S = 0.015
STRIP_X = (1.4, 1.6)  # a 0.2 m x 0.2 m strip of dust across the robot's path at y = 1


def _strip_run(floor: str, speed_m_s: float, passes: int, side_brush: bool = False) -> float:
    """What fraction of a strip the robot picks in ``passes`` straight passes at
    ``speed_m_s`` (forward, back, forward, ...): the straight-line test of IEC 62885-7."""
    inner = np.zeros((40, 60), dtype=bool)
    world, _ = build_world(inner, 0.05, (0.0, 0.0), floor=floor)
    xs = world.origin[0] + (np.arange(world.shape[1]) + 0.5) * world.resolution
    ys = world.origin[1] + (np.arange(world.shape[0]) + 0.5) * world.resolution
    X, Y = np.meshgrid(xs, ys)
    strip = (STRIP_X[0] < X) & (STRIP_X[1] > X) & (np.abs(Y - 1.0) < 0.1)
    laid = world.dirt.add(strip, 10.0)
    # No slip: the test measures the head, not the odometry.
    body = SimBody(world, (0.8, 1.0, 0.0), seed=1, slip_noise=0.0, slip_bias_sigma=0.0)
    dev = VirtualCreate2(body, seed=1)
    dev.receive(
        C.start() + C.full() + C.motors(main_brush=True, side_brush=side_brush, vacuum=True)
    )
    mm_s = round(1000 * speed_m_s)
    for k in range(passes):
        # Each leg runs from 0.8 m to 2.2 m or back: the whole head clears the strip.
        forward = k % 2 == 0
        dev.receive(C.drive_direct(mm_s, mm_s) if forward else C.drive_direct(-mm_s, -mm_s))
        for _ in range(10_000):
            dev.step(TICK_S)
            if (forward and body.x >= 2.2) or (not forward and body.x <= 0.8):
                break
        else:
            raise AssertionError("the robot never reached the end of its leg")
    dev.receive(C.drive_direct(0, 0))
    dev.step(TICK_S)
    d = world.dirt
    assert d.deposited == pytest.approx(d.picked + d.remaining, rel=1e-12)
    return 1.0 - float(d.amount[strip].sum()) / laid


@pytest.mark.parametrize("floor", ["hard", "carpet"])
@pytest.mark.parametrize("speed", [0.2, 0.3, 0.4, 0.5])
def test_the_straight_line_test_reproduces_the_documented_calibration(
    floor: str, speed: float
) -> None:
    head = FLOOR_HEADS[FloorKind(floor)]
    one = _strip_run(floor, speed, 1)
    five = _strip_run(floor, speed, 5)
    # The simulated robot matches the model's own figure (docs/physics.md §2)...
    assert one == pytest.approx(head.pass_fraction(speed, 1), abs=0.015)
    assert five == pytest.approx(head.pass_fraction(speed, 5), abs=0.015)
    # ...and the figures the calibration rests on (docs/physics.md §1).
    if floor == "hard":
        # One pass of a brush-roll head on a smooth hard floor: 85-95 % of loose sand;
        # five passes: CNET's 93 % of sand on hardwood over whole runs.
        assert 0.85 <= one <= 0.95
        assert 0.91 <= five <= 0.96
    else:
        # Carpet: the best robot takes about half the embedded dust (Which?), between CNET's
        # 28 % (low pile) and 71 % (mid pile) for an s9+.
        assert 0.40 <= one <= 0.50
        assert 0.45 <= five <= 0.56
    assert five > one


def test_the_take_falls_off_only_gently_with_speed_and_passes_help_the_embedded_pool() -> None:
    for kind, head in FLOOR_HEADS.items():
        slow, fast = head.pass_fraction(0.2), head.pass_fraction(0.5)
        assert 0 < slow - fast < 0.05, kind
        # The loose pool is gone after one pass: further passes take embedded dirt only.
        gain = head.pass_fraction(0.3, 5) - head.pass_fraction(0.3, 1)
        assert 0 < gain < 1.0 - head.loose_share, kind


def test_the_side_brush_sweeps_loose_dirt_only_and_adds_to_the_take() -> None:
    without = _strip_run("hard", 0.3, 1)
    with_brush = _strip_run("hard", 0.3, 1, side_brush=True)
    assert with_brush >= without
    # The strip's embedded tenth is out of the side brush's reach, so one pass stays at the
    # loose share plus what the head takes of the embedded pool (a tick's rounding aside).
    assert with_brush <= FLOOR_HEADS[FloorKind.HARD].pass_fraction(0.3) + 0.005


def test_the_legacy_head_is_still_the_first_order_model() -> None:
    inner = np.zeros((20, 60), dtype=bool)
    world, settings = build_world(inner, 0.05, (0.0, 0.0), dirt={"head": "legacy"})
    assert settings.head is HeadKind.LEGACY and world.dirt.head.kind is HeadKind.LEGACY
    world.dirt.add(world.free_area_mask(), 1.0)
    assert float(world.dirt.embedded.sum()) == 0.0
    body = SimBody(world, (0.5, 0.5, 0.0), seed=1, pickup_tau_s=0.5)
    dev = VirtualCreate2(body, seed=1)
    dev.receive(C.start() + C.full() + C.motors(main_brush=True, vacuum=True))
    # Standing still for 1 s: 1 - exp(-1 / 0.5) of what lies under the head.
    under = world.dirt.amount.copy()
    for _ in range(round(1.0 / TICK_S)):
        dev.step(TICK_S)
    taken = under - world.dirt.amount
    frac = taken[taken > 0] / under[taken > 0]
    assert np.allclose(frac, 1 - math.exp(-round(1.0 / TICK_S) * TICK_S / 0.5), atol=1e-9)


def test_floor_regions_and_bad_keys() -> None:
    inner = np.zeros((20, 40), dtype=bool)
    world, _ = build_world(
        inner, 0.05, (0.0, 0.0), floor="hard", floors=[{"rect": [0, 0, 1, 1], "floor": "carpet"}]
    )
    r, c = world.cell_of([0.5, 1.5], [0.5, 0.5])
    assert world.dirt.floor is not None
    assert world.dirt.floor[r[0], c[0]] == 1 and world.dirt.floor[r[1], c[1]] == 0
    with pytest.raises(ValueError, match=r"floor must be 'hard' \| 'carpet', got 'tiles'"):
        build_world(inner, 0.05, (0.0, 0.0), floor="tiles")
    with pytest.raises(ValueError, match=r"floors\[0\]"):
        build_world(inner, 0.05, (0.0, 0.0), floors=[{"rect": [0, 0, 1, 1]}])
    with pytest.raises(ValueError, match=r"dirt\.head"):
        build_world(inner, 0.05, (0.0, 0.0), dirt={"head": "strong"})
    with pytest.raises(ValueError, match="loose_share"):
        FloorHead(loose_share=1.5, tau_loose_s=0.1, tau_embedded_s=8.0)


@given(
    st.lists(
        st.tuples(
            st.floats(0.0, 2.0),  # units laid per cell
            st.floats(0.0, 0.5),  # seconds under the head
            st.floats(0.0, 1.0),  # motor efficiency
            st.floats(0.0, 1.0),  # side brush duty
            st.integers(0, 15),  # first head cell
        ),
        min_size=1,
        max_size=25,
    ),
    st.sampled_from(list(HeadKind)),
)
def test_mass_balance_with_two_pools_and_mixed_floors(
    ops: list[tuple[float, float, float, float, int]], kind: HeadKind
) -> None:
    floor = np.zeros((4, 8), dtype=np.int8)
    floor[:, 4:] = 1  # half hard, half carpet
    field = DirtField(np.zeros((4, 8)), head=HeadModel(kind), floor=floor)
    for units, dt, eff, duty, k in ops:
        mask = np.zeros((4, 8), dtype=bool)
        mask.ravel()[k : k + 9] = True
        field.add(mask, units)
        head = np.arange(k, min(k + 6, 32), dtype=np.intp)
        side = np.arange(min(k + 6, 32), min(k + 9, 32), dtype=np.intp)
        if kind is HeadKind.CALIBRATED:
            field.pick_two_pool(head, side, dt, eff, duty)
        else:
            field.pick_at(head, eff * -math.expm1(-dt / 0.5))
        # Picked + left = deposited, and nothing is ever negative in either pool.
        assert field.deposited == pytest.approx(field.picked + field.remaining, rel=1e-12)
        assert (field.amount >= 0).all() and (field.embedded >= 0).all()
        assert (field.embedded <= field.amount + 1e-12).all()


@pytest.mark.parametrize("side_brush", [False, True])
def test_the_side_brush_sweeps_the_wall_band_the_head_cannot_reach(side_brush: bool) -> None:
    inner = np.zeros((40, 60), dtype=bool)
    inner[:10, :] = True  # a wall along y = 0.5 m, on the robot's right as it drives +x
    world, _ = build_world(inner, 0.05, (0.0, 0.0))
    xs = world.origin[0] + (np.arange(world.shape[1]) + 0.5) * world.resolution
    ys = world.origin[1] + (np.arange(world.shape[0]) + 0.5) * world.resolution
    X, Y = np.meshgrid(xs, ys)
    band = (Y > 0.5) & (Y < 0.55) & (X > 1.2) & (X < 1.8)  # the 5 cm against the wall
    laid = world.dirt.add(band, 10.0)
    # 1 cm from the wall: the head's edge is 3 cm from it, the side brush's disc reaches it.
    body = SimBody(world, (0.8, 0.5 + 0.18, 0.0), seed=1, slip_noise=0.0, slip_bias_sigma=0.0)
    dev = VirtualCreate2(body, seed=1)
    dev.receive(
        C.start()
        + C.full()
        + C.motors(main_brush=True, side_brush=side_brush, vacuum=True)
        + C.drive_direct(300, 300)
    )
    while body.x < 2.2:
        dev.step(TICK_S)
    picked = 1.0 - float(world.dirt.amount[band].sum()) / laid
    if side_brush:
        # Its loose share, swept into the head's path.
        assert picked == pytest.approx(FLOOR_HEADS[FloorKind.HARD].loose_share, abs=0.02)
    else:
        assert picked == 0.0


def test_the_workshop_world_has_a_carpeted_corner_and_loads() -> None:
    from controller.sim.worldfile import load_world, shipped_worlds

    world, settings = load_world(shipped_worlds() / "workshop.json")
    assert settings.head is HeadKind.CALIBRATED and len(world.docks) == 3
    floor = world.dirt.floor
    assert floor is not None
    r, c = world.cell_of([6.5, 2.0], [4.7, 1.5])
    assert floor[r[0], c[0]] == 1 and floor[r[1], c[1]] == 0  # carpet office, hard floor
    # A deposit on carpet is about half embedded, on the hard floor a tenth.
    world.dirt.add(world.free_area_mask(), 1.0)
    share = world.dirt.embedded / np.maximum(world.dirt.amount, 1e-12)
    assert share[r[0], c[0]] == pytest.approx(0.55) and share[r[1], c[1]] == pytest.approx(0.10)
