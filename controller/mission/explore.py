"""Runs the mapping survey, in which the first robot with a laser maps the world, exploring
frontiers."""

from __future__ import annotations

import asyncio

from controller.fleet.events import FleetEvent
from controller.fleet.fleet_map import adopt_map, map_cells, save_map
from controller.mapping.explore import SurveyMapper, next_frontier
from controller.mission.context import POLL_S, DriveOutcome, MissionContext, Phase, log
from controller.motion.cells import Cell, steps_from
from controller.robot.state import Event


async def explore(m: MissionContext) -> None:
    """The first robot with a laser maps the world, exploring frontiers."""
    f = m.fleet
    opts = f.options
    m.enter(Phase.EXPLORE)
    units = [u for u in f.active_units() if u.spec.laser is not None]
    if not units:
        raise RuntimeError("no map stored and no robot with a laser to map the world")
    unit = units[0]
    mapper = SurveyMapper(unit.spec.dock)
    m.mapper = mapper
    od = unit.odom()
    from oi.odometry import Pose2D

    unit.tracker.reset(Pose2D(*unit.spec.dock), od or Pose2D())
    unit.tracker.matcher = mapper
    # A first scan from the dock anchors SLAM before the wheels turn.
    end = f.clock.now() + 5.0
    while mapper.scans == 0 and f.clock.now() < end:
        await f.clock.sleep(POLL_S)
    tried: set[Cell] = set()
    deadline = f.clock.now() + opts.explore_max_s
    while f.clock.now() < deadline and unit.failed is None:
        occ = await asyncio.to_thread(mapper.exploration_map)
        p = unit.pose() or Pose2D(*unit.spec.dock)
        fr = await asyncio.to_thread(
            next_frontier,
            occ,
            mapper.resolution,
            mapper.explore.origin,
            (p.x, p.y),
            cell_size=opts.cell_size_m,
            robot_radius=opts.robot_radius_m,
            keepout=opts.keepout,
            tried=tried,
        )
        if fr is None:
            break
        tried.add(fr.target)
        m.stats.explore_targets += 1
        f.grid.grid = fr.grid  # same geometry every time: the exploration grid is fixed
        outcome = await m.drive(unit, steps_from(fr.path), Event.SURVEY)
        if outcome in (DriveOutcome.FAILED, DriveOutcome.DOCKED):
            break
        # Everything the robot saw on the way counts as tried too: no revisiting a
        # frontier that the last leg already resolved.
        tried.update(fr.path)
    occ_final, res, origin = await asyncio.to_thread(mapper.final_map)
    m.stats.mapping = {
        "robot": unit.name,
        "explore_targets": m.stats.explore_targets,
        "slam": dict(mapper.slam.stats.__dict__),
        "tracker": unit.tracker.stats.as_dict(),
    }
    log.info("map_built", **m.stats.mapping)
    cells = await asyncio.to_thread(map_cells, f, occ_final, res, origin)
    adopt_map(f, occ_final, res, origin, *cells)
    await save_map(f, None)
    f.publish(
        {"event": FleetEvent.MAP, "rows": f.grid.require().rows, "cols": f.grid.require().cols}
    )
