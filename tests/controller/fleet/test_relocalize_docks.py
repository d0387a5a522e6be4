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
from controller.fleet.unit import POSE_KEY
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


def test_a_robot_that_drove_on_after_a_crash_is_found_near_its_stored_pose(
    tmp_path: Path,
) -> None:
    """Stopped in front of its dock, off the contacts, 0.6 m and 25 degrees from its stored
    pose: a place 7 m away explains the scan better than the truth does (measured in the
    chaos soak: r1 put at (6.53, 7.35)), and the search within reach of the stored pose
    finds the right one."""
    occ, res, origin = load_ros_map(DEFAULT_WORLD.parent / "factory.yaml")
    truth = (3.5, 0.75, -1.6)
    stored = (3.2, 1.25, -1.15)

    async def scenario(h: Harness) -> dict[str, Any]:
        f = h.fleet
        body = h.sim.bodies[0]
        body.x, body.y, body.theta = truth
        f.store.set_meta(
            POSE_KEY.format(name="r1"), dict(zip(("x", "y", "theta"), stored, strict=True))
        )
        await f.store.flush()
        assert await f.wait_connected() == []
        set_map(f, occ[::-1].copy(), res, origin)
        assert await f.wait_localized() == []
        r1 = f.units["r1"]
        p = r1.pose()
        assert p is not None
        turn = (p.theta - truth[2] + math.pi) % (2 * math.pi) - math.pi
        return {"error": math.hypot(p.x - truth[0], p.y - truth[1]), "turn": turn,
                "record": r1.relocalization}  # fmt: skip

    seen = run_fleet(
        DEFAULT_WORLD, tmp_path / "state", scenario, robots=2, seed=7,
        options=FleetOptions(seed=7, localization_workers=1),
    )  # fmt: skip
    assert seen["error"] < 0.05 and abs(seen["turn"]) < math.radians(3), seen


def test_robots_on_each_others_docks_are_found_where_they_were_last_seen(
    tmp_path: Path,
) -> None:
    """r1 and r2 swapped docks (Seek Dock takes a robot to the dock it sees): docks side by side
    look alike, and the dock nearest each robot's stored pose is tried first."""
    occ, res, origin = load_ros_map(DEFAULT_WORLD.parent / "factory.yaml")

    async def scenario(h: Harness) -> dict[str, float]:
        f = h.fleet
        b1, b2 = h.sim.bodies[0], h.sim.bodies[1]
        (b1.x, b1.y, b1.theta), (b2.x, b2.y, b2.theta) = (
            (b2.x, b2.y, b2.theta),
            (b1.x, b1.y, b1.theta),
        )
        for name, b in (("r1", b1), ("r2", b2)):
            f.store.set_meta(
                POSE_KEY.format(name=name), {"x": b.x, "y": b.y + 0.02, "theta": b.theta}
            )
        await f.store.flush()
        assert await f.wait_connected() == []
        set_map(f, occ[::-1].copy(), res, origin)
        assert await f.wait_localized() == []
        out = {}
        for name, b in (("r1", b1), ("r2", b2)):
            p = f.units[name].pose()
            assert p is not None
            out[name] = math.hypot(p.x - b.x, p.y - b.y)
        return out

    errors = run_fleet(
        DEFAULT_WORLD, tmp_path / "state", scenario, robots=2, seed=7,
        options=FleetOptions(seed=7, localization_workers=1),
    )  # fmt: skip
    assert max(errors.values()) < 0.05, errors
