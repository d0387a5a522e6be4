"""Tests the plan pipeline's covers, paths, times, bounds, JSON round trip, and re-planning."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.dwell import PAPER_DWELL, DwellTable
from planner.grid import Grid
from planner.plan import Plan, RobotPlan, plan, plan_remaining, replan
from planner.tour import path_turns
from tests.planner.exact import exact_makespan, tiny_floor


@st.composite
def instances(draw: st.DrawFn) -> tuple[Grid, list[tuple[int, int]], np.ndarray]:
    rows = draw(st.integers(2, 12))
    cols = draw(st.integers(2, 12))
    seed = draw(st.integers(0, 2**31 - 1))
    density = draw(st.sampled_from([0.0, 0.2, 0.35]))
    rng = np.random.default_rng(seed)
    free = rng.random((rows, cols)) >= density
    if draw(st.booleans()):
        free = np.kron(free, np.ones((2, 2), dtype=bool))  # an upsampled map, like MovingAI's
    if not free.any():
        free[0, 0] = True
    grid = Grid(free)
    cells = grid.free_cells()
    k = draw(st.integers(1, min(4, len(cells))))
    picks = rng.choice(len(cells), size=k, replace=False)
    starts = [(int(cells[i, 0]), int(cells[i, 1])) for i in picks]
    dirt = rng.gamma(0.6, 25.0, size=free.shape)
    return grid, starts, dirt


def check_plan(grid: Grid, starts: list[tuple[int, int]], dirt: np.ndarray, p: Plan) -> None:
    must = np.zeros(grid.free.shape, dtype=bool)
    for rp, s in zip(p.robots, starts, strict=True):
        assert rp.start == s
        assert rp.path[0] == s
        for a, b in zip(rp.path, rp.path[1:], strict=False):
            assert abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1
        for c in rp.path:
            assert grid.free[c]
        on_path = set(rp.path)
        for c in rp.region:
            assert c in on_path
            assert not must[c]
            must[c] = True
        dwell = PAPER_DWELL.dwell_seconds(dirt)
        assert sum(rp.dwell_s) == pytest.approx(sum(float(dwell[c]) for c in rp.region))
        assert rp.turns == path_turns(rp.path)
        assert rp.time_s == pytest.approx(
            rp.moves * p.step_s + rp.turns * p.turn_s + sum(rp.dwell_s)
        )
        assert rp.distance_m == pytest.approx(rp.moves * grid.cell_size)
    comp = grid.components()
    reachable = np.isin(comp, [int(comp[s]) for s in starts]) & grid.free
    assert np.array_equal(must, reachable)
    assert sum(len(u) for u in p.unreachable) == int((grid.free & ~reachable).sum())
    assert p.makespan_s >= p.lower_bound_s - 1e-9


@given(instances())
def test_plan_covers_every_cell_with_valid_paths(inst) -> None:  # type: ignore[no-untyped-def]
    grid, starts, dirt = inst
    check_plan(grid, starts, dirt, plan(grid, dirt, starts))


@given(instances())
def test_paper_plan_covers_every_cell_with_valid_paths(inst) -> None:  # type: ignore[no-untyped-def]
    grid, starts, dirt = inst
    check_plan(grid, starts, dirt, plan(grid, dirt, starts, method="paper"))


@settings(max_examples=30)  # every turn cost on ten floors at least; the checks of check_plan
@given(instances(), st.sampled_from([0.0, 0.4, 1.5]))
def test_plan_with_a_turn_cost_covers_every_cell(inst, turn_s: float) -> None:  # type: ignore[no-untyped-def]
    grid, starts, dirt = inst
    p = plan(grid, dirt, starts, turn_s=turn_s)
    assert p.turn_s == turn_s
    check_plan(grid, starts, dirt, p)  # the lower bound counts no turns: still a bound


def test_a_turn_cost_is_in_every_time_and_never_worsens_the_turn_blind_split() -> None:
    # Two robots at the two ends of a 4-row room. With turns free a robot's time is its
    # moves; with a cost, its turns count too, and the overhead pass keeps a split only if
    # it beats the turn-blind one paying for its turns.
    grid = Grid(np.ones((4, 16), dtype=bool))
    dirt = np.zeros((4, 16))
    free = plan(grid, dirt, [(0, 0), (3, 15)])
    costly = plan(grid, dirt, [(0, 0), (3, 15)], turn_s=1.0)
    for p in (free, costly):
        assert sum(len(r.region) for r in p.robots) == 64
    assert free.makespan_s == pytest.approx(max(r.moves for r in free.robots) * free.step_s)
    # Every robot's time now includes its turns, and the makespan is no worse than keeping
    # the turn-blind partition and paying for its turns.
    blind = max(r.moves * free.step_s + r.turns * 1.0 for r in free.robots)
    assert costly.makespan_s <= blind + 1e-9
    assert all(r.time_s > r.moves * costly.step_s for r in costly.robots if r.turns)


@settings(max_examples=30)
@given(instances(), st.sampled_from([0.0, 0.7]))
def test_plan_json_round_trips(inst, turn_s: float) -> None:  # type: ignore[no-untyped-def]
    grid, starts, dirt = inst
    p = plan(grid, dirt, starts, names=[f"r{i}" for i in range(len(starts))], turn_s=turn_s)
    d = json.loads(json.dumps(p.to_json()))
    assert Plan.from_json(d) == p
    assert d["grid"]["free"] == grid.to_strings()
    assert [r["start"] for r in d["robots"]] == [list(s) for s in starts]
    assert d["makespan_s"] == p.makespan_s


# Two plans per example: fewer examples than the cover properties, whose plans differ in more
# ways (a nondeterminism shows on most floors: set or dict order, unseeded ties).
@settings(max_examples=15)
@given(instances())
def test_plan_is_deterministic_for_a_seed(inst) -> None:  # type: ignore[no-untyped-def]
    grid, starts, dirt = inst
    assert plan(grid, dirt, starts, seed=5) == plan(grid, dirt, starts, seed=5)


def test_open_room_plan_meets_the_bound_closely() -> None:
    grid = Grid(np.ones((16, 16), dtype=bool))
    dirt = np.random.default_rng(0).gamma(0.6, 25.0, size=(16, 16))
    p = plan(grid, dirt, [(0, 0), (15, 15), (0, 15)])
    assert p.makespan_s <= 1.05 * p.lower_bound_s
    assert p.balance()["max_over_mean"] <= 1.05


def test_dirtier_cells_dwell_longer() -> None:
    grid = Grid(np.ones((2, 3), dtype=bool))
    dirt = np.array([[0.0, 30.0, 70.0], [0.0, 14.0, 0.0]])
    p = plan(grid, dirt, [(0, 0)])
    dwell = {c: d for c, d in zip(p.robots[0].path, p.robots[0].dwell_s, strict=True) if d}
    assert dwell == {(0, 1): 1.5, (0, 2): 3.0, (1, 1): 1.0}


def test_custom_dwell_table_and_speed() -> None:
    grid = Grid(np.ones((1, 4), dtype=bool))
    p = plan(
        grid,
        np.full((1, 4), 5.0),
        [(0, 0)],
        dwell_table=DwellTable((1.0,), (0.0, 2.0)),
        speed_m_s=0.4,
    )
    assert p.robots[0].time_s == pytest.approx(3 * 1.0 + 4 * 2.0)


def test_plan_remaining_skips_done_cells_and_replan_drops_the_failed_robot() -> None:
    grid = Grid(np.ones((6, 8), dtype=bool))
    dirt = np.random.default_rng(1).gamma(0.6, 25.0, size=(6, 8))
    full = plan(grid, dirt, [(0, 0), (5, 7), (0, 7)], names=["a", "b", "c"])
    done = np.zeros((6, 8), dtype=bool)
    done[:, :3] = True
    again = replan(full, dirt, done, {"a": (0, 2), "b": (5, 7), "c": (0, 7)}, failed=["c"])
    assert [r.name for r in again.robots] == ["a", "b"]
    cleaned = {c for r in again.robots for c in r.region}
    assert cleaned == {(r, c) for r in range(6) for c in range(3, 8)}
    assert again.makespan_s >= again.lower_bound_s
    turning = plan(grid, dirt, [(0, 0), (5, 7)], names=["a", "b"], turn_s=0.6)
    assert replan(turning, dirt, done, {"a": (0, 2), "b": (5, 7)}).turn_s == 0.6
    only = plan_remaining(grid, dirt, ~done, [(0, 0)])
    assert only.robots[0].path[0] == (0, 0)
    assert all(
        d == 0 for c, d in zip(only.robots[0].path, only.robots[0].dwell_s, strict=True) if done[c]
    )


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"expected_dirt": np.zeros((2, 2))}, "expected_dirt"),
        ({"expected_dirt": -np.ones((3, 3))}, "expected_dirt"),
        ({"names": ["a", "b"]}, "names"),
        ({"method": "fancy"}, "method"),
        ({"speed_m_s": -1.0}, "speed_m_s"),
        ({"turn_s": -0.5}, "turn_s"),
        ({"turn_s": float("nan")}, "turn_s"),
        ({"starts": [(1, 1)]}, "starts"),
    ],
)
def test_bad_arguments_raise_value_error_naming_them(kwargs: dict, word: str) -> None:  # type: ignore[type-arg]
    grid = Grid.from_strings(["...", ".#.", "..."])
    args: dict = {"expected_dirt": np.zeros((3, 3)), "starts": [(0, 0)]}  # type: ignore[type-arg]
    args.update(kwargs)
    with pytest.raises(ValueError, match=word):
        plan(grid, **args)


@given(st.integers(0, 2**31 - 1), st.sampled_from(["open", "maze", "remaining"]))
def test_lower_bound_never_exceeds_the_true_optimum(seed: int, kind: str) -> None:
    from planner.plan import plan_lower_bound

    rng = np.random.default_rng(seed)
    grid, comp, first, same = tiny_floor(rng, max_cols=4, blocked=0.0 if kind == "open" else 0.3)
    free = grid.free
    starts = [first]
    if len(same) > 1 and rng.random() < 0.6:
        starts.append(tuple(int(v) for v in same[int(rng.integers(len(same)))]))
    must = comp == comp[first]
    if kind == "remaining":
        must &= rng.random(free.shape) < 0.6
    if must.sum() > 10:
        return
    dwell = np.where(must, rng.choice([0.0, 1.0, 2.5], size=free.shape), 0.0)
    step_s = 1.6
    bound = plan_lower_bound(grid, starts, must, dwell, step_s)
    assert bound <= exact_makespan(grid, starts, must, dwell, step_s) + 1e-9


def test_lower_bound_counts_the_way_back_from_dead_ends() -> None:
    from planner.plan import plan_lower_bound

    # A comb: the spine row and three one-cell teeth. One robot at the left end must step
    # back out of two teeth (its path ends in the third): 9 cells, 8 + 2 moves at best.
    grid = Grid.from_strings(["......", "#.#.#."])
    must = grid.free.copy()
    dwell = np.zeros(grid.free.shape)
    bound = plan_lower_bound(grid, [(0, 0)], must, dwell, 1.0)
    assert bound == exact_makespan(grid, [(0, 0)], must, dwell, 1.0) == 10.0


def _hand_plan(grid: Grid, shares: list[tuple[tuple[int, int], list[tuple[int, int]]]]) -> Plan:
    """A plan of the given (start, path) shares, every path cell after the start its region,
    no dwell, the default speed (times are moves x step)."""
    step = Plan(grid=grid, speed_m_s=0.4, robots=(), lower_bound_s=0.0).step_s
    robots = []
    for i, (start, path) in enumerate(shares):
        full = [start, *path]
        robots.append(
            RobotPlan(
                name=f"r{i}",
                start=start,
                entry=path[0] if path else None,
                region=tuple(path),
                path=tuple(full),
                dwell_s=tuple(0.0 for _ in full),
                time_s=step * (len(full) - 1),
                estimate_s=step * (len(full) - 1),
                distance_m=grid.cell_size * (len(full) - 1),
                turns=0,
            )
        )
    return Plan(grid=grid, speed_m_s=0.4, robots=tuple(robots), lower_bound_s=0.0)


def test_the_balance_counts_the_robots_that_could_usefully_take_work() -> None:
    # A corridor of 12 cells: r0 at its west end, r1 at its east end.
    grid = Grid(np.ones((1, 12), dtype=bool))
    west = [(0, c) for c in range(1, 5)]
    # r1 idles 7 steps from the nearest of r0's 4 cells: it cannot finish one before r0
    # finishes all, so it does not count, and the plan reads balanced.
    p = _hand_plan(grid, [((0, 0), west), ((0, 11), [])])
    assert p.working() == (0,)
    assert p.balance()["robots"] == 1 and p.balance()["max_over_mean"] == 1.0
    # Ten cells for r0: r1 could reach the far ones in 2 steps, so it counts and the plan reads
    # as the imbalance it is.
    west10 = [(0, c) for c in range(1, 11)]
    p = _hand_plan(grid, [((0, 0), west10), ((0, 11), [])])
    assert p.working() == (0, 1)
    assert p.balance()["max_over_mean"] == pytest.approx(2.0)
    assert p.balance()["min_over_mean"] == 0.0
    # One cell left, three robots next to it: one of them cleans it, no cell to spare.
    p = _hand_plan(grid, [((0, 4), [(0, 5)]), ((0, 6), []), ((0, 3), [])])
    assert p.working() == (0,)
    # Three cells held by one robot, two idle ones beside them: the two cells to spare go to
    # the idle robots able to start soonest, both count.
    p = _hand_plan(grid, [((0, 2), [(0, 3), (0, 4), (0, 5)]), ((0, 6), []), ((0, 9), [])])
    assert p.working() == (0, 1)  # r2 is 4 steps from (0, 5): not before r0's 3


def test_a_replan_of_the_last_cells_reads_balanced() -> None:
    grid = Grid(np.ones((6, 8), dtype=bool))
    dirt = np.random.default_rng(1).gamma(0.6, 25.0, size=(6, 8))
    left = np.zeros((6, 8), dtype=bool)
    left[2, 3] = True
    p = plan_remaining(grid, dirt, left, [(0, 0), (5, 7), (2, 4)])
    assert sum(bool(r.region) for r in p.robots) == 1
    b = p.balance()
    assert b["robots"] == 1 and b["max_over_mean"] == b["min_over_mean"] == 1.0
    # A full plan: every robot holds work and counts.
    full = plan(grid, dirt, [(0, 0), (5, 7), (2, 4)])
    assert full.balance()["robots"] == 3
