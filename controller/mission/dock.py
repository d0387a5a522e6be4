"""Runs the dock phase, in which each robot drives to the cell in front of its dock, then
Seek Dock; on the dock it goes Passive and charges.  A robot done with its tour may dock early."""

from __future__ import annotations

import asyncio
import contextlib
import math

import numpy as np

from controller.fleet.unit import RobotUnit
from controller.mission.context import (
    POLL_S,
    DriveOutcome,
    MissionContext,
    Phase,
    cell_mask,
    log,
    state_now,
)
from controller.motion.cells import Cell, steps_from
from controller.robot.state import Event, State
from planner.grid import Grid

_DOCK_APPROACH_M = 0.7
_SEEK_FROM_STAGING_S = 60.0  # the beams bring a staged robot home in ~10 s
_SEEK_STALL_S = 15.0  # Seek Dock standing this long off the contacts is caught on the tower
# Seek Dock bumping this many times farther than _SEEK_OWN_DOCK_M from the robot's own dock
# is pushing into something that is not its dock (a robot charging on the next one).
_SEEK_BUMPS = 3
_SEEK_OWN_DOCK_M = 0.45
_DOCK_RETRY_STEP_M = 0.3


def _others_need(m: MissionContext, unit: RobotUnit, zone: set[Cell]) -> bool:
    """Another robot still cleaning has a cell of ``zone`` ahead of it."""
    for u in m.fleet.active_units():
        if u.name == unit.name or u.agent.state is not State.CLEAN:
            continue
        if any(step.cell in zone for step in u.agent.remaining):
            return True
    return False


async def home_on_low_battery(m: MissionContext, unit: RobotUnit) -> bool:
    """A low battery sent the robot home mid-floor (Seek Dock from where it finished its
    cell): take it home by the map instead, as the dock phase does.  Seek Dock finds a dock
    only by its beams, and from behind a machine it may see none: measured on the small hall,
    a robot sent home beside the box sat there 280 s, holding the cell it stood in, until the
    dock timeout.  Its ``recharging`` flag stays: it takes no task until charged."""
    a = unit.agent
    if a.state is not State.DOCKING or a.on_dock:
        return a.state is State.CHARGING
    a.command(Event.STOP)
    clock = m.fleet.clock
    end = clock.now() + 5.0
    while state_now(a) is State.DOCKING and clock.now() < end:
        await clock.sleep(POLL_S)
    if state_now(a) is not State.IDLE:
        return state_now(a) is State.CHARGING
    log.info("low_battery_home_by_map", robot=unit.name)
    return await dock_one(m, unit)


async def home_early(m: MissionContext, unit: RobotUnit) -> bool:
    """A robot whose tour is done docks while the others still clean, instead of waiting
    in an aisle for the last one: it charges sooner, and the fleet's docking overlaps the
    cleaning instead of following it.  It waits first while a robot still cleaning has a
    cell of its dock's way in ahead (a robot on its dock fills the cells in front of it);
    a later sweep round undocks it again if it is needed.

    Measured (experiment, factory, runs 0-4 on the same surveys): the dock phase after
    the last tour had taken 69 s of run 0's 390 s (arm c).  Docking when done, arm (c)
    took 384/438/406/418/404 s instead of 390/437/436/436/404 and 310-374 mAh instead of
    315-378; arm (b), whose regions are less even, 569/516/543/630 s against
    618/572/543/629."""
    zone = dock_zone(m, unit)
    clock = m.fleet.clock

    def stay() -> bool:
        # Stopped, faulted or taken over meanwhile: not ours to dock.  Cells skipped this
        # round mean a sweep round after it, and an idle robot starts it at once.
        return (
            unit.agent.state is not State.IDLE
            or unit.failed is not None
            or any(
                len(u.agent.cells_skipped) > m.skip_base.get(u.name, 0)
                for u in m.fleet.active_units()
            )
        )

    while _others_need(m, unit, zone):
        if stay():
            return False
        await clock.sleep(POLL_S)
    if stay():
        return False
    log.info("home_early", robot=unit.name)
    return await dock_one(m, unit)


