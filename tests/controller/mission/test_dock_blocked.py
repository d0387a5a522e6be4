"""Seek Dock homing on a neighbour's dock stops after a few bumps instead of ramming the robot
charging there (controller.mission.dock._seek)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions
from controller.mission.dock import _SEEK_BUMPS, _SEEK_STALL_S, _seek
from controller.mission.mission import Mission
from controller.motion.cells import steps_from
from controller.robot.state import Event, State
from tests.support.harness import map_from_world, run_fleet, write_small_world


def test_seek_dock_into_a_charging_neighbour_gives_up_after_a_few_bumps(tmp_path: Path) -> None:
    (tmp_path / "world").mkdir()
    world = write_small_world(tmp_path / "world")

    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        assert not await f.wait_connected()
        set_map(f, *map_from_world(world))
        f.set_localizers(f.active_units())
        m = Mission(f, ("dock",))
        grid = f.grid.require()
        r1, r2 = f.units["r1"], f.units["r2"]
        assert r2.state is State.CHARGING  # r2 stays on its dock (x = 2.2) throughout
        # r1 drives out in front of r2's dock, into r2's beams.
        x2, y2, _ = r2.spec.dock
        path = grid.shortest_path(m.current_cell(r1), f.grid.nearest_free(x2, y2 + 0.6))
        assert await m.drive(r1, steps_from(path), Event.SURVEY) == "done"
        before = r1.agent.bump_count
        r1.agent.command(Event.DOCK)
        t0 = clock.now()
        await _seek(m, r1, 60.0)
        return {
            "took": clock.now() - t0,
            "bumps": r1.agent.bump_count - before,
            "r1": r1.state,
            "r2": r2.state,
        }

    seen = run_fleet(world, tmp_path / "state", scenario, options=FleetOptions(seed=1))
    # It did push into r2 (the beams it followed were r2's dock's) ...
    assert seen["bumps"] >= _SEEK_BUMPS, seen
    # ... and let go after a few bumps, well before the stall rule would have.
    assert seen["bumps"] <= _SEEK_BUMPS + 2, seen
    assert seen["took"] < _SEEK_STALL_S, seen
    assert seen["r1"] is not State.CHARGING and seen["r2"] is State.CHARGING, seen
