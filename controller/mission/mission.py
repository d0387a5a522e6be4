"""One mission's phases — survey, plan, clean, dock — over a :class:`Fleet`.

* **survey** — without a stored map the first robot maps the world (SLAM while exploring
  frontiers) and the map is saved to the store; every robot then tracks its pose on it from
  its dock.  The fleet splits the floor (the planner on a flat dirt map) and each robot drives
  its share ``survey_passes`` times, back and forth, with the vacuum on: every visit of a cell
  is a dirt reading (packet 15 summed over the visit) in the store.
* **plan** — the dirt model is rebuilt from the store (so a restarted controller keeps what
  the fleet learned), its expected dirt at the cleaning time goes to ``planner.plan`` in a
  worker process (:mod:`controller.runtime.planwork`: the event loop keeps its rhythm; the stall is
  measured and reported).
* **clean** — every robot drives its tour with dwell.  When a robot fails (fault, e-stop,
  crash, a link that stays dead), the others stop and what is left is re-planned among the
  survivors with ``planner.plan_remaining``; cells skipped because the way was blocked are
  swept up in further rounds, so the mission covers every reachable cell.
* **dock** — each robot drives to the cell in front of its dock, then Seek Dock; on the dock
  it goes Passive and charges.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import structlog

from controller.mapping.explore import SurveyMapper, cleaning_grid, next_frontier
from controller.mapping.sweep import sweep_points
from controller.motion.cells import Cell, PathStep, steps_from
from controller.robot.state import Event, State
from controller.robot.turncost import TurnCost, store_key
from controller.runtime.clock import on_virtual_time
from controller.runtime.lagprobe import LagProbe
from controller.runtime.planwork import off_loop, warm_up
from planner.dirt import DirtModel
from planner.grid import Grid
from planner.plan import Plan, RobotPlan, plan_remaining
from planner.tour import path_turns

if TYPE_CHECKING:
    from controller.fleet.fleet import Fleet, RobotUnit
    from controller.robot.agent import RobotAgent
    from controller.runtime.store import CellSeries

log = structlog.get_logger("cleanfleet.mission")

F64 = npt.NDArray[np.float64]
I8 = npt.NDArray[np.int8]

_POLL_S = 0.2
_DOCK_APPROACH_M = 0.7
# Clean rounds in which robots bumped at a cell (its centre included) before the mission
# stops sending them there (Mission.obstructed).
OBSTRUCTED_AFTER_ROUNDS = 2
_SEEK_FROM_STAGING_S = 60.0  # the beams bring a staged robot home in ~10 s
_SEEK_STALL_S = 15.0  # Seek Dock standing this long off the contacts is caught on the tower
# Seek Dock bumping this many times farther than _SEEK_OWN_DOCK_M from the robot's own dock
# is pushing into something that is not its dock (a robot charging on the next one).
_SEEK_BUMPS = 3
_SEEK_OWN_DOCK_M = 0.45
_DOCK_RETRY_STEP_M = 0.3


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


def _state_now(agent: RobotAgent) -> State:
    """The agent's state as it is now.  A call, because the state changes while the mission
    awaits, and a type checker would otherwise carry a comparison made before the await
    over it."""
    return agent.state


def _mask(grid: Grid, cells: set[Cell]) -> npt.NDArray[np.bool_]:
    m = np.zeros((grid.rows, grid.cols), dtype=bool)
    if cells:
        a = np.array(sorted(cells), dtype=np.int64)
        m[a[:, 0], a[:, 1]] = True
    return m & grid.free


class Mission:
    """One run of some of the phases; :meth:`progress` is the live view, :meth:`summary` the end."""

    _count = 0

    def __init__(self, fleet: Fleet, phases: Sequence[str]) -> None:
        bad = [p for p in phases if p not in ("survey", "plan", "clean", "dock")]
        if bad:
            raise ValueError(f"phases must be among survey, plan, clean, dock; got {bad}")
        Mission._count += 1
        self.name = f"mission-{Mission._count}"
        self.fleet = fleet
        self.phases = tuple(phases)
        self.phase = "starting"
        self.mission_id: int | None = None
        self.stats = MissionStats()
        self.plan: Plan | None = None
        self.survey_plan: Plan | None = None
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
        self._bump_rounds: dict[Cell, int] = {}
        self.status = "running"
        self.started_t = 0.0
        self.ended_t: float | None = None
        self.mapper: SurveyMapper | None = None
        self._round_base: dict[str, int] = {}
        self._skip_base: dict[str, int] = {}  # cells_skipped per robot when the round began
        self._replan = asyncio.Event()
        # What a turn costs on a tour, for the plans' times: learned from every tour driven
        # to its end (the survey's passes first), the fleet's setting until then.
        self.turn_cost = TurnCost(prior_s=fleet.options.plan_turn_s)
        self._turn_key: str | None = None  # the store's key, once read
        self._round_end: float | None = None  # when the clean round's plan says it ends

    # -- the live view ------------------------------------------------------------------------
    def _live_done(self) -> set[Cell]:
        out = set(self.done)
        if self.phase == "clean":
            for name, base in self._round_base.items():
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
                max(0.0, self._round_end - self.fleet.clock.now())
                if self.phase == "clean" and self._round_end is not None
                else None
            ),
            "failures": dict(self.stats.failures),
            "replans": self.stats.replans,
        }

    def _enter(self, phase: str) -> None:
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
        self.fleet.publish({"event": "phase", "mission": self.name, "phase": phase})

    # -- running ------------------------------------------------------------------------------
    async def run(self) -> dict[str, Any]:
        f = self.fleet
        self.started_t = f.clock.now()
        self.mission_id = await f.store.start_mission(
            f.clock.wall(), {"phases": list(self.phases), "robots": sorted(f.units)}
        )
        for u in f.units.values():
            u.agent.mission_id = self.mission_id
        # The planner's worker process starts now, on a thread, not inside the first plan
        # (on virtual time plans run on a thread: no worker to start).
        warming = asyncio.create_task(
            asyncio.to_thread(warm_up) if not on_virtual_time() else asyncio.sleep(0),
            name="plan-worker-warm-up",
        )
        self._enter("connecting")
        for name in await f.wait_connected():
            self._fail(f.units[name], "never connected")
        for u in f.active_units():
            latest = u.agent.supervisor.latest
            u.battery_start = None if latest is None else latest.battery_frac
        try:
            with contextlib.suppress(Exception):  # off_loop falls back to a thread anyway
                await warming
            if "survey" in self.phases:
                await self.survey()
            if "plan" in self.phases:
                await self.make_plan()
            if "clean" in self.phases:
                await self.clean()
            if "dock" in self.phases:
                await self.dock()
            self.status = "done"
        except asyncio.CancelledError:
            self.status = "cancelled"
            raise
        except Exception as exc:
            self.status = "failed"
            log.exception("mission_failed", mission=self.name)
            f.publish({"event": "mission_failed", "mission": self.name, "error": repr(exc)})
            raise
        finally:
            self.ended_t = f.clock.now()
            self._enter("finished")
            assert self.mission_id is not None
            with contextlib.suppress(Exception):
                f.store.end_mission(self.mission_id, f.clock.wall(), self.status)
            f.publish({"event": "mission_end", "mission": self.name, "status": self.status})
        return self.summary()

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
        }

    def _fail(self, unit: RobotUnit, why: str) -> None:
        if unit.failed is None:
            unit.failed = why
        self.stats.failures[unit.name] = why
        log.warning("robot_failed", robot=unit.name, why=why)
        self.fleet.publish({"event": "robot_failed", "robot": unit.name, "why": why})
        self._replan.set()

    # -- driving one robot --------------------------------------------------------------------
    async def drive(self, unit: RobotUnit, steps: Sequence[PathStep], event: Event) -> str:
        """Run one SURVEY or CLEAN task; returns done / failed / docked / replan / timeout."""
        a = unit.agent
        clock = self.fleet.clock
        if not steps:
            return "done"
        # A link that is stale or restarting, or a robot still docking, may be back soon.
        wait_end = clock.now() + self.fleet.options.fail_after_s
        while a.state not in (State.IDLE, State.CHARGING):
            if a.state in (State.FAULT, State.ESTOP) or clock.now() >= wait_end:
                return "unavailable"
            if a.state in (State.SURVEY, State.CLEAN, State.PAUSED):
                a.command(Event.STOP)
            # Always yield: a STOP that does not take at once must never spin the loop (it
            # did, and froze the whole fleet, signals included).
            await clock.sleep(_POLL_S)
        a.assign(steps)
        t = a.command(event)
        if t.target not in (State.SURVEY, State.CLEAN):
            return "refused"
        event_state = t.target
        start = clock.now()
        quiet_since: float | None = None
        progress_t, progress_n = start, len(a.cells_done)
        held = False  # paused or stale on the way: its time says nothing about its turns
        while True:
            await clock.sleep(_POLL_S)
            now = clock.now()
            s = _state_now(a)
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
                return "stuck"
            if a.crashed is not None or unit.failed is not None:
                self._fail(unit, unit.failed or f"crashed: {a.crashed!r}")
                return "failed"
            if s is State.IDLE:
                if not held:
                    self._learn_turns(steps, now - start)
                return "done"
            if s in (State.FAULT, State.ESTOP):
                self._fail(unit, s.value)
                return "failed"
            if s in (State.STALE, State.CONNECTING):
                quiet_since = now if quiet_since is None else quiet_since
                if now - quiet_since >= self.fleet.options.fail_after_s:
                    a.command(Event.STOP)
                    self._fail(unit, "link lost")
                    return "failed"
            else:
                quiet_since = None
            if s in (State.DOCKING, State.CHARGING):
                return "docked"  # low battery: it finished its cell and went home
            if event is Event.CLEAN and self._replan.is_set() and s is not State.PAUSED:
                a.command(Event.STOP)
                return "replan"
            if now - start > self.fleet.options.task_timeout_s:
                a.command(Event.STOP)
                return "timeout"

    async def _restore_turn_cost(self, cell_m: float) -> None:
        """Start from what earlier missions on these cells at this speed learned."""
        key = store_key(cell_m, self.fleet.options.clean_speed_m_s)
        if key == self._turn_key:
            return
        self._turn_key = key
        fresh = TurnCost(prior_s=self.fleet.options.plan_turn_s)
        if fresh.restore(await self.fleet.store.meta(key)):
            log.info("turn_cost_restored", turn_s=fresh.seconds, tours=fresh.tours)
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

    # -- survey -------------------------------------------------------------------------------
    async def survey(self) -> None:
        f = self.fleet
        self._enter("survey")
        if f.grid.grid is None and not await load_stored_map(f):
            await self.explore()
        f.set_localizers(f.active_units())
        await self.dirt_survey()

    async def explore(self) -> None:
        """The first robot with a laser maps the world, exploring frontiers."""
        f = self.fleet
        opts = f.options
        self._enter("explore")
        units = [u for u in f.active_units() if u.spec.laser is not None]
        if not units:
            raise RuntimeError("no map stored and no robot with a laser to map the world")
        unit = units[0]
        mapper = SurveyMapper(unit.spec.dock)
        self.mapper = mapper
        od = unit.odom()
        from oi.odometry import Pose2D

        unit.tracker.reset(Pose2D(*unit.spec.dock), od or Pose2D())
        unit.tracker.matcher = mapper
        # A first scan from the dock anchors SLAM before the wheels turn.
        end = f.clock.now() + 5.0
        while mapper.scans == 0 and f.clock.now() < end:
            await f.clock.sleep(_POLL_S)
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
            self.stats.explore_targets += 1
            f.grid.grid = fr.grid  # same geometry every time: the exploration grid is fixed
            outcome = await self.drive(unit, steps_from(fr.path), Event.SURVEY)
            if outcome in ("failed", "docked"):
                break
            # Everything the robot saw on the way counts as tried too: no revisiting a
            # frontier that the last leg already resolved.
            tried.update(fr.path)
        occ_final, res, origin = await asyncio.to_thread(mapper.final_map)
        self.stats.mapping = {
            "robot": unit.name,
            "explore_targets": self.stats.explore_targets,
            "slam": dict(mapper.slam.stats.__dict__),
            "tracker": unit.tracker.stats.as_dict(),
        }
        log.info("map_built", **self.stats.mapping)
        cells = await asyncio.to_thread(map_cells, f, occ_final, res, origin)
        adopt_map(f, occ_final, res, origin, *cells)
        await save_map(f, None)
        f.publish({"event": "map", "rows": f.grid.require().rows, "cols": f.grid.require().cols})

    async def dirt_survey(self) -> None:
        """Each robot drives its share of the floor ``survey_passes`` times, back and forth."""
        f = self.fleet
        self._enter("survey_dirt")
        grid = f.grid.require()
        units = [u for u in f.active_units() if u.state in (State.IDLE, State.CHARGING)]
        if not units:
            return
        flat = np.zeros((grid.rows, grid.cols))
        # Shares of equal work whatever the fleet's planner: the paper's partition balances
        # dirt, and before a survey there is none to balance (on zero dirt it gave the whole
        # floor to one robot and tripled the survey's time).
        self.survey_plan = await self._plan(
            grid, flat, grid.free & ~_mask(grid, f.grid.nogo), units, tag="survey", method="default"
        )
        paths = {r.name: list(r.path) for r in self.survey_plan.robots}
        going = {u.name for u in units}

        async def one_pass(unit: RobotUnit, k: int) -> None:
            path = paths.get(unit.name, [])
            if not path:
                return
            # Back and forth: pass k+1 starts where pass k ended.
            cells = path if k % 2 == 0 else path[::-1]
            if await self.drive(unit, steps_from(cells), Event.SURVEY) != "done":
                going.discard(unit.name)

        for k in range(f.options.survey_passes):
            if k > 0 and f.options.survey_interval_s > 0:
                # Each pass reads what fell since the last: a dirt cycle between them.
                await self.wait_for_dirt(f.options.survey_interval_s, dock=False)
            await asyncio.gather(*(one_pass(u, k) for u in units if u.name in going))
        await f.store.flush()

    async def wait_for_dirt(self, seconds: float, *, dock: bool = True) -> None:
        """Let ``seconds`` of dirt build up: on real robots the fleet charges on its docks
        that long; a simulation skips them (:attr:`Fleet.skip_time`)."""
        f = self.fleet
        back = self.phase
        if f.skip_time is not None:
            self._enter("night")
            await f.skip_time(seconds)
        else:
            if dock:
                await self.dock()
            self._enter("waiting")
            await f.clock.sleep(seconds)
        self._enter(back)

    # -- plan ---------------------------------------------------------------------------------
    async def dirt_model(self) -> DirtModel:
        """The dirt model from every observation in the store (the fleet's whole memory)."""
        grid = self.fleet.grid.require()
        series = await self.fleet.store.dirt_history()
        # Off the loop: re-filing a store's readings by area is ~3 us a reading (0.7 s for
        # 200,000, a few months of cleans), and a loop that stalls that long lets every
        # robot's 15 ms stream go stale.
        return await off_loop(model_of_history, grid, series, self.fleet.options.dirt_session_gap_s)

    async def expected_dirt(self, at: float) -> F64:
        model = await self.dirt_model()
        self.model = model
        latest = np.nanmax(model.last_t) if np.isfinite(model.last_t).any() else at
        t = max(at, float(latest))
        try:
            exp = model.posterior_expected(t)
        except ValueError:
            exp = model.expected(t)  # too little data for an empirical prior
        grid = self.fleet.grid.require()
        known = np.isfinite(exp) & grid.free
        # A cell never passed over gets the fleet's typical dirt, not zero: unknown is not clean.
        fill = float(np.median(exp[known])) if known.any() else 0.0
        out: F64 = np.where(np.isfinite(exp), exp, fill)
        return np.where(grid.free, out, 0.0)

    async def _plan(
        self,
        grid: Grid,
        dirt: F64,
        remaining: npt.NDArray[np.bool_],
        units: Sequence[RobotUnit],
        tag: str,
        method: str | None = None,
    ) -> Plan:
        f = self.fleet
        starts = [self.current_cell(u) for u in units]
        names = [u.name for u in units]
        await self._restore_turn_cost(grid.cell_size)
        probe = LagProbe(interval=0.002)
        probe.start()
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        try:
            result = await off_loop(
                plan_remaining,
                grid,
                dirt,
                remaining,
                starts,
                names=names,
                method=f.options.plan_method if method is None else method,
                # The configured dwell per 0.4 m cell, for cells of this grid's size.
                dwell_table=f.options.dwell_table.for_cell(grid.cell_size),
                speed_m_s=f.options.clean_speed_m_s,
                seed=f.options.seed,
                turn_s=self.turn_cost.seconds,
            )
        finally:
            await probe.stop()
        wall = loop.time() - t0
        lag = probe.stats()
        info = {
            "tag": tag,
            "t": f.clock.now(),
            "robots": names,
            "cells": int(remaining.sum()),
            "plan_s": wall,
            "loop_lag_max_ms": lag["max_ms"],
            "loop_lag_p99_ms": lag["p99_ms"],
            "makespan_s": result.makespan_s,
            "lower_bound_s": result.lower_bound_s,
            "turn_s": result.turn_s,
            "max_over_mean": result.balance()["max_over_mean"],
        }
        self.stats.plans.append(info)
        log.info("planned", **info)
        f.publish({"event": "plan", **info})
        return result

    async def make_plan(self) -> Plan:
        f = self.fleet
        self._enter("plan")
        grid = f.grid.require()
        if f.options.wait_before_clean_s > 0:
            # The fleet charges while dirt builds up; the plan is for the dirt at clean time.
            await self.wait_for_dirt(f.options.wait_before_clean_s)
        # The store keeps calendar time: the expectation is for the calendar time of the clean.
        self.expected = await self.expected_dirt(f.clock.wall())
        units = [u for u in f.active_units() if u.state in (State.IDLE, State.CHARGING)]
        if not units:
            raise RuntimeError("no robot available to plan for")
        usable = grid.free & ~_mask(grid, f.grid.nogo)
        self.plan = await self._plan(grid, self.expected, usable, units, tag="clean")
        reach = np.zeros_like(usable)
        for r in self.plan.robots:
            for c in r.region:
                reach[c] = True
        self.target = {(int(r), int(c)) for r, c in np.argwhere(reach)}
        return self.plan

    # -- clean --------------------------------------------------------------------------------
    async def clean(self) -> None:
        f = self.fleet
        if self.plan is None:
            await self.make_plan()
        assert self.plan is not None and self.expected is not None
        self._enter("clean")
        grid = f.grid.require()
        current: Plan = self.plan
        rounds = 0
        max_rounds = 1 + f.options.sweep_rounds + len(f.units)
        while True:
            self._replan.clear()
            by_name = {r.name: r for r in current.robots}
            units = [u for u in f.active_units() if u.name in by_name]
            self._round_base = {u.name: len(u.agent.cells_done) for u in units}
            self._round_end = f.clock.now() + current.makespan_s
            # Also read by home_early: skips this round keep an idle robot out for the sweep.
            self._skip_base = {u.name: len(u.agent.cells_skipped) for u in units}

            async def one(unit: RobotUnit, r: RobotPlan) -> str:
                outcome = await self.drive(unit, steps_from(r.path, r.dwell_s), Event.CLEAN)
                if outcome == "done" and f.options.home_when_done:
                    await self.home_early(unit)
                return outcome

            outcomes = await asyncio.gather(*(one(u, by_name[u.name]) for u in units))
            for u in units:
                self.done.update(u.agent.cells_done[self._round_base[u.name] :])
            self._round_base = {}
            rounds += 1
            # A dead robot's body blocks the cells it holds, and those too close to them for
            # another body (the reservations' spread): nobody can clean there.
            for dead in f.units.values():
                if dead.failed is not None:
                    shadow = f.reservations.shadow(dead.name)
                    self.blocked |= {c for c in shadow if grid.is_free(*c)} - self.done
            self.target -= self.blocked
            # Cells given up this round, with why (the agents log each): a cell that stays
            # left round after round shows here with the robot that keeps skipping it.
            new_skips = {
                u.name: list(
                    zip(
                        u.agent.cells_skipped[self._skip_base[u.name] :],
                        u.agent.skip_reasons[self._skip_base[u.name] :],
                        strict=True,
                    )
                )
                for u in units
            }
            skipped = {n: [list(c) for c, _ in s] for n, s in new_skips.items() if s}
            bumped = {c for s in new_skips.values() for c, why in s if why == "bumps"} - self.done
            for cell in bumped:
                self._bump_rounds[cell] = self._bump_rounds.get(cell, 0) + 1
                if self._bump_rounds[cell] >= OBSTRUCTED_AFTER_ROUNDS:
                    self.obstructed.add(cell)
            self.target -= self.obstructed
            left = self.target - self.done
            log.info(
                "clean_round",
                round=rounds,
                outcomes=outcomes,
                cells_left=len(left),
                obstructed=[list(c) for c in sorted(self.obstructed)],
                left=[list(c) for c in sorted(left)][:10],
                skipped=skipped,
            )
            if not left or rounds >= max_rounds:
                break
            survivors = [u for u in f.active_units() if u.state in (State.IDLE, State.CHARGING)]
            if not survivors:
                break
            if any(o in ("failed", "replan", "stuck") for o in outcomes):
                self.stats.replans += 1
            else:
                self.stats.sweep_rounds += 1
            # The dirt model learned from this round's passes too.
            self.expected = await self.expected_dirt(f.clock.wall())
            usable = grid
            if self.blocked:
                usable = Grid(grid.free & ~_mask(grid, self.blocked), grid.cell_size, grid.origin)
            current = await self._plan(
                usable, self.expected, _mask(usable, left), survivors, tag="replan"
            )
            # Cells the survivors cannot reach (walled in by a dead robot) are reported.
            for comp in current.unreachable:
                self.unreachable.update(comp)
            self.target -= self.unreachable
        f.publish({"event": "clean_done", "coverage": self.summary()["coverage"]})

    # -- dock ---------------------------------------------------------------------------------
    def _others_need(self, unit: RobotUnit, zone: set[Cell]) -> bool:
        """Another robot still cleaning has a cell of ``zone`` ahead of it."""
        for u in self.fleet.active_units():
            if u.name == unit.name or u.agent.state is not State.CLEAN:
                continue
            if any(step.cell in zone for step in u.agent.remaining):
                return True
        return False

    async def home_early(self, unit: RobotUnit) -> bool:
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
        zone = self.dock_zone(unit)
        clock = self.fleet.clock

        def stay() -> bool:
            # Stopped, faulted or taken over meanwhile: not ours to dock.  Cells skipped this
            # round mean a sweep round after it, and an idle robot starts it at once.
            return (
                unit.agent.state is not State.IDLE
                or unit.failed is not None
                or any(
                    len(u.agent.cells_skipped) > self._skip_base.get(u.name, 0)
                    for u in self.fleet.active_units()
                )
            )

        while self._others_need(unit, zone):
            if stay():
                return False
            await clock.sleep(_POLL_S)
        if stay():
            return False
        log.info("home_early", robot=unit.name)
        return await self.dock_one(unit)

    async def dock(self) -> None:
        f = self.fleet
        self._enter("dock")
        units = f.active_units()
        # Each robot's way in is its own: the others plan round it and may not step on it.
        for u in units:
            for cell in self.dock_zone(u):
                f.reservations.try_reserve(u.name, cell)
        await asyncio.gather(*(self.dock_one(u) for u in units))

    def approach_cell(self, unit: RobotUnit, distance_m: float = _DOCK_APPROACH_M) -> Cell:
        x, y, _ = self.staging_pose(unit, distance_m)
        return self.fleet.grid.nearest_free(x, y)

    @staticmethod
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

    def dock_zone(self, unit: RobotUnit) -> set[Cell]:
        """The free cells between a robot's staging pose and its dock, staging cell included:
        a docked or docking robot's body is there, so nobody else plans through them."""
        g = self.fleet.grid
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
        zone.add(self.approach_cell(unit))
        return zone

    def _dock_path(
        self, unit: RobotUnit, distance_m: float, avoid: set[Cell] | None = None
    ) -> list[Cell]:
        """The grid path to the staging cell round the other robots' dock zones (through them
        only when there is no other way); [] when the goal cannot be reached at all."""
        grid = self.fleet.grid.require()
        here = self.current_cell(unit)
        goal = self.approach_cell(unit, distance_m)
        others: set[Cell] = set(avoid or ())
        for u in self.fleet.units.values():
            if u.name == unit.name:
                continue
            zone = self.dock_zone(u)
            if u.state is State.CHARGING:
                # On its dock a robot's body fills only the cells next to the dock.
                dx, dy, _ = u.spec.dock
                reach = 2.0 * self.fleet.options.robot_radius_m + 0.1
                zone = {c for c in zone if math.dist(grid.center_of(*c), (dx, dy)) <= reach}
            others |= zone
        others -= {here, goal}
        for g in (Grid(grid.free & ~_mask(grid, others), grid.cell_size, grid.origin), grid):
            with contextlib.suppress(ValueError):
                return g.shortest_path(here, goal)
        return []

    def _near_staging(self, unit: RobotUnit, distance_m: float) -> bool:
        p = unit.pose()
        if p is None:
            return False
        x, y, _ = self.staging_pose(unit, distance_m)
        return math.hypot(p.x - x, p.y - y) <= self.fleet.grid.require().cell_size

    async def _seek(self, unit: RobotUnit, limit_s: float) -> None:
        """Wait while Seek Dock drives, at most ``limit_s``, until the robot has stood still
        for ``_SEEK_STALL_S`` (pressed against the tower off the contacts), or until it has
        bumped ``_SEEK_BUMPS`` times away from its own dock.

        Seek Dock follows whichever dock's beams it sees.  Measured (experiment run 0, arm c):
        a robot that ended its tour between two docks homed on its neighbour's, rammed the
        robot charging there 22 times in 20 s and only stopped when the stall rule fired."""
        clock = self.fleet.clock
        a = unit.agent
        end = clock.now() + limit_s
        mark = unit.pose()
        mark_t = clock.now()
        dx, dy, _ = unit.spec.dock
        bumps, seen = 0, a.bump_count
        while clock.now() < end and a.state is State.DOCKING:
            await clock.sleep(_POLL_S)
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

    async def dock_one(self, unit: RobotUnit, tries: int = 3) -> bool:
        """Drive to the staging pose in front of the dock, then Seek Dock; back off and try
        again (at most ``tries`` times) when the beams do not bring the robot home."""
        f = self.fleet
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
                    path = self._dock_path(unit, distance, avoid)
                    if len(path) > 1:
                        outcome = await self.drive(unit, steps_from(path), Event.SURVEY)
                        if outcome in ("failed", "unavailable"):
                            return False
                        if outcome == "docked" and _state_now(a) is State.CHARGING:
                            return True
                    staged = self._near_staging(unit, distance)
                    here = self.current_cell(unit)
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
                for cell in self.dock_zone(unit):
                    f.reservations.try_reserve(unit.name, cell)
                # From the staging pose the beams bring the robot in within seconds; from
                # anywhere else Seek Dock may have to search for them.
                limit = f.options.dock_timeout_s
                if staged:
                    limit = min(limit, _SEEK_FROM_STAGING_S)
                await self._seek(unit, limit)
                if _state_now(a) is State.CHARGING:
                    return True
                log.warning("dock_retry", robot=unit.name, attempt=attempt, state=a.state.value)
                if a.state is State.DOCKING:
                    a.command(Event.STOP)  # Seek Dock gave up or wandered off: try again
            return a.state is State.CHARGING
        finally:
            # On the dock (or given up): its way in is clear again.
            for cell in self.dock_zone(unit):
                f.reservations.release(unit.name, cell)


# --- maps ------------------------------------------------------------------------------------


def model_of_history(grid: Grid, series: CellSeries, session_gap: float) -> DirtModel:
    """The dirt model of the stored readings on today's cells (see :func:`history_events`)."""
    cells, times, values = history_events(grid, series)
    return DirtModel.from_events(
        (grid.rows, grid.cols), cells, times, values, session_gap=session_gap
    )


def history_events(grid: Grid, series: CellSeries) -> tuple[npt.NDArray[np.int64], F64, F64]:
    """The stored readings as passes of today's cells: (cells (K, 2), times, values).

    A reading that knows its cell's centre and size is spread over the cells of ``grid``
    its cell's square overlaps, each getting the share of the reading that its overlap is of
    the square: dirt per square metre is kept, so 0.4 m readings plan 0.3 m cells (and a
    grid laid elsewhere) at the density they measured.  A reading with a centre and no size
    (schema 2) goes whole to the cell holding the centre, one with neither (schema 1) to its
    stored (row, col).  Floor off today's grid is dropped, and shares of one cell at one time
    are summed into one pass."""
    n = len(series)
    if n == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0), np.zeros(0)
    cells = history_cells(grid, series)
    times = np.asarray(series.times, dtype=np.float64)
    values = np.asarray(series.values, dtype=np.float64)
    sized = np.zeros(n, dtype=np.bool_)
    if series.xy is not None and series.cell_m is not None:
        xy = np.asarray(series.xy, dtype=np.float64).reshape(-1, 2)
        size = np.asarray(series.cell_m, dtype=np.float64)
        sized = np.isfinite(xy).all(axis=1) & np.isfinite(size) & (size > 0)
    parts = [(cells[~sized], times[~sized], values[~sized])]
    if sized.any():
        parts.append(_spread(grid, xy[sized], size[sized], times[sized], values[sized]))
    c = np.concatenate([p[0] for p in parts])
    t = np.concatenate([p[1] for p in parts])
    v = np.concatenate([p[2] for p in parts])
    ok = (c[:, 0] >= 0) & (c[:, 0] < grid.rows) & (c[:, 1] >= 0) & (c[:, 1] < grid.cols)
    c, t, v = c[ok], t[ok], v[ok]
    if not len(t):
        return c, t, v
    keys = np.column_stack([c.astype(np.float64), t])
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    summed: F64 = np.bincount(inverse.ravel(), weights=v, minlength=len(uniq)).astype(np.float64)
    out_t: F64 = uniq[:, 2].astype(np.float64)
    return uniq[:, :2].astype(np.int64), out_t, summed


