"""Tests plans on floors nobody tuned for: random rooms, desks, shelves and pockets with starts
anywhere (tests/planner/floors.py), the regression corpus of the floors that failed, and the
office floor with a robot in a room corner."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings

from planner.dwell import DEFAULT_SPEED_M_S, PAPER_DWELL
from planner.partition import lower_bound, partition
from planner.plan import plan, plan_lower_bound
from tests.planner.floors import Floor, floors, office, warehouse

CORPUS = sorted((Path(__file__).parent / "corpus").glob("*.json"))
# The partition's estimate against its bound: what the partition promises on any floor.
PARTITION_OVER_BOUND = 1.10
# No robot below this share of the mean time while it could reach more.
STARVED = 0.5


def check_floor(f: Floor) -> None:
    grid, dirt = f.grid, f.dirt()
    step_s = grid.cell_size / DEFAULT_SPEED_M_S
    dwell = np.where(grid.free, PAPER_DWELL.dwell_seconds(dirt), 0.0)
    cost = np.where(grid.free, step_s + dwell, 0.0)
    part = partition(grid, list(f.starts), cost, speed_m_s=DEFAULT_SPEED_M_S)
    bound = lower_bound(grid, list(f.starts), cost, speed_m_s=DEFAULT_SPEED_M_S)
    assert part.makespan_s <= PARTITION_OVER_BOUND * bound, (f.name, part.times_s, bound)
    p = plan(grid, dirt, list(f.starts), turn_s=0.0)
    times = np.array([r.time_s for r in p.robots])
    if grid.n_free >= 4 * len(f.starts):  # every robot could reach more than a few cells
        assert times.min() >= STARVED * times.mean(), (f.name, times)
    # The plan's bound (the commute bound of planner.bounds over the per-component one) is
    # never below the per-component bound, and no plan beats it.
    old = plan_lower_bound(grid, list(f.starts), grid.free, dwell, step_s)
    assert old <= p.lower_bound_s + 1e-9, (f.name, old, p.lower_bound_s)
    assert p.makespan_s >= p.lower_bound_s - 1e-6


# Each example partitions and plans a floor of up to ~1,400 cells (about a second): ten
# distinct floors of every kind, the rest is the corpus's job (a failure found here goes there).
@settings(max_examples=10)
@given(floors())
def test_random_floors_give_every_robot_its_share(f: Floor) -> None:
    check_floor(f)


@pytest.mark.parametrize("path", CORPUS, ids=[p.stem for p in CORPUS])
def test_corpus_floors_give_every_robot_its_share(path: Path) -> None:
    check_floor(Floor.load(path))


def test_corpus_is_present() -> None:
    assert len(CORPUS) >= 5


def test_floor_files_round_trip_and_name_a_bad_file(tmp_path: Path) -> None:
    f = office()
    back = Floor.from_json(f.to_json())
    assert np.array_equal(back.free, f.free) and back.starts == f.starts
    bad = tmp_path / "bad.json"
    bad.write_text('{"name": "x"}')
    with pytest.raises(ValueError, match=r"bad\.json"):
        Floor.load(bad)


def test_office_robot_in_the_room_corner_pulls_its_weight() -> None:
    f = office()
    assert f.free[f.starts[-1]] and f.grid.n_free > 900
    p = plan(f.grid, f.dirt(), list(f.starts), turn_s=0.0)
    times = np.array([r.time_s for r in p.robots])
    # the robot in the NE corner is not left with its strip
    assert times[-1] >= 0.9 * times.mean()
    assert times.max() <= 1.10 * times.mean()
    assert p.makespan_s <= 1.10 * p.lower_bound_s


def test_warehouse_docks_along_one_wall_leave_no_robot_boxed_in() -> None:
    # 80 x 62 cells, 8 docks along the south wall: regions grown from the docks boxed one
    # robot in (6 % of the mean) until seeds spread over the floor were tried too.
    f = warehouse(80, 62, 8)
    grid = f.grid
    step_s = grid.cell_size / DEFAULT_SPEED_M_S
    cost = np.where(grid.free, step_s + PAPER_DWELL.dwell_seconds(f.dirt()), 0.0)
    part = partition(grid, list(f.starts), cost, speed_m_s=DEFAULT_SPEED_M_S)
    assert part.times_s.min() >= 0.9 * part.times_s.mean()
    assert part.makespan_s <= 1.10 * part.lower_bound_s


PLAN_CORPUS = sorted((Path(__file__).parent / "corpus" / "plan").glob("*.json"))
# The whole plan (partition + tours, turns free so the bound is true) against its bound.
PLAN_OVER_BOUND = 1.10
BALANCE = (0.5, 1.10)


@pytest.mark.parametrize("path", PLAN_CORPUS, ids=[p.stem for p in PLAN_CORPUS])
def test_whole_plan_on_corpus_floors_is_near_its_bound(path: Path) -> None:
    # Floors the random property found with tours 10-14 % over the bound (one-cell tendrils
    # and stubs the N-1 estimate ignored, walks left long by neighbour-list local search).
    f = Floor.load(path)
    p = plan(f.grid, f.dirt(), list(f.starts), turn_s=0.0)
    times = np.array([r.time_s for r in p.robots])
    assert p.makespan_s <= PLAN_OVER_BOUND * p.lower_bound_s, (f.name, times, p.lower_bound_s)
    assert BALANCE[0] * times.mean() <= times.min()
    assert times.max() <= BALANCE[1] * times.mean()


def test_plan_corpus_is_present() -> None:
    assert len(PLAN_CORPUS) >= 4


# Floors the random property found whose whole plan is still above 1.10 x the bound (shelf
# rows of one- and two-cell aisles with every robot starting in an alcove, a strip or a room
# below them; robots crowded in a room behind a door). Balanced, tours near LKH-3's on the same
# regions: what they spend over the bound is the commute out over the others' cells and the
# walk-backs, see docs/benchmarks.md §2. Every robot still gets its share there; the bound is
# the known miss, held strictly so a fix shows (then the floor moves to plan/).
PLAN_MISSES = sorted((Path(__file__).parent / "corpus" / "plan_misses").glob("*.json"))


@functools.cache
def _whole_plan(path: Path) -> tuple[float, np.ndarray]:
    f = Floor.load(path)
    p = plan(f.grid, f.dirt(), list(f.starts), turn_s=0.0)
    return p.makespan_s / p.lower_bound_s, np.array([r.time_s for r in p.robots])


@pytest.mark.parametrize("path", PLAN_MISSES, ids=[p.stem for p in PLAN_MISSES])
def test_known_misses_still_give_every_robot_its_share(path: Path) -> None:
    ratio, times = _whole_plan(path)
    assert times.min() >= STARVED * times.mean(), (path.stem, times)
    # the tours stay within a generous bound of the plan's bound even here
    assert ratio <= 1.6, (path.stem, ratio)


@pytest.mark.xfail(strict=True, reason="known misses of docs/benchmarks.md §2")
@pytest.mark.parametrize("path", PLAN_MISSES, ids=[p.stem for p in PLAN_MISSES])
def test_known_misses_of_the_whole_plan_bound(path: Path) -> None:
    ratio, _ = _whole_plan(path)
    assert ratio <= PLAN_OVER_BOUND, (path.stem, ratio)
