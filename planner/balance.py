"""Measures how even a plan's robot times are, over the robots that can usefully take work
(the rule is :func:`working`'s; docs/plan-schema.md gives the keys)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from planner.grid import Grid

Cell = tuple[int, int]


class RobotPlan(Protocol):
    """What the balance reads of a robot's share (planner.plan.RobotPlan)."""

    @property
    def start(self) -> Cell: ...
    @property
    def region(self) -> tuple[Cell, ...]: ...
    @property
    def path(self) -> tuple[Cell, ...]: ...
    @property
    def dwell_s(self) -> tuple[float, ...]: ...
    @property
    def time_s(self) -> float: ...


def balance(grid: Grid, robots: Sequence[RobotPlan], step_s: float) -> dict[str, float]:
    """max/mean and min/mean of the times of the robots :func:`working` counts, their min,
    mean and max, and how many they are."""
    counted = working(grid, robots, step_s)
    times = np.array([robots[i].time_s for i in counted], dtype=np.float64)
    mean = float(times.mean()) if len(times) else 0.0
    return {
        "max_over_mean": float(times.max()) / mean if mean > 0 else 1.0,
        "min_over_mean": float(times.min()) / mean if mean > 0 else 1.0,
        "min_s": float(times.min()) if len(times) else 0.0,
        "mean_s": mean,
        "max_s": float(times.max()) if len(times) else 0.0,
        "robots": len(counted),
    }


def working(grid: Grid, robots: Sequence[RobotPlan], step_s: float) -> tuple[int, ...]:
    """The robots (indices) the balance counts: every robot with a region, and an idle one
    only where it could usefully take work, which needs both

    * a cell to spare: at most as many robots can work as there are cells, so with c cells
      and h robots holding them, at most c - h idle ones count; and
    * time: it could reach and clean the plan's nearest cell (its walk there, ``step_s`` a
      move, plus that cell's dwell) before the makespan. One that cannot would only lengthen
      the plan by taking any work, however light its load looks.

    Among idle robots that qualify, those that could start soonest count first. (A replan of
    the one or two cells left over gives them to the nearest robot: the others idle, rightly,
    and the balance over every robot would read 1.5-6.)"""
    holders = [i for i, r in enumerate(robots) if r.region]
    idle = [i for i, r in enumerate(robots) if not r.region]
    spare = sum(len(r.region) for r in robots) - len(holders)
    if not holders:
        return tuple(range(len(robots)))
    if not idle or spare <= 0:
        return tuple(holders)
    mask = np.zeros((grid.rows, grid.cols), dtype=bool)
    dwell = np.zeros((grid.rows, grid.cols))
    for r in robots:
        if r.region:
            cells = np.asarray(r.region, dtype=np.int64)
            mask[cells[:, 0], cells[:, 1]] = True
        for c, d in zip(r.path, r.dwell_s, strict=True):
            if d:
                dwell[c] = d
    makespan = max(r.time_s for r in robots)
    ready = []
    for i in idle:
        steps = grid.bfs(robots[i].start)
        reach = mask & (steps >= 0)
        if reach.any():
            first = float((step_s * steps[reach] + dwell[reach]).min())
            if first < makespan:
                ready.append((first, i))
    ready.sort()
    return tuple(sorted(holders + [i for _, i in ready[:spare]]))