def _spread(
    grid: Grid, xy: F64, size: F64, times: F64, values: F64
) -> tuple[npt.NDArray[np.int64], F64, F64]:
    """Each reading's square (centre ``xy``, side ``size``) cut by ``grid``'s cells: the
    cells it overlaps, with the reading times the overlap's share of the square."""
    side = grid.cell_size
    ox, oy = grid.origin
    k = math.ceil(float(size.max()) / side) + 1  # cells a square spans per axis, at most
    steps = np.arange(k)

    def axis(lo: F64, hi: F64, origin: float) -> tuple[npt.NDArray[np.int64], F64]:
        first = np.floor((lo - origin) / side).astype(np.int64)
        idx = first[:, None] + steps[None, :]
        edge = origin + idx * side
        overlap = np.minimum(hi[:, None], edge + side) - np.maximum(lo[:, None], edge)
        return idx, np.clip(overlap, 0.0, None)

    half = 0.5 * size
    col, wx = axis(xy[:, 0] - half, xy[:, 0] + half, ox)
    up, wy = axis(xy[:, 1] - half, xy[:, 1] + half, oy)  # counted from the bottom, as y
    share = wy[:, :, None] * wx[:, None, :] / (size * size)[:, None, None]
    # Float slivers where the lattices line up are not floor: a share within 1e-9 of all or
    # nothing is all or nothing, so a reading on today's own grid stays whole.
    share = np.where(share > 1.0 - 1e-9, 1.0, share)
    keep = share > 1e-9
    n = len(times)
    rows = np.broadcast_to((grid.rows - 1 - up)[:, :, None], (n, k, k))
    cols = np.broadcast_to(col[:, None, :], (n, k, k))
    cells = np.column_stack([rows[keep], cols[keep]]).astype(np.int64)
    t = np.broadcast_to(times[:, None, None], (n, k, k))[keep]
    v = (values[:, None, None] * share)[keep]
    return cells, t, v


