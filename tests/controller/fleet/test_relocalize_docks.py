"""Robots on their docks at start-up, on the factory map as a config gives it, are found on
their docks: the global search, which a far place fits better there, is not asked."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions
from controller.fleet.relocalize import Found
from controller.mapping.mapfiles import load_ros_map
from controller.sim.worldfile import DEFAULT_WORLD
from tests.support.harness import run_fleet


def test_robots_on_their_docks_are_found_there_on_the_factory_map(tmp_path: Path) -> None:
    occ, res, origin = load_ros_map(DEFAULT_WORLD.parent / "factory.yaml")

    async def scenario(h: Harness) -> dict[str, Any]:
        f = h.fleet
        assert await f.wait_connected() == []
        set_map(f, occ[::-1].copy(), res, origin)
        assert await f.wait_localized() == []
        out = {}
        for u, body in zip(f.units.values(), h.sim.bodies, strict=True):
            p = u.pose()
            assert p is not None and u.relocalization is not None
            out[u.name] = (u.relocalization["found"], math.hypot(p.x - body.x, p.y - body.y))
        return out

    found = run_fleet(
        DEFAULT_WORLD, tmp_path / "state", scenario, robots=3, seed=7,
        options=FleetOptions(seed=7, localization_workers=1),
    )  # fmt: skip
    # Before: r1 was put 8 m away, at a place whose match (0.92) beat its dock's (0.84).
    for name, (how, err) in found.items():
        assert how == Found.DOCK.value, (name, how)
        assert err < 0.05, (name, err)
