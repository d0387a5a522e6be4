"""Runs a clean of the shipped office world in virtual time with one robot starting in a room
corner behind a door (where a mapping robot ends its exploration), and holds every robot to
its share: no robot idles while the others clean its part.

The world (controller/sim/worlds/office.json): 12 m x 9 m, three rooms along the north wall
behind 0.9 m doors, an open plan with six desk islands, four docks on the south wall, and a
bench along the north-east room's north wall with a pocket east of it, where r4 starts.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from controller.app.commands import start_mission
from controller.eval.fleet_on_sim import fleet_on_sim
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions
from controller.robot.state import State
from controller.runtime.clock import run_virtual
from controller.sim.inprocess import SimWorld
from controller.sim.worldfile import load_world, shipped_worlds
from planner.plan import plan

OFFICE = shipped_worlds() / "office.json"
# The north-east room's corner beside the bench, facing the room.
CORNER = (11.65, 8.75, -math.pi / 2)
# The targets: every robot's time within [0.5, 1.10] x the mean, the makespan within
# 1.10 x the plan's lower bound (turns are paid here, so the bound is not a true one: the
# plan's own estimate is held to it, the run to the plan).
SHARE = (0.5, 1.10)


def test_office_robot_starting_in_a_room_corner_pulls_its_weight(tmp_path: Path) -> None:
    async def main() -> dict[str, Any]:
        world, dirt = load_world(OFFICE)
        sim = SimWorld(world, 4, seed=3, dirt=dirt)
        # r4 stands where a mapping robot ended: in the corner, not on its dock.
        body = sim.bodies[3]
        body.x, body.y, body.theta = CORNER
        sim.robots[3].dock_pose = CORNER
        seen: dict[str, Any] = {}
        try:
            # The fleet's own cells, driven at 0.5 m/s (the Create 2's top speed) and one
            # sweep round to keep the test short; r4 has no dock in its corner, so nobody
            # heads home during the clean.
            options = FleetOptions(
                seed=3,
                localization_workers=1,
                clean_speed_m_s=0.5,
                sweep_rounds=1,
                home_when_done=False,
            )
            async with fleet_on_sim(sim, tmp_path / "state", options) as h:
                f, clock = h.fleet, h.clock
                occ = np.where(world.occupied, 100, 0).astype(np.int8)
                set_map(f, occ, world.resolution, (world.origin[0], world.origin[1], 0.0))
                m = start_mission(f, ("plan", "clean"))
                spans: dict[str, list[float]] = {}
                while m.ended_t is None:
                    for u in f.units.values():
                        if u.state is State.CLEAN:
                            span = spans.setdefault(u.name, [clock.now(), clock.now()])
                            span[1] = clock.now()
                    await clock.sleep(0.2)
                seen["summary"] = await f.wait_mission()
                seen["spans"] = spans
                seen["plan"] = m.plan
                # The same floor, dirt and starts planned with turns free: the bound is true.
                assert m.plan is not None and m.expected is not None
                seen["free_turns"] = plan(
                    m.plan.grid,
                    m.expected,
                    [r.start for r in m.plan.robots],
                    speed_m_s=m.plan.speed_m_s,
                    dwell_table=m.plan.dwell_table,
                    seed=3,
                )
        finally:
            sim.close()
        return seen

    seen = run_virtual(main)
    summary, fleet_plan = seen["summary"], seen["plan"]
    assert summary["status"] == "done", summary
    assert summary["coverage"] >= 0.98, summary["coverage"]
    r4 = next(r for r in fleet_plan.robots if r.name == "r4")
    x, y = fleet_plan.grid.center_of(*r4.start)
    assert math.hypot(x - CORNER[0], y - CORNER[1]) < 0.5  # planned from the corner
    times = np.array([r.time_s for r in fleet_plan.robots])
    assert times.min() >= SHARE[0] * times.mean() and times.max() <= SHARE[1] * times.mean()
    free = seen["free_turns"]
    assert free.makespan_s <= 1.10 * free.lower_bound_s, (free.makespan_s, free.lower_bound_s)
    # ... and so did the clean as driven: each robot's time cleaning
    driven = {n: b - a for n, (a, b) in seen["spans"].items()}
    assert set(driven) == {"r1", "r2", "r3", "r4"}, driven
    mean = float(np.mean(list(driven.values())))
    assert min(driven.values()) >= SHARE[0] * mean, driven
    assert max(driven.values()) <= 1.25 * mean, driven  # driven, with turns and sweeps