def history_cells(grid: Grid, series: CellSeries) -> npt.NDArray[np.int64]:
    """The cell of ``grid`` each stored observation belongs to: the one holding the centre
    it was recorded at (``series.xy``), so readings follow the floor when a new map lays its
    cells elsewhere; (row, col) as stored where no centre was recorded (schema 1 rows).
    (-1, -1) for a centre off this grid."""
    cells = np.array(series.cells, dtype=np.int64).reshape(-1, 2)
    if series.xy is None or not len(cells):
        return cells
    xy = np.asarray(series.xy, dtype=np.float64)
    has = np.isfinite(xy).all(axis=1)
    if not has.any():
        return cells
    out = cells.copy()
    out[has] = grid.cells_of(xy[has, 0], xy[has, 1])
    return out


def set_map(
    fleet: Fleet, occupancy: I8, resolution: float, origin: tuple[float, float, float]
) -> Grid:
    """Adopt a map (ROS int8, row 0 at the bottom): the localizers' and the cleaning grid."""
    grid, points = map_cells(fleet, occupancy, resolution, origin)
    adopt_map(fleet, occupancy, resolution, origin, grid, points)
    return grid


def map_cells(
    fleet: Fleet, occupancy: I8, resolution: float, origin: tuple[float, float, float]
) -> tuple[Grid, F64 | None]:
    """The cleaning grid of a map and where each cell is driven through (None: the centres).
    Reads the fleet's options and docks only, so a worker thread may run it (the grid's
    placement search and the sweep points take ~80 ms on a factory map)."""
    opts = fleet.options
    grid = cleaning_grid(
        occupancy,
        resolution,
        origin,
        cell_size=opts.cell_size_m,
        robot_radius=opts.robot_radius_m,
        keepout=opts.keepout,
        align=opts.align_grid,
    )
    if opts.hug_margin_m <= 0:
        return grid, None
    points = sweep_points(
        grid,
        occupancy,
        resolution,
        origin,
        robot_radius=opts.robot_radius_m,
        margin=opts.hug_margin_m,
        avoid=[u.spec.dock[:2] for u in fleet.units.values()],
        keepout=opts.keepout,
        reach=opts.hug_reach_m,
    )
    return grid, points