async def dock(m: MissionContext) -> None:
    f = m.fleet
    m.enter(Phase.DOCK)
    units = f.active_units()
    # Each robot's way in is its own: the others plan round it and may not step on it.
    for u in units:
        for cell in dock_zone(m, u):
            f.reservations.try_reserve(u.name, cell)
    await asyncio.gather(*(dock_one(m, u) for u in units))


def approach_cell(m: MissionContext, unit: RobotUnit, distance_m: float = _DOCK_APPROACH_M) -> Cell:
    x, y, _ = staging_pose(unit, distance_m)
    return m.fleet.grid.nearest_free(x, y)


def staging_pose(
    unit: RobotUnit, distance_m: float = _DOCK_APPROACH_M
) -> tuple[float, float, float]:
    """Where Seek Dock starts: ``distance_m`` straight out from the dock along its beams,
    facing it."""
    if not 0.0 < distance_m <= 3.0:
        raise ValueError(f"distance_m must be in (0, 3] m, got {distance_m!r}")
    x, y, th = unit.spec.dock
    # The docked robot faces the dock: its beams (and the way in) lie behind it.
    return x - distance_m * math.cos(th), y - distance_m * math.sin(th), th


def dock_zone(m: MissionContext, unit: RobotUnit) -> set[Cell]:
    """The free cells between a robot's staging pose and its dock, staging cell included:
    a docked or docking robot's body is there, so nobody else plans through them."""
    g = m.fleet.grid
    grid = g.grid
    if grid is None:
        return set()
    x, y, th = unit.spec.dock
    zone: set[Cell] = set()
    for s in np.linspace(0.0, _DOCK_APPROACH_M, 8):
        with contextlib.suppress(ValueError):
            cell = g.cell_of(x - s * math.cos(th), y - s * math.sin(th))
            if grid.free[cell]:
                zone.add(cell)
    zone.add(approach_cell(m, unit))
    return zone


def _dock_path(
    m: MissionContext, unit: RobotUnit, distance_m: float, avoid: set[Cell] | None = None
) -> list[Cell]:
    """The grid path to the staging cell round the other robots' dock zones (through them
    only when there is no other way); [] when the goal cannot be reached at all."""
    grid = m.fleet.grid.require()
    here = m.current_cell(unit)
    goal = approach_cell(m, unit, distance_m)
    others: set[Cell] = set(avoid or ())
    for u in m.fleet.units.values():
        if u.name == unit.name:
            continue
        zone = dock_zone(m, u)
        if u.state is State.CHARGING:
            # On its dock a robot's body fills only the cells next to the dock.
            dx, dy, _ = u.spec.dock
            reach = 2.0 * m.fleet.options.robot_radius_m + 0.1
            zone = {c for c in zone if math.dist(grid.center_of(*c), (dx, dy)) <= reach}
        others |= zone
    others -= {here, goal}
    for g in (Grid(grid.free & ~cell_mask(grid, others), grid.cell_size, grid.origin), grid):
        with contextlib.suppress(ValueError):
            return g.shortest_path(here, goal)
    return []


def _near_staging(m: MissionContext, unit: RobotUnit, distance_m: float) -> bool:
    p = unit.pose()
    if p is None:
        return False
    x, y, _ = staging_pose(unit, distance_m)
    return math.hypot(p.x - x, p.y - y) <= m.fleet.grid.require().cell_size


