"""Builds the dirt model from the store and its expectation at the cleaning time, and makes the
plans from it in a worker process (the event loop keeps its rhythm; the stall is measured
and reported)."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from controller.fleet.events import FleetEvent
from controller.fleet.fleet_map import strips_again
from controller.fleet.unit import RobotUnit
from controller.mission.context import F64, MissionContext, Phase, cell_mask, log
from controller.mission.history import model_of_history
from controller.mission.night import wait_for_dirt
from controller.mission.resume import cleaned_since
from controller.runtime.lagprobe import LagProbe
from controller.runtime.planwork import off_loop
from planner.dirt import DirtModel
from planner.grid import Grid
from planner.plan import Plan, plan_remaining


async def dirt_model(m: MissionContext) -> DirtModel:
    """The dirt model from every observation in the store (the fleet's whole memory)."""
    grid = m.fleet.grid.require()
    series = await m.fleet.store.dirt_history()
    # Off the loop: re-filing a store's readings by area is ~3 us a reading (0.7 s for
    # 200,000, a few months of cleans), and a loop that stalls that long lets every
    # robot's 15 ms stream go stale.
    return await off_loop(model_of_history, grid, series, m.fleet.options.dirt_session_gap_s)


async def expected_dirt(m: MissionContext, at: float) -> F64:
    model = await dirt_model(m)
    m.model = model
    latest = np.nanmax(model.last_t) if np.isfinite(model.last_t).any() else at
    t = max(at, float(latest))
    try:
        exp = model.posterior_expected(t)
    except ValueError:
        exp = model.expected(t)  # too little data for an empirical prior
    grid = m.fleet.grid.require()
    known = np.isfinite(exp) & grid.free
    # A cell never passed over gets the fleet's typical dirt, not zero: unknown is not clean.
    fill = float(np.median(exp[known])) if known.any() else 0.0
    out: F64 = np.where(np.isfinite(exp), exp, fill)
    return np.where(grid.free, out, 0.0)


async def plan_cells(
    m: MissionContext,
    grid: Grid,
    dirt: F64,
    remaining: npt.NDArray[np.bool_],
    units: Sequence[RobotUnit],
    tag: str,
    method: str | None = None,
) -> Plan:
    f = m.fleet
    starts = [m.current_cell(u) for u in units]
    names = [u.name for u in units]
    await m.restore_turn_cost(grid.cell_size)
    # Edge passes clean; a survey pass only reads the dirt.
    edges = f.options.edge_passes and tag != "survey"
    again = await asyncio.to_thread(strips_again, f, grid) if edges else None
    if edges:
        m.strips = again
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
            turn_s=m.turn_cost.seconds,
            edges=edges,
            again=again,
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
    m.stats.plans.append(info)
    log.info("planned", **info)
    f.publish({"event": FleetEvent.PLAN, **info})
    return result


async def make_plan(m: MissionContext) -> Plan:
    f = m.fleet
    m.enter(Phase.PLAN)
    grid = f.grid.require()
    if f.options.wait_before_clean_s > 0 and m.resume is None:
        # The fleet charges while dirt builds up; the plan is for the dirt at clean time.
        # (A resumed clean was due when its process died: it does not wait again.)
        await wait_for_dirt(m, f.options.wait_before_clean_s)
    # The store keeps calendar time: the expectation is for the calendar time of the clean.
    m.expected = await expected_dirt(m, f.clock.wall())
    units = await m.available_units()
    if not units:
        raise RuntimeError("no robot available to plan for")
    usable = grid.free & ~cell_mask(grid, f.grid.nogo)
    if m.resume is not None:
        m.already_done = await cleaned_since(f.store, grid, m.resume.since_t)
        m.already_done &= {(int(r), int(c)) for r, c in np.argwhere(usable)}
        usable &= ~cell_mask(grid, m.already_done)
        log.info(
            "mission_resumed",
            mission=m.name,
            resumes=m.resume.mission_id,
            since_t=m.resume.since_t,
            cells_already_done=len(m.already_done),
            cells_to_plan=int(usable.sum()),
        )
        if not usable.any():
            # Everything was cleaned before the crash: nothing to plan, nothing to drive.
            m.plan = Plan(grid, f.options.clean_speed_m_s, (), 0.0)
            m.target = set()
            return m.plan
    m.plan = await plan_cells(m, grid, m.expected, usable, units, tag="clean")
    reach = np.zeros_like(usable)
    for r in m.plan.robots:
        for c in r.region:
            reach[c] = True
    m.target = {(int(r), int(c)) for r, c in np.argwhere(reach)}
    return m.plan