def adopt_map(
    fleet: Fleet,
    occupancy: I8,
    resolution: float,
    origin: tuple[float, float, float],
    grid: Grid,
    points: F64 | None,
) -> None:
    """Make ``map_cells``' result the fleet's map and cleaning grid (on the event loop)."""
    fleet.occupancy = (np.asarray(occupancy, dtype=np.int8), float(resolution), origin)
    fleet.grid.grid = grid
    if points is not None:
        fleet.grid.set_points(points)


async def save_map(fleet: Fleet, path: str | None) -> dict[str, Any]:
    """Write the map as map_server YAML + PGM (``path``, or the store's directory) and record
    it in the store."""
    from controller.mapping.mapfiles import save_ros_map

    if fleet.occupancy is None:
        raise ValueError("no map yet: survey first")
    occ, res, origin = fleet.occupancy
    target = Path(path) if path is not None else fleet.store.state_dir / "maps" / "map.yaml"
    target.parent.mkdir(parents=True, exist_ok=True)
    # map_server images have row 0 at the top; the fleet keeps ROS grids with row 0 at the bottom.
    pgm = await asyncio.to_thread(save_ros_map, target, occ[::-1], res, origin)
    await fleet.store.save_map(
        "map", fleet.clock.wall(), yaml=target.read_text(), image=pgm.read_bytes(), path=target
    )
    return {"yaml": str(target), "pgm": str(pgm)}


