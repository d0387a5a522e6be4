"""Holds a mission's state and what every phase does with it (enter a phase, give up on a
robot, drive one robot through one task, learn what a turn costs, report progress).

The phases themselves are functions of a :class:`MissionContext`, one module each
(:mod:`~controller.mission.survey` with :mod:`~controller.mission.explore`,
:mod:`~controller.mission.plan`, :mod:`~controller.mission.clean`,
:mod:`~controller.mission.dock`); :class:`controller.mission.mission.Mission` runs them in order.
"""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
import numpy.typing as npt
import structlog

from controller.fleet.events import FleetEvent
from controller.fleet.fleet import Fleet
from controller.fleet.unit import RobotUnit
from controller.mapping.explore import SurveyMapper
from controller.mission.resume import Resume
from controller.motion.cells import Cell, PathStep
from controller.robot.agent import RobotAgent
from controller.robot.state import Event, State
from controller.robot.turncost import TurnCost, store_key
from controller.runtime.storehealth import INTERRUPTED, StoreHealth
from planner.dirt import DirtModel
from planner.grid import Grid
from planner.plan import Plan
from planner.tour import path_turns

log = structlog.get_logger("cleanfleet.mission")

F64 = npt.NDArray[np.float64]

POLL_S = 0.2
# The longest a mission waits for a recharging robot when no other can take a task: a
# Create 2 charges from low in about three hours.
RECHARGE_WAIT_S = 4 * 3600.0


class Phase(StrEnum):
    """Where a mission is (``Mission.phase``, the ``phase`` events, the summary's phases)."""

    STARTING = "starting"
    CONNECTING = "connecting"
    SURVEY = "survey"
    EXPLORE = "explore"  # the mapping survey, inside SURVEY
    SURVEY_DIRT = "survey_dirt"  # the dirt passes, inside SURVEY
    NIGHT = "night"  # a simulation skipping the hours of dirt build-up
    WAITING = "waiting"  # real robots waiting those hours on their docks
    PLAN = "plan"
    CLEAN = "clean"
    DOCK = "dock"
    FINISHED = "finished"


class MissionStatus(StrEnum):
    """How a mission stands or ended (the summary's and the store's ``status``)."""

    RUNNING = "running"
    DONE = "done"
    CANCELLED = "cancelled"
    FAILED = "failed"
    # Never a live mission's: the store gives this to a row its dead process left running.
    INTERRUPTED = INTERRUPTED


class DriveOutcome(StrEnum):
    """How one robot's task ended (:meth:`MissionContext.drive`)."""

    DONE = "done"
    UNAVAILABLE = "unavailable"  # faulted, or not ready to take a task in time
    REFUSED = "refused"  # the state table did not start the task
    STUCK = "stuck"  # driving, but no cell done for ``stuck_after_s``
    FAILED = "failed"  # the robot is given up on (MissionContext.fail)
    DOCKED = "docked"  # a low battery sent it home
    REPLAN = "replan"  # another robot failed: the clean round is re-planned
    TIMEOUT = "timeout"


@dataclass(frozen=True)
class StoreLimits:
    """When the store counts as failed for a mission: its writes refused for this long
    without a break (their rows held in memory, not lost: a disk freed in time costs
    nothing), or this many rows dropped since the mission began.  Past either, the mission
    stops its robots and ends FAILED, saying why: cleaning on records nothing (no dirt
    history, no cleaned cells to resume from after a crash)."""

    refused_for_s: float = 30.0
    rows_dropped: int = 1000

    def exceeded(self, now: StoreHealth, at_start: StoreHealth) -> bool:
        return (
            now.failing_for_s >= self.refused_for_s
            or now.rows_dropped - at_start.rows_dropped >= self.rows_dropped
        )


@dataclass
class PhaseTimes:
    start: float
    end: float | None = None


@dataclass
class MissionStats:
    phases: dict[str, PhaseTimes] = field(default_factory=dict)
    plans: list[dict[str, Any]] = field(default_factory=list)  # per plan: time, loop stall
    replans: int = 0
    failures: dict[str, str] = field(default_factory=dict)
    sweep_rounds: int = 0
    explore_targets: int = 0
    # The mapping run: SLAM's counts and the mapping robot's tracker, to look in the report
    # for why a map came out turned (scans skipped while SLAM was busy, closures, rejections).
    mapping: dict[str, Any] = field(default_factory=dict)


