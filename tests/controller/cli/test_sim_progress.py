"""`cleanfleet sim`'s terminal view shows each phase's own progress and ETA: the frontiers of
the mapping run within its time box, the dirt survey's cells of its passes, the clean's cells
with the plan's ETA, the robots home in the dock phase (never `0/0 cells`)."""

from __future__ import annotations

import asyncio
import io
from pathlib import Path

import numpy as np

from controller.cli.sim import Progress
from controller.fleet.fleet import Fleet
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions, RobotSpec
from controller.mission.context import MissionContext, Phase
from controller.runtime.clock import LoopClock
from controller.runtime.store import Store
from planner.plan import plan_remaining
from tests.support.harness import map_from_world, write_small_world


def test_each_phase_shows_its_own_progress(tmp_path: Path) -> None:
    occ, res, origin = map_from_world(write_small_world(tmp_path))

    async def main() -> None:
        specs = [
            RobotSpec(f"r{i}", "socket://127.0.0.1:9", None, (1.0, 0.5 * i, 0.0)) for i in (1, 2)
        ]
        opts = FleetOptions(survey_passes=2, explore_max_s=300.0)
        fleet = Fleet(specs, Store(tmp_path / "state"), clock=LoopClock(), options=opts)
        grid = set_map(fleet, occ, res, origin)
        view = Progress(fleet, io.StringIO())
        assert "phase starting" in view.lines()[0]
        m = MissionContext(fleet, ("survey", "plan", "clean", "dock"))
        fleet.mission = m

        m.enter(Phase.EXPLORE)
        m.stats.explore_targets = 4
        head = view.lines()[0]
        assert "4 frontiers" in head and "at most 5 min 0 s left" in head, head

        free = [tuple(int(v) for v in rc) for rc in np.argwhere(grid.free)]
        m.survey_plan = plan_remaining(
            grid,
            np.zeros((grid.rows, grid.cols)),
            grid.free,
            [free[0], free[-1]],
            names=["r1", "r2"],
        )
        total = 2 * sum(len(r.path) for r in m.survey_plan.robots)
        fleet.units["r1"].agent.cells_done.extend(free[:3])  # before the survey: not counted
        m.enter(Phase.SURVEY_DIRT)
        assert f"0/{total} cells" in view.lines()[0]
        fleet.units["r1"].agent.cells_done.extend(free[:5])
        fleet.units["r2"].agent.cells_done.extend(free[:2])
        head = view.lines()[0]
        assert f"7/{total} cells" in head and "to go" in head, head
        assert "#" in head or total > 7 * 30  # the bar moved (30 marks)

        m.target = set(free[:4])
        m.done = set(free[:1])
        m.enter(Phase.CLEAN)
        m.round_end = fleet.clock.now() + 90.0
        head = view.lines()[0]
        assert "1/4 cells" in head and "~1 min 30 s to go" in head, head

        m.enter(Phase.DOCK)
        assert "0/2 robots home" in view.lines()[0]
        assert all("0/0 cells" not in line for line in view.lines())
        await fleet.store.aclose()

    asyncio.run(main())
