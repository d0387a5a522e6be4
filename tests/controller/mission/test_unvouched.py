"""A cell is counted cleaned only from a pose the localizer vouches for: passed while the pose is
only assumed, it is neither counted nor stored, and the mission cleans it again."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from controller.app.commands import start_mission
from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions
from controller.robot.state import State
from tests.support.harness import map_from_world, run_fleet, write_small_world


def test_cells_passed_on_an_assumed_pose_are_not_counted(tmp_path: Path) -> None:
    world = write_small_world(tmp_path)

    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        set_map(f, *map_from_world(world))
        assert await f.wait_localized() == []
        r1 = f.units["r1"]
        r1.agent.pose_vouched = lambda: False  # r1's localizer never vouches for its pose
        m = start_mission(f, ("plan", "clean"))
        while r1.state is not State.CLEAN:
            await clock.sleep(0.1)
        while m.status == "running" and r1.agent.cells_unvouched < 5:
            await clock.sleep(0.2)
        await f.store.flush()
        rows = await f.store.cleaning_history()
        others = {u.name: u.agent.cells_unvouched for u in f.units.values() if u is not r1}
        f.cancel_mission()
        return {
            "unvouched": r1.agent.cells_unvouched,
            "r1_done": len(r1.agent.cells_done),
            "r1_rows": sum(1 for r in rows.robots if r == "r1"),
            "others": others,
        }

    seen = run_fleet(world, tmp_path / "state", scenario, options=FleetOptions(seed=1))
    assert seen["unvouched"] >= 5, seen
    assert seen["r1_done"] == 0 and seen["r1_rows"] == 0, seen
    assert set(seen["others"].values()) == {0}, seen  # vouched robots count every cell
