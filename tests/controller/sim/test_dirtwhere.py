"""Tests where the dirt is left: the head's pass counts, the obstacle band, the breakdown."""

from __future__ import annotations

import numpy as np
import pytest

from controller.sim.body import SimBody
from controller.sim.dirtwhere import obstacle_band, where_left
from controller.sim.worldfile import build_world
from oi import commands as C
from oi.virtual_create2 import VirtualCreate2


def test_the_band_is_the_floor_within_ten_cm_of_an_obstacle() -> None:
    inner = np.zeros((40, 40), dtype=bool)
    world, _ = build_world(inner, 0.05, (0.0, 0.0), obstacles=[[0.9, 0.9, 1.1, 1.1]])
    band = obstacle_band(world)
    free = world.free_area_mask()
    assert not (band & ~free).any()
    # The machine's east face is at x = 1.1: cells out to 1.2 are in the band, 1.25 is not.
    r, c = world.cell_of([1.125, 1.175, 1.225], [1.0, 1.0, 1.0])
    assert band[r[0], c[0]] and band[r[1], c[1]] and not band[r[2], c[2]]
    # The room's own walls count as obstacles too; the middle of the room is interior.
    r, c = world.cell_of([0.025, 0.5], [0.5, 0.5])
    assert band[r[0], c[0]] and not band[r[1], c[1]]
    with pytest.raises(ValueError, match="band_m"):
        obstacle_band(world, -0.1)


def test_passes_are_counted_per_cell_and_the_breakdown_adds_up() -> None:
    inner = np.zeros((40, 80), dtype=bool)
    world, _ = build_world(inner, 0.05, (0.0, 0.0))
    free = world.free_area_mask()
    laid = world.dirt.add(free, 1.0)
    body = SimBody(world, (0.5, 1.0, 0.0), seed=3, slip_noise=0.0, slip_bias_sigma=0.0)
    dev = VirtualCreate2(body, seed=3)
    dev.receive(C.start() + C.full() + C.motors(main_brush=True, vacuum=True))
    # Out to x = 3 and back to x = 2: the floor from 2.1 to 2.9 m is passed twice.
    dev.receive(C.drive_direct(300, 300))
    while body.x < 3.0:
        dev.step(0.015)
    dev.receive(C.drive_direct(-300, -300))
    while body.x > 2.0:
        dev.step(0.015)
    dev.receive(C.drive_direct(0, 0))
    dev.step(0.015)
    p = world.dirt.passes
    r, c = world.cell_of([1.5, 2.5, 1.5], [1.0, 1.0, 1.6])
    assert list(p[r, c]) == [1, 2, 0]
    w = where_left(world, free, obstacle_band(world), laid)
    assert w.never + w.once + w.more == pytest.approx(w.left)
    assert w.band + w.interior == pytest.approx(w.left)
    assert w.left == pytest.approx(world.dirt.remaining)
    assert w.floor_once_frac > 0 and w.floor_never_frac > 0.5
    fr = w.fractions()
    assert fr["left_frac"] == pytest.approx(w.left / laid)
    # Passed twice leaves less per cell than passed once, which leaves less than never.
    once_cells, more_cells = free & (p == 1), free & (p >= 2)
    never_cells = free & (p == 0)
    per = [float(world.dirt.amount[m].mean()) for m in (never_cells, once_cells, more_cells)]
    assert per[0] > per[1] > per[2]
    world.dirt.restart_passes()
    assert not world.dirt.passes.any()
