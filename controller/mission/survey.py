"""Runs the survey phase, which takes a map (stored, or mapped by the first robot), then the
dirt passes.

Every robot tracks its pose on the map from its dock.  The fleet splits the floor (the
planner on a flat dirt map) and each robot drives its share ``survey_passes`` times, back and
forth, with the vacuum on: every visit of a cell is a dirt reading in the store.
"""

from __future__ import annotations

import asyncio

import numpy as np

from controller.fleet.fleet_map import load_stored_map
from controller.fleet.unit import RobotUnit
from controller.mission.context import DriveOutcome, MissionContext, Phase, cell_mask
from controller.mission.explore import explore
from controller.mission.night import wait_for_dirt
from controller.mission.plan import plan_cells
from controller.mission.surveygrid import survey_grid
from controller.motion.cells import steps_from
from controller.robot.state import Event
from planner.grid import Grid


async def survey(m: MissionContext) -> None:
    f = m.fleet
    m.enter(Phase.SURVEY)
    if f.grid.grid is None and not await load_stored_map(f):
        await explore(m)
    f.set_localizers(f.active_units())
    await dirt_survey(m)


async def dirt_survey(m: MissionContext) -> None:
    """Each robot drives its share of the floor ``survey_passes`` times, back and forth."""
    m.enter(Phase.SURVEY_DIRT)
    units = await m.available_units()
    if not units:
        return
    async with survey_grid(m) as grid:
        await _drive_survey(m, grid, units)


async def _drive_survey(m: MissionContext, grid: Grid, units: list[RobotUnit]) -> None:
    f = m.fleet
    flat = np.zeros((grid.rows, grid.cols))
    # Shares of equal work whatever the fleet's planner: the paper's partition balances
    # dirt, and before a survey there is none to balance (on zero dirt it gave the whole
    # floor to one robot and tripled the survey's time).
    m.survey_plan = await plan_cells(
        m,
        grid,
        flat,
        grid.free & ~cell_mask(grid, f.grid.nogo),
        units,
        tag="survey",
        method="default",
    )
    paths = {r.name: list(r.path) for r in m.survey_plan.robots}
    going = {u.name for u in units}

    async def one_pass(unit: RobotUnit, k: int) -> None:
        path = paths.get(unit.name, [])
        if not path:
            return
        # Back and forth: pass k+1 starts where pass k ended.
        cells = path if k % 2 == 0 else path[::-1]
        if await m.drive(unit, steps_from(cells), Event.SURVEY) is not DriveOutcome.DONE:
            going.discard(unit.name)

    for k in range(f.options.survey_passes):
        if k > 0 and f.options.survey_interval_s > 0:
            # Each pass reads what fell since the last: a dirt cycle between them.
            await wait_for_dirt(m, f.options.survey_interval_s, dock=False)
        await asyncio.gather(*(one_pass(u, k) for u in units if u.name in going))
    await f.store.flush()