async def _seek(m: MissionContext, unit: RobotUnit, limit_s: float) -> None:
    """Wait while Seek Dock drives, at most ``limit_s``, until the robot has stood still
    for ``_SEEK_STALL_S`` (pressed against the tower off the contacts), or until it has
    bumped ``_SEEK_BUMPS`` times away from its own dock.

    Seek Dock follows whichever dock's beams it sees.  Measured (experiment run 0, arm c):
    a robot that ended its tour between two docks homed on its neighbour's, rammed the
    robot charging there 22 times in 20 s and only stopped when the stall rule fired."""
    clock = m.fleet.clock
    a = unit.agent
    end = clock.now() + limit_s
    mark = unit.pose()
    mark_t = clock.now()
    dx, dy, _ = unit.spec.dock
    bumps, seen = 0, a.bump_count
    while clock.now() < end and a.state is State.DOCKING:
        await clock.sleep(POLL_S)
        p = unit.pose()
        if p is not None and math.hypot(p.x - dx, p.y - dy) > _SEEK_OWN_DOCK_M:
            bumps += a.bump_count - seen  # the tower's own bumps happen at the dock
        seen = a.bump_count
        if bumps >= _SEEK_BUMPS:
            log.info("dock_blocked", robot=unit.name, bumps=bumps)
            return
        if p is None or mark is None or math.hypot(p.x - mark.x, p.y - mark.y) > 0.05:
            mark, mark_t = p, clock.now()
        elif clock.now() - mark_t >= _SEEK_STALL_S:
            log.info("dock_stalled", robot=unit.name)
            return


async def dock_one(m: MissionContext, unit: RobotUnit, tries: int = 3) -> bool:
    """Drive to the staging pose in front of the dock, then Seek Dock; back off and try
    again (at most ``tries`` times) when the beams do not bring the robot home."""
    f = m.fleet
    a = unit.agent
    avoid: set[Cell] = set()
    try:
        for attempt in range(tries):
            if a.state is State.CHARGING:
                return True
            if a.state not in (State.IDLE, State.SURVEY, State.CLEAN, State.DOCKING):
                return False
            staged = False
            # Each retry starts farther out: a longer run down the beams gives Seek Dock
            # room to settle onto the dock's axis when the pose (and so the staging) is off.
            distance = _DOCK_APPROACH_M + _DOCK_RETRY_STEP_M * attempt
            if a.state is not State.DOCKING and f.grid.grid is not None:
                path = _dock_path(m, unit, distance, avoid)
                if len(path) > 1:
                    outcome = await m.drive(unit, steps_from(path), Event.SURVEY)
                    if outcome in (DriveOutcome.FAILED, DriveOutcome.UNAVAILABLE):
                        return False
                    if outcome is DriveOutcome.DOCKED and state_now(a) is State.CHARGING:
                        return True
                staged = _near_staging(m, unit, distance)
                here = m.current_cell(unit)
                if not staged and here in path[:-1]:
                    # The next leg is where it got caught (a tight squeeze past an
                    # obstacle, a body): the next plan goes round it.
                    avoid.add(path[path.index(here) + 1])
                if not staged and attempt < tries - 1:
                    # Caught on the way (a body, a reservation): plan again from here.
                    log.info("dock_replan", robot=unit.name, attempt=attempt)
                    continue
                # Stuck on the last try: Seek Dock from here, it follows the beams.
            if a.state is not State.DOCKING:
                a.command(Event.DOCK)
            # Starting Seek Dock dropped the robot's reservations: hold its way in again.
            for cell in dock_zone(m, unit):
                f.reservations.try_reserve(unit.name, cell)
            # From the staging pose the beams bring the robot in within seconds; from
            # anywhere else Seek Dock may have to search for them.
            limit = f.options.dock_timeout_s
            if staged:
                limit = min(limit, _SEEK_FROM_STAGING_S)
            await _seek(m, unit, limit)
            if state_now(a) is State.CHARGING:
                return True
            log.warning("dock_retry", robot=unit.name, attempt=attempt, state=a.state.value)
            if a.state is State.DOCKING:
                a.command(Event.STOP)  # Seek Dock gave up or wandered off: try again
        return a.state is State.CHARGING
    finally:
        # On the dock (or given up): its way in is clear again.
        for cell in dock_zone(m, unit):
            f.reservations.release(unit.name, cell)
