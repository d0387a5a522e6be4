"""Runs the clean phase, in which every robot drives its tour with dwell, in rounds.

When a robot fails (fault, e-stop, crash, a link that stays dead), the others stop and what is
left is re-planned among the survivors with ``planner.plan_remaining``; cells skipped because
the way was blocked are swept up in further rounds, so the mission covers every reachable cell.
"""

from __future__ import annotations

import asyncio

from controller.fleet.events import FleetEvent
from controller.fleet.unit import RobotUnit
from controller.mission.context import DriveOutcome, MissionContext, Phase, cell_mask, log
from controller.mission.dirtdetect import CleanLoop
from controller.mission.dock import home_early, home_on_low_battery
from controller.mission.plan import expected_dirt, make_plan, plan_cells
from controller.motion.cells import plain_passes, steps_from
from controller.robot.state import Event
from planner.grid import Grid
from planner.plan import Plan, RobotPlan

# Clean rounds in which robots bumped at a cell (its centre included) before the mission
# stops sending them there (Mission.obstructed).
OBSTRUCTED_AFTER_ROUNDS = 2


async def clean(m: MissionContext) -> None:
    f = m.fleet
    if m.plan is None:
        await make_plan(m)
    assert m.plan is not None and m.expected is not None
    m.enter(Phase.CLEAN)
    grid = f.grid.require()
    current: Plan = m.plan
    rounds = 0
    max_rounds = 1 + f.options.sweep_rounds + len(f.units)
    dd = f.options.dirt_detect
    loop = CleanLoop(dd, m.expected, grid.cell_size) if dd.enabled else None
    if loop is not None:
        max_rounds += dd.max_passes - 1
    again: dict[tuple[int, int], float] = {}
    while True:
        m.replan_event.clear()
        by_name = {r.name: r for r in current.robots}
        units = [u for u in f.active_units() if u.name in by_name]
        m.round_base = {u.name: len(u.agent.cells_done) for u in units}
        m.round_end = f.clock.now() + current.makespan_s
        # Also read by home_early: skips this round keep an idle robot out for the sweep.
        m.skip_base = {u.name: len(u.agent.cells_skipped) for u in units}

        async def one(unit: RobotUnit, r: RobotPlan) -> str:
            strips = m.strips
            plain = None
            if strips is not None and strips.shape == (grid.rows, grid.cols):
                plain = plain_passes(r.path, {c for c in r.path if strips[c]})
            outcome = await m.drive(unit, steps_from(r.path, r.dwell_s, plain), Event.CLEAN)
            if outcome is DriveOutcome.DONE and f.options.home_when_done:
                await home_early(m, unit)
            elif outcome is DriveOutcome.DOCKED:
                await home_on_low_battery(m, unit)
            return outcome

        outcomes = await asyncio.gather(*(one(u, by_name[u.name]) for u in units))
        for u in units:
            m.done.update(u.agent.cells_done[m.round_base[u.name] :])
        if loop is not None:
            # Closed-loop Dirt Detect: cells whose counts say dirt remains go round again.
            again = loop.after_round(units, m.round_base)
            m.done -= again.keys()
        m.round_base = {}
        rounds += 1
        # A dead robot's body blocks the cells it holds, and those too close to them for
        # another body (the reservations' spread): nobody can clean there.
        for dead in f.units.values():
            if dead.failed is not None:
                shadow = f.reservations.shadow(dead.name)
                m.blocked |= {c for c in shadow if grid.is_free(*c)} - m.done
        m.target -= m.blocked
        # Cells given up this round, with why (the agents log each): a cell that stays
        # left round after round shows here with the robot that keeps skipping it.
        new_skips = {
            u.name: list(
                zip(
                    u.agent.cells_skipped[m.skip_base[u.name] :],
                    u.agent.skip_reasons[m.skip_base[u.name] :],
                    strict=True,
                )
            )
            for u in units
        }
        skipped = {n: [list(c) for c, _ in s] for n, s in new_skips.items() if s}
        bumped = {c for s in new_skips.values() for c, why in s if why == "bumps"} - m.done
        for cell in bumped:
            m.bump_rounds[cell] = m.bump_rounds.get(cell, 0) + 1
            if m.bump_rounds[cell] >= OBSTRUCTED_AFTER_ROUNDS:
                m.obstructed.add(cell)
        m.target -= m.obstructed
        left = m.target - m.done
        log.info(
            "clean_round",
            round=rounds,
            outcomes=[
                str(o) for o in outcomes
            ],  # plain strings: a console log shows a list by repr
            cells_left=len(left),
            obstructed=[list(c) for c in sorted(m.obstructed)],
            left=[list(c) for c in sorted(left)][:10],
            skipped=skipped,
        )
        if not left or rounds >= max_rounds:
            break
        # Not a robot recharging after a low battery (it sits the round out on its dock).
        survivors = await m.available_units()
        if not survivors:
            break
        if any(
            o in (DriveOutcome.FAILED, DriveOutcome.REPLAN, DriveOutcome.STUCK) for o in outcomes
        ):
            m.stats.replans += 1
        else:
            m.stats.sweep_rounds += 1
        # The dirt model learned from this round's passes too.
        m.expected = await expected_dirt(m, f.clock.wall())
        for (r, c), left_units in again.items():
            m.expected[r, c] = left_units  # the dwell for what the counts say is left
        usable = grid
        if m.blocked:
            usable = Grid(grid.free & ~cell_mask(grid, m.blocked), grid.cell_size, grid.origin)
        current = await plan_cells(
            m, usable, m.expected, cell_mask(usable, left), survivors, tag="replan"
        )
        # Cells the survivors cannot reach (walled in by a dead robot) are reported.
        for comp in current.unreachable:
            m.unreachable.update(comp)
        m.target -= m.unreachable
    f.publish({"event": FleetEvent.CLEAN_DONE, "coverage": m.summary()["coverage"]})
