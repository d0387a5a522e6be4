"""Every shipped world loads, has floor to clean, and puts its docks on that floor."""

from __future__ import annotations

import math

import pytest

from controller.sim.world import ROBOT_RADIUS_M
from controller.sim.worldfile import load_world, shipped_worlds

WORLDS = sorted(p.name for p in shipped_worlds().glob("*.json"))


def test_the_print_shop_is_shipped() -> None:
    assert "printshop.json" in WORLDS


@pytest.mark.parametrize("name", WORLDS)
def test_a_shipped_world_is_sound(name: str) -> None:
    world, _ = load_world(shipped_worlds() / name)
    free = ~world.occupied
    assert 0.3 < free.mean() < 0.95, name  # walls, machines and floor, not all of either
    res = world.resolution
    ox, oy = world.origin[0], world.origin[1]
    for d in world.docks:
        # A docked robot's body lies on free floor (its centre at least a radius off walls).
        c, r = int((d.x - ox) / res), int((d.y - oy) / res)
        k = math.ceil(0.5 * ROBOT_RADIUS_M / res)
        assert free[r - k : r + k + 1, c - k : c + k + 1].all(), (name, d.name)