def state_now(agent: RobotAgent) -> State:
    """The agent's state as it is now.  A call, because the state changes while the mission
    awaits, and a type checker would otherwise carry a comparison made before the await
    over it."""
    return agent.state


def cell_mask(grid: Grid, cells: set[Cell]) -> npt.NDArray[np.bool_]:
    m = np.zeros((grid.rows, grid.cols), dtype=bool)
    if cells:
        a = np.array(sorted(cells), dtype=np.int64)
        m[a[:, 0], a[:, 1]] = True
    return m & grid.free


class MissionContext:
    """What one mission knows and does in every phase: its state, the live view
    (:meth:`progress`), the end (:meth:`summary`), and driving one robot through one task
    (:meth:`drive`).  The phases (:mod:`controller.mission.survey`, ``plan``, ``clean``,
    ``dock``) are functions of it; :class:`~controller.mission.mission.Mission` runs them."""

    _count = 0
    #: The store failure threshold (an instance may set its own).
    store_limits = StoreLimits()

    def __init__(self, fleet: Fleet, phases: Sequence[str]) -> None:
        bad = [p for p in phases if p not in ("survey", "plan", "clean", "dock")]
        if bad:
            raise ValueError(f"phases must be among survey, plan, clean, dock; got {bad}")
        MissionContext._count += 1
        self.name = f"mission-{MissionContext._count}"
        self.fleet = fleet
        self.phases = tuple(phases)
        self.phase = Phase.STARTING
        self.mission_id: int | None = None
        self.stats = MissionStats()
        self.plan: Plan | None = None
        self.survey_plan: Plan | None = None
        # The cells the clean's plans drive twice, the edge pass hugging their wall and the
        # tour through their centre (controller.fleet.fleet_map.strips_again); None: none.
        self.strips: npt.NDArray[np.bool_] | None = None
        self.expected: F64 | None = None
        self.model: DirtModel | None = None
        self.target: set[Cell] = set()  # the cells this mission must clean
        self.done: set[Cell] = set()
        self.blocked: set[Cell] = set()  # held by a robot that failed there
        self.unreachable: set[Cell] = set()
        # Cells the robots bumped into something at, centre retry included, in this many
        # clean rounds: an obstacle the map does not show (a pallet, a map a few cm off at a
        # pillar).  Sent there again they only bump again, so they leave the target and are
        # reported, as cells under a dead robot are.
        self.obstructed: set[Cell] = set()
        self.bump_rounds: dict[Cell, int] = {}
        self.status = MissionStatus.RUNNING
        self.started_t = 0.0
        self.ended_t: float | None = None
        self.mapper: SurveyMapper | None = None
        self.round_base: dict[str, int] = {}
        self.skip_base: dict[str, int] = {}  # cells_skipped per robot when the round began
        self.replan_event = asyncio.Event()
        # What a turn costs on a tour, for the plans' times: learned from every tour driven
        # to its end (the survey's passes first), the fleet's setting until then.
        self.turn_cost = TurnCost(prior_s=fleet.options.plan_turn_s)
        self._turn_key: str | None = None  # the store's key, once read
        self.round_end: float | None = None  # when the clean round's plan says it ends
        # A crash's mission this one resumes (controller.mission.resume), and the cells the
        # store recorded cleaned since it began, left out of this mission's plan.
        self.resume: Resume | None = None
        self.already_done: set[Cell] = set()
        self.reason: str | None = None  # why the mission ended as it did, where not plain

    # -- the live view ------------------------------------------------------------------------
    def _live_done(self) -> set[Cell]:
        out = set(self.done)
        if self.phase is Phase.CLEAN:
            for name, base in self.round_base.items():
                out.update(self.fleet.units[name].agent.cells_done[base:])
        return out & self.target if self.target else out

    def progress(self) -> dict[str, Any]:
        total = len(self.target)
        done = len(self._live_done())
        return {
            "name": self.name,
            "phase": self.phase,
            "status": self.status,
            "cells_total": total,
            "cells_done": done,
            "fraction": (done / total) if total else 0.0,
            # Seconds the running clean round's plan has left (its makespan counts turns).
            "eta_s": (
                max(0.0, self.round_end - self.fleet.clock.now())
                if self.phase is Phase.CLEAN and self.round_end is not None
                else None
            ),
            "failures": dict(self.stats.failures),
            "replans": self.stats.replans,
            "resumes": None if self.resume is None else self.resume.mission_id,
            "cells_already_done": len(self.already_done),
            "reason": self.reason,
            "store": self.fleet.store.health().as_dict(),
        }

    def enter(self, phase: Phase) -> None:
        now = self.fleet.clock.now()
        prev = self.stats.phases.get(self.phase)
        if prev is not None and prev.end is None:
            prev.end = now
        self.phase = phase
        again = self.stats.phases.get(phase)
        if again is not None:
            again.end = None  # back after a night: the phase spans both stretches
        else:
            self.stats.phases[phase] = PhaseTimes(now)
        log.info("mission_phase", mission=self.name, phase=phase)
        self.fleet.publish({"event": FleetEvent.PHASE, "mission": self.name, "phase": phase})

    def summary(self) -> dict[str, Any]:
        total = len(self.target)
        return {
            "name": self.name,
            "status": self.status,
            "duration_s": (self.ended_t or self.fleet.clock.now()) - self.started_t,
            "coverage": (len(self.done & self.target) / total) if total else 0.0,
            "cells_total": total,
            "cells_done": len(self.done & self.target),
            "phases": {k: {"start": v.start, "end": v.end} for k, v in self.stats.phases.items()},
            "plans": list(self.stats.plans),
            "replans": self.stats.replans,
            "sweep_rounds": self.stats.sweep_rounds,
            "mapping": dict(self.stats.mapping),
            "failures": dict(self.stats.failures),
            "blocked_cells": sorted(self.blocked),
            "unreachable_cells": sorted(self.unreachable),
            "obstructed_cells": sorted(self.obstructed),
            "resumes": None if self.resume is None else self.resume.mission_id,
            "cells_already_done": len(self.already_done),
            "reason": self.reason,
            "store": self.fleet.store.health().as_dict(),
        }

    async def available_units(self) -> list[RobotUnit]:
        """The robots that can take a task now (:attr:`RobotUnit.available`: not failed, idle
        or on the dock, and not recharging after a low battery).  When none can but some are
        recharging (or on their way home to), wait for the first to charge past
        ``resume_above_pct``: a recharging robot is never re-tasked, and its cells are not
        given up for want of a robot."""
        f = self.fleet
        give_up = f.clock.now() + RECHARGE_WAIT_S
        logged = False
        while True:
            ready = [u for u in f.active_units() if u.available]
            charging = [
                u.name for u in f.active_units() if u.agent.recharging and u.agent.crashed is None
            ]
            if ready or not charging or f.clock.now() >= give_up:
                return ready
            if not logged:
                log.info("waiting_for_recharge", mission=self.name, robots=charging)
                logged = True
            await f.clock.sleep(POLL_S)

    def fail(self, unit: RobotUnit, why: str) -> None:
        if unit.failed is None:
            unit.failed = why
        self.stats.failures[unit.name] = why
        log.warning("robot_failed", robot=unit.name, why=why)
        self.fleet.publish({"event": FleetEvent.ROBOT_FAILED, "robot": unit.name, "why": why})
        self.replan_event.set()

    # -- driving one robot --------------------------------------------------------------------
    async def drive(self, unit: RobotUnit, steps: Sequence[PathStep], event: Event) -> DriveOutcome:
        """Run one SURVEY or CLEAN task; returns done / failed / docked / replan / timeout."""
        a = unit.agent
        clock = self.fleet.clock
        if not steps:
            return DriveOutcome.DONE
        # A link that is stale or restarting, or a robot still docking, may be back soon.
        wait_end = clock.now() + self.fleet.options.fail_after_s
        while a.state not in (State.IDLE, State.CHARGING):
            if a.state in (State.FAULT, State.ESTOP) or clock.now() >= wait_end:
                return DriveOutcome.UNAVAILABLE
            if a.state in (State.SURVEY, State.CLEAN, State.PAUSED):
                a.command(Event.STOP)
            # Always yield: a STOP that does not take at once must never spin the loop (it
            # did, and froze the whole fleet, signals included).
            await clock.sleep(POLL_S)
        a.assign(steps)
        t = a.command(event)
        if t.target not in (State.SURVEY, State.CLEAN):
            return DriveOutcome.REFUSED
        event_state = t.target
        start = clock.now()
        quiet_since: float | None = None
        progress_t, progress_n = start, len(a.cells_done)
        held = False  # paused or stale on the way: its time says nothing about its turns
        while True:
            await clock.sleep(POLL_S)
            now = clock.now()
            s = state_now(a)
            held = held or s in (State.PAUSED, State.STALE, State.CONNECTING)
            if len(a.cells_done) != progress_n or s is not event_state:
                progress_t, progress_n = now, len(a.cells_done)
            elif now - progress_t > self.fleet.options.stuck_after_s:
                # No cell done for that long while driving: the follower is caught (a body
                # in the way, a leg it cannot finish).  Stop; the next round starts afresh.
                log.warning(
                    "robot_stuck",
                    robot=unit.name,
                    cell=unit.agent.follower and unit.agent.follower.current_cell,
                )
                a.command(Event.STOP)
                return DriveOutcome.STUCK
            if a.crashed is not None or unit.failed is not None:
                self.fail(unit, unit.failed or f"crashed: {a.crashed!r}")
                return DriveOutcome.FAILED
            if s is State.IDLE:
                if not held:
                    self._learn_turns(steps, now - start)
                return DriveOutcome.DONE
            if s in (State.FAULT, State.ESTOP):
                self.fail(unit, s.value)
                return DriveOutcome.FAILED
            if s in (State.STALE, State.CONNECTING):
                quiet_since = now if quiet_since is None else quiet_since
                if now - quiet_since >= self.fleet.options.fail_after_s:
                    a.command(Event.STOP)
                    self.fail(unit, "link lost")
                    return DriveOutcome.FAILED
            else:
                quiet_since = None
            if s in (State.DOCKING, State.CHARGING):
                return DriveOutcome.DOCKED  # low battery: it finished its cell and went home
            if event is Event.CLEAN and self.replan_event.is_set() and s is not State.PAUSED:
                a.command(Event.STOP)
                return DriveOutcome.REPLAN
            if now - start > self.fleet.options.task_timeout_s:
                a.command(Event.STOP)
                return DriveOutcome.TIMEOUT

    async def restore_turn_cost(self, cell_m: float) -> None:
        """Start from what earlier missions on these cells at this speed learned."""
        key = store_key(cell_m, self.fleet.options.clean_speed_m_s)
        if key == self._turn_key:
            return
        self._turn_key = key
        fresh = TurnCost(prior_s=self.fleet.options.plan_turn_s)
        if fresh.restore(await self.fleet.store.meta(key)):
            log.info("turn_cost_restored", turn_s=fresh.seconds, tours=fresh.tours)
        elif self.turn_cost.tours > 0:
            # Nothing stored for these cells yet, but this mission's tours on others (the
            # survey's coarser grid) measured a turn at this speed: a better start than the
            # setting.  Their figures stay in the count, outweighed as these cells' tours add up.
            fresh = dataclasses.replace(self.turn_cost)
        self.turn_cost = fresh

    def _learn_turns(self, steps: Sequence[PathStep], elapsed_s: float) -> None:
        grid = self.fleet.grid.grid
        if grid is None or self._turn_key is None:
            return  # no plan yet: an exploring robot's frontier legs are not tours
        step_s = grid.cell_size / self.fleet.options.clean_speed_m_s
        cells = [st.cell for st in steps]
        dwell = sum(st.dwell_s for st in steps)
        if self.turn_cost.add(elapsed_s, len(cells) - 1, step_s, dwell, path_turns(cells)):
            log.debug("turn_cost", turn_s=self.turn_cost.seconds, tours=self.turn_cost.tours)
            self.fleet.store.set_meta(self._turn_key, self.turn_cost.to_json())

    def current_cell(self, unit: RobotUnit) -> Cell:
        g = self.fleet.grid
        p = unit.pose()
        x, y = (unit.spec.dock[0], unit.spec.dock[1]) if p is None else (p.x, p.y)
        try:
            cell = g.cell_of(x, y)
            if g.require().free[cell] and cell not in g.nogo:
                return cell
        except ValueError:
            pass
        return g.nearest_free(x, y)
