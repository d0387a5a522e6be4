"""In the dock phase, in virtual time on the in-process SimWorld, robots out on the floor and sent
home across each other's way all reach their docks (CHARGING) within a bound."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions
from controller.mapping.mapfiles import load_ros_map
from controller.mission.dock import dock_one
from controller.mission.mission import Mission
from controller.motion.cells import steps_from
from controller.robot.state import Event, State
from controller.sim.worldfile import DEFAULT_WORLD, keepout_of
from tests.support.harness import run_fleet, write_small_world

_BOUND_S = 120.0  # per robot, from the dock command to the contacts
_FACTORY = DEFAULT_WORLD


def _dock_from(world_json: Path, state_dir: Path, out: dict[str, tuple[float, float]]) -> Any:
    """Drive each robot to its ``out`` point, then run the dock phase's per-robot docking."""
    spec = json.loads(world_json.read_text())
    occ, res, origin = load_ros_map(world_json.parent / spec["map"])
    keepout = keepout_of(world_json)  # the world's drop-offs, as `cleanfleet sim` marks them

    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        set_map(f, np.ascontiguousarray(occ[::-1]), res, (origin[0], origin[1], origin[2]))
        # As a mission does before it drives anywhere: laser localization, not odometry alone.
        f.set_localizers(f.active_units())
        m = Mission(f, ("dock",))
        grid = f.grid.require()

        async def go_out(name: str) -> None:
            u = f.units[name]
            path = grid.shortest_path(m.current_cell(u), f.grid.nearest_free(*out[name]))
            await m.drive(u, steps_from(path), Event.SURVEY)

        await asyncio.gather(*(go_out(n) for n in f.units))
        away = {
            n: math.dist((b.x, b.y), f.units[n].spec.dock[:2])
            for n, b in zip(f.units, h.sim.bodies, strict=True)
        }
        t0 = clock.now()
        took: dict[str, float] = {}

        async def home(name: str) -> bool:
            ok = await dock_one(m, f.units[name])
            took[name] = clock.now() - t0
            return ok

        docked = await asyncio.gather(*(home(n) for n in f.units))
        return {
            "away": away,
            "docked": docked,
            "took": took,
            "states": {n: u.state for n, u in f.units.items()},
            "held": {n: sorted(f.reservations.held_by(n)) for n in f.units},
            "on_base": [bool(b.sense().on_home_base) for b in h.sim.bodies],
        }

    return run_fleet(
        world_json,
        state_dir,
        scenario,
        options=FleetOptions(survey_passes=1, seed=1, localization_workers=1, keepout=keepout),
    )


def _check(seen: dict[str, Any]) -> None:
    assert all(d > 1.0 for d in seen["away"].values()), seen["away"]  # really sent out
    assert seen["docked"] == [True] * 3, seen
    assert all(s is State.CHARGING for s in seen["states"].values()), seen["states"]
    assert all(seen["on_base"]), seen  # the world agrees: every robot is on its contacts
    assert max(seen["took"].values()) <= _BOUND_S, seen["took"]
    # Docked robots hold no cell: their ways in are free for the next mission.
    assert all(not held for held in seen["held"].values()), seen["held"]


def test_robots_sent_home_across_each_others_way_all_dock(tmp_path: Path) -> None:
    # Each robot starts on the far side from its dock, so the ways home cross.
    world = write_small_world(tmp_path)
    out = {"r1": (3.8, 2.6), "r2": (0.6, 2.8), "r3": (2.2, 1.2)}
    _check(_dock_from(world, tmp_path / "state", out))


def test_robots_dock_from_the_far_end_of_the_factory(tmp_path: Path) -> None:
    if not _FACTORY.is_file():
        pytest.skip(f"no factory world at {_FACTORY}")
    out = {"r1": (8.5, 7.0), "r2": (1.5, 7.0), "r3": (5.0, 7.2)}
    _check(_dock_from(_FACTORY, tmp_path / "state", out))