async def load_stored_map(fleet: Fleet) -> bool:
    """Adopt the latest map in the store; False when there is none."""
    from controller.mapping.mapfiles import load_ros_map

    stored = await fleet.store.latest_map()
    if stored is None:
        return False
    if stored.yaml is not None and stored.image is not None:
        with tempfile.TemporaryDirectory() as d:
            y = Path(d) / "map.yaml"
            y.write_text(stored.yaml)
            image = next(
                (
                    line.split(":", 1)[1].strip()
                    for line in stored.yaml.splitlines()
                    if line.startswith("image:")
                ),
                "map.pgm",
            )
            (Path(d) / Path(image).name).write_bytes(stored.image)
            occ, res, origin = load_ros_map(y)
    elif stored.path is not None:
        occ, res, origin = load_ros_map(stored.path)
    else:
        return False
    set_map(fleet, occ[::-1].copy(), res, (origin[0], origin[1], origin[2]))
    return True


async def dry_run_plan(fleet: Fleet) -> dict[str, Any]:
    """The plan the fleet would follow now, without moving a wheel (the ``plan`` command)."""
    m = Mission(fleet, ("plan",))
    grid = fleet.grid.require()
    m.expected = await m.expected_dirt(fleet.clock.wall())
    units = [u for u in fleet.active_units() if u.state in (State.IDLE, State.CHARGING)]
    if not units:
        raise ValueError("no robot available to plan for")
    p = await m._plan(
        grid, m.expected, grid.free & ~_mask(grid, fleet.grid.nogo), units, tag="dry_run"
    )
    return p.to_json()
