"""A cell the robots bump at round after round (an obstacle the map does not show) leaves the
mission's target and is reported, so the mission ends instead of sweeping it for ever."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from controller.app.commands import start_mission
from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions
from tests.support.harness import map_from_world, run_fleet, write_small_world


def test_a_cell_with_an_unmapped_obstacle_is_reported_obstructed(tmp_path: Path) -> None:
    world = write_small_world(tmp_path)
    spec = json.loads(world.read_text())
    # A crate in the world that the map does not show, on the floor of one cell.
    crate = (3.55, 2.35, 3.85, 2.65)
    spec["obstacles"] = [list(crate)]
    world.write_text(json.dumps(spec))

    async def scenario(h: Harness) -> dict[str, Any]:
        f = h.fleet
        set_map(f, *map_from_world(world))
        start_mission(f)
        summary = await f.wait_mission()
        g = f.grid.require()
        summary["centres"] = [g.center_of(r, c) for r, c in summary["obstructed_cells"]]
        return summary

    summary = run_fleet(
        world,
        tmp_path / "state",
        scenario,
        options=FleetOptions(survey_passes=1, seed=2, localization_workers=1),
    )
    assert summary["status"] == "done"
    obstructed = summary["obstructed_cells"]
    assert obstructed, summary
    # What is left out is next to the crate (a body's reach from it), and nothing else is.
    cx, cy = (crate[0] + crate[2]) / 2, (crate[1] + crate[3]) / 2
    for x, y in summary["centres"]:
        assert abs(x - cx) <= 0.6 and abs(y - cy) <= 0.6, summary
    assert len(obstructed) <= 4
    assert summary["coverage"] == 1.0
