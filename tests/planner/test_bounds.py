"""Tests the commute bound of planner.bounds against exhaustive optima on tiny floors and against
the per-component bound it tightens (against plans on random floors: tests/planner/test_floors.py,
on the floors its property plans anyway)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.bounds import release_lower_bound
from planner.grid import Grid
from planner.plan import plan_lower_bound
from tests.planner.exact import exact_makespan, tiny_floor

Cell = tuple[int, int]


def _tiny(
    seed: int, n_robots: int, crowd: float
) -> tuple[Grid, list[Cell], np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    grid, comp, first, same = tiny_floor(rng, max_cols=5, blocked=0.25)
    free = grid.free
    starts: list[Cell] = [first]
    for _ in range(n_robots - 1):  # crowded: on the first start; else anywhere it can reach
        pick = same[int(rng.integers(len(same)))]
        starts.append(first if rng.random() < crowd else (int(pick[0]), int(pick[1])))  # type: ignore[arg-type]
    must = (comp == comp[first]) & (rng.random(free.shape) < 0.9)
    must[first] = True
    dwell = np.where(must, rng.choice([0.0, 1.0, 2.5], size=free.shape), 0.0)
    return grid, starts, must, dwell


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 3), st.sampled_from([0.0, 0.5, 1.0]))
def test_commute_bound_never_exceeds_the_true_optimum(seed: int, k: int, crowd: float) -> None:
    grid, starts, must, dwell = _tiny(seed, k, crowd)
    if must.sum() > 9:
        return
    step_s = 1.6
    old = plan_lower_bound(grid, starts, must, dwell, step_s)
    alone = release_lower_bound(grid, starts, must, dwell, step_s)
    both = release_lower_bound(grid, starts, must, dwell, step_s, old)
    best = exact_makespan(grid, starts, must, dwell, step_s)
    assert alone <= best + 1e-9 and both <= best + 1e-9, (alone, both, best)
    assert both >= old


def test_commute_bound_is_tighter_where_robots_crowd_behind_a_wall() -> None:
    # Two robots share the south-west cell, a third stands behind the pillar: the per-component
    # bounds give 3 moves, but the crowded pair cannot both find work next to them.
    grid = Grid.from_strings([".....", ".#..."])
    starts = [(1, 0), (1, 2), (1, 0)]
    must = grid.free.copy()
    dwell = np.zeros(grid.free.shape)
    old = plan_lower_bound(grid, starts, must, dwell, 1.0)
    new = release_lower_bound(grid, starts, must, dwell, 1.0, old)
    assert old == 3.0
    assert 3.3 <= new <= exact_makespan(grid, starts, must, dwell, 1.0) == 4.0


def test_commute_bound_keeps_the_callers_bound_on_a_network_too_big() -> None:
    grid = Grid.from_strings(["......"] * 4)
    must = grid.free.copy()
    dwell = np.zeros(grid.free.shape)
    assert release_lower_bound(grid, [(0, 0)] * 3, must, dwell, 1.0, 2.5, max_arcs=10) == 2.5
    assert release_lower_bound(grid, [(0, 0)] * 3, must, dwell, 1.0, 2.5) > 2.5
