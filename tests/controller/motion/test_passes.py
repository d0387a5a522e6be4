"""Tests motion's dwell as a slow pass, corners round obstacles, bump recovery, limits, and
reservations."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.motion.cells import steps_from
from controller.motion.follower import CellPathFollower, Phase
from controller.motion.pursuit import MotionLimits, WheelSpeeds
from controller.motion.reservations import CellReservations
from oi.odometry import Pose2D
from planner.grid import Grid
from tests.controller.motion.test_follower import CELL, GEOM, RATE_HZ, Unicycle, centre

DT = 1.0 / RATE_HZ
ROBOT_R = 0.17


def cell_at(x: float, y: float) -> tuple[int, int]:
    return int(-y // CELL), int(x // CELL)


def drive(
    f: CellPathFollower,
    body: Unicycle,
    seconds: float,
    blocked: Callable[[float, float], bool] | None = None,
) -> dict[str, object]:
    """Run one follower on a unicycle; ``blocked(x, y)`` is an obstacle the follower does not
    know about: a move into it is refused and presses the bumper, and the loop backs off as
    the agent does (halt, then 0.4 s in reverse)."""
    t = 0.0
    v_log: list[float] = []
    w_log: list[float] = []
    in_cell: dict[tuple[int, int], float] = {}
    poses: list[Pose2D] = []
    done: list[tuple[int, int]] = []
    skipped: list[tuple[int, int]] = []
    bumps = 0
    back_until = -1.0
    for _ in range(int(seconds * RATE_HZ)):
        if t < back_until:
            f.halt()
            vl = vr = -100
        else:
            out = f.update(body.pose, t)
            done += out.cells_done
            skipped += out.cells_skipped
            vl, vr = out.wheels.left_mm_s, out.wheels.right_mm_s
            v_log.append((vl + vr) / 2000.0)
            w_log.append((vr - vl) / 1000.0 / body.b)
        before = (body.x, body.y, body.th)
        body.step(WheelSpeeds(vl, vr), DT)
        if blocked is not None and blocked(body.x, body.y):
            body.x, body.y = before[0], before[1]
            if t >= back_until:
                bumps += 1
                f.halt()
                back_until = t + 0.4
        here = cell_at(body.x, body.y)
        in_cell[here] = in_cell.get(here, 0.0) + DT
        poses.append(body.pose)
        t += DT
        if f.phase is Phase.DONE:
            break
    return {
        "v": np.array(v_log),
        "w": np.array(w_log),
        "in_cell": in_cell,
        "poses": poses,
        "done": done,
        "skipped": skipped,
        "bumps": bumps,
        "t": t,
    }


# --- dwell as a slow pass -------------------------------------------------------------------


@settings(max_examples=20)
@given(
    dwell=st.lists(
        st.sampled_from([0.0, 0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]), min_size=6, max_size=10
    ),
    heading=st.floats(-math.pi, math.pi),
)
def test_dwell_cells_take_transit_plus_dwell_without_stopping(
    dwell: list[float], heading: float
) -> None:
    cells = [(5, c) for c in range(len(dwell))]
    f = CellPathFollower("a", steps_from(cells, dwell), GEOM)
    body = Unicycle(Pose2D(*centre(*cells[0]), theta=heading))
    log = drive(f, body, 20.0 + 6.0 * len(cells))
    assert f.phase is Phase.DONE and log["done"] == cells
    transit = CELL / f.limits.max_speed
    in_cell = log["in_cell"]
    assert isinstance(in_cell, dict)
    for k in range(1, len(cells) - 1):  # the first starts, the last ends, in the middle
        assert in_cell[cells[k]] >= transit + dwell[k] - 0.1, (k, in_cell)
    # The slowest pass (3 s) is above the minimum speed: between the first turn on the spot
    # and the last cell the robot never stands still.
    v = log["v"]
    assert isinstance(v, np.ndarray)
    moving = np.flatnonzero(v > 0.01)
    last_centre = centre(*cells[-2])
    k_end = next(
        i
        for i, p in enumerate(log["poses"])
        if p.x >= last_centre[0]  # type: ignore[attr-defined]
    )
    assert (v[moving[0] : k_end] > 0.01).all()


def test_slow_pass_speed_and_its_minimum() -> None:
    f = CellPathFollower("a", steps_from([(0, 0), (0, 1)]), GEOM)
    assert f.pass_speed(0.0) == pytest.approx(0.25)
    assert f.pass_speed(2.4) == pytest.approx(0.4 / (1.6 + 2.4))
    with pytest.raises(ValueError, match="dwell_s"):
        f.pass_speed(-1.0)
    with pytest.raises(ValueError, match="min_pass_speed"):
        CellPathFollower("a", steps_from([(0, 0)]), GEOM, min_pass_speed=0.3)
    with pytest.raises(ValueError, match="max_recoveries"):
        CellPathFollower("a", steps_from([(0, 0)]), GEOM, max_recoveries=0)


def test_a_dwell_too_long_for_a_slow_pass_stands_for_the_rest() -> None:
    cells = [(0, c) for c in range(5)]
    dwell = [0.0, 0.0, 10.0, 0.0, 0.0]  # 0.4 m at 0.05 m/s is 8 s: 3.6 s short
    f = CellPathFollower("a", steps_from(cells, dwell), GEOM)
    log = drive(f, Unicycle(Pose2D(*centre(0, 0))), 60.0)
    assert f.phase is Phase.DONE and log["done"] == cells
    in_cell = log["in_cell"]
    assert isinstance(in_cell, dict)
    assert in_cell[(0, 2)] >= CELL / 0.25 + 10.0 - 0.1


def test_last_cell_dwell_ends_with_a_stop_that_makes_up_the_time() -> None:
    cells = [(0, c) for c in range(4)]
    f = CellPathFollower("a", steps_from(cells, [0.0, 0.0, 0.0, 2.0]), GEOM)
    log = drive(f, Unicycle(Pose2D(*centre(0, 0))), 40.0)
    assert f.phase is Phase.DONE
    end = centre(0, 3)
    p = log["poses"][-1]  # type: ignore[index]
    assert math.hypot(p.x - end[0], p.y - end[1]) <= f.arrive_tol_m + 0.02
    in_cell = log["in_cell"]
    assert isinstance(in_cell, dict)
    # Half the cell driven in, stopped at its centre: half the transit plus the dwell.
    assert in_cell[(0, 3)] >= 0.5 * CELL / 0.25 + 2.0 - 0.1


# --- limits ---------------------------------------------------------------------------------


@settings(max_examples=20)
@given(
    turns=st.lists(st.sampled_from("NESW"), min_size=2, max_size=10),
    dwell=st.lists(st.sampled_from([0.0, 1.0, 3.0, 9.0]), min_size=11, max_size=11),
    heading=st.floats(-math.pi, math.pi),
    max_speed=st.sampled_from([0.2, 0.25, 0.35]),
)
def test_speed_turn_rate_and_acceleration_limits_always_hold(
    turns: list[str], dwell: list[float], heading: float, max_speed: float
) -> None:
    step = {"N": (-1, 0), "S": (1, 0), "E": (0, 1), "W": (0, -1)}
    cells = [(20, 20)]
    for d in turns:
        cells.append((cells[-1][0] + step[d][0], cells[-1][1] + step[d][1]))
    limits = MotionLimits(max_speed=max_speed, max_accel=0.5)
    g = Grid(np.ones((40, 40), dtype=bool))
    f = CellPathFollower(
        "a", steps_from(cells, dwell[: len(cells)]), GEOM, limits=limits, neighbors=g.neighbors
    )
    log = drive(f, Unicycle(Pose2D(*centre(*cells[0]), theta=heading)), 30.0 + 12.0 * len(cells))
    assert f.phase is Phase.DONE
    v, w = log["v"], log["w"]
    assert isinstance(v, np.ndarray) and isinstance(w, np.ndarray)
    assert np.abs(v).max() <= max_speed + 1e-3
    # Whole mm/s per wheel: 1 mm/s of rounding is 0.02 m/s^2 at 20 Hz.
    assert (np.abs(np.diff(v)) * RATE_HZ).max() <= limits.max_accel + 0.03
    assert np.abs(w).max() <= limits.max_turn_rate + 0.01


# --- corners round obstacles ----------------------------------------------------------------


def _machine_gap(poses: list[Pose2D]) -> float:
    """Least distance from the robot's centre to a machine filling cells rows 0-2, cols 0-2
    (x 0..1.2 m, y -1.2..0 m)."""
    gap = math.inf
    for p in poses:
        dx = max(0.0 - p.x, 0.0, p.x - 1.2)
        dy = max(-1.2 - p.y, 0.0, p.y - 0.0)
        gap = min(gap, math.hypot(dx, dy))
    return gap


@pytest.mark.parametrize("knows_the_floor", [True, False])
def test_corner_round_a_machine_is_not_cut(knows_the_floor: bool) -> None:
    free = np.ones((7, 7), dtype=bool)
    free[0:3, 0:3] = False
    g = Grid(free)
    # Along the machine's south side, then north along its east side.
    cells = [(3, 0), (3, 1), (3, 2), (3, 3), (2, 3), (1, 3), (0, 3)]
    f = CellPathFollower(
        "a", steps_from(cells), GEOM, neighbors=g.neighbors if knows_the_floor else None
    )
    log = drive(f, Unicycle(Pose2D(*centre(3, 0))), 60.0)
    assert f.phase is Phase.DONE and log["done"] == cells
    gap = _machine_gap(log["poses"])  # type: ignore[arg-type]
    # On the straights the robot keeps the 0.2 m of a cell centre beside the machine; at the
    # corner pure pursuit's cut eats 1 cm of the 3 cm a Create 2 (r = 0.17 m) has to spare
    # (plus whatever localization is off by).
    if knows_the_floor:
        assert gap >= 0.2 - 0.003, gap
    else:
        assert gap < 0.2 - 0.005, gap


def test_corner_in_open_floor_is_driven_round_without_stopping() -> None:
    g = Grid(np.ones((7, 7), dtype=bool))
    cells = [(3, 0), (3, 1), (3, 2), (3, 3), (2, 3), (1, 3), (0, 3)]
    f = CellPathFollower("a", steps_from(cells), GEOM, neighbors=g.neighbors)
    log = drive(f, Unicycle(Pose2D(*centre(3, 0))), 60.0)
    assert f.phase is Phase.DONE
    v = log["v"]
    assert isinstance(v, np.ndarray)
    cruise = np.flatnonzero(v >= 0.24)
    assert v[cruise[0] : cruise[-1]].min() > 0.05  # slows for the turn, never stops


@pytest.mark.parametrize("dwell", [1.0, 2.0])
def test_a_dwell_cell_at_a_turn_is_cleaned_at_its_centre(dwell: float) -> None:
    # Pure pursuit cuts a free corner through its inside quarter; a dirty corner cell gets the
    # robot on its centre (where it stands and turns), a clean one is still driven round.
    g = Grid(np.ones((4, 4), dtype=bool))
    cells = [(3, 0), (3, 1), (3, 2), (2, 2), (1, 2), (0, 2)]
    closest = {}
    for d in (0.0, dwell):
        f = CellPathFollower(
            "a", steps_from(cells, [0, 0, d, 0, 0, 0]), GEOM, neighbors=g.neighbors
        )
        log = drive(f, Unicycle(Pose2D(*centre(3, 0))), 60.0)
        assert f.phase is Phase.DONE
        poses = log["poses"]
        assert isinstance(poses, list)
        cx, cy = centre(3, 2)
        closest[d] = min(math.hypot(p.x - cx, p.y - cy) for p in poses)
        in_cell = log["in_cell"]
        assert isinstance(in_cell, dict)
        if d > 0:
            assert in_cell[(3, 2)] >= d + CELL / f.limits.max_speed - 0.1
    assert closest[dwell] <= 0.05 < closest[0.0]


# --- bump recovery --------------------------------------------------------------------------


def test_an_unmapped_obstacle_is_given_up_after_a_few_bumps() -> None:
    g = Grid(np.ones((3, 9), dtype=bool))
    ox, oy = centre(1, 4)

    def post(x: float, y: float) -> bool:  # a post the map does not show, in cell (1, 4)
        return math.hypot(x - ox, y - oy) < ROBOT_R + 0.1

    cells = [(1, c) for c in range(9)]
    f = CellPathFollower("a", steps_from(cells), GEOM, neighbors=g.neighbors)
    log = drive(f, Unicycle(Pose2D(*centre(1, 0))), 120.0, blocked=post)
    assert f.phase is Phase.DONE
    assert log["skipped"] == [(1, 4)]
    # The first bump and one per straight retry, then it goes round.
    assert int(log["bumps"]) == f.max_recoveries + 1  # type: ignore[call-overload]
    done = log["done"]
    assert isinstance(done, list)
    assert done[-1] == (1, 8) and (1, 4) not in done
    assert set(cells) - {(1, 4)} <= set(done)


def test_after_a_bump_the_robot_heads_straight_for_its_cell() -> None:
    # A box the map does not show sticks into the corridor just beyond the corner: pure
    # pursuit's arc clips it, the straight line from a standstill does not.
    g = Grid(np.ones((6, 6), dtype=bool))
    cells = [(4, 0), (4, 1), (4, 2), (3, 2), (2, 2), (1, 2)]
    bx, by = centre(3, 1)

    def box(x: float, y: float) -> bool:
        return abs(x - (bx + 0.05)) < 0.1 + ROBOT_R and abs(y - by) < 0.1 + ROBOT_R - 0.08

    f = CellPathFollower("a", steps_from(cells), GEOM, neighbors=g.neighbors)
    log = drive(f, Unicycle(Pose2D(*centre(4, 0))), 60.0, blocked=box)
    assert f.phase is Phase.DONE
    assert log["skipped"] == []
    assert int(log["bumps"]) < f.max_recoveries  # type: ignore[call-overload]


class _OffsetUnicycle(Unicycle):
    """A body whose pose estimate is ``off`` metres to its right: it drives ``off`` to the
    left of the line it means to follow (odometry that has drifted)."""

    off = 0.12

    @property
    def pose(self) -> Pose2D:
        return Pose2D(self.x, self.y - self.off, self.th)


def test_pushing_into_an_unmapped_edge_gives_cells_up_once_and_finishes() -> None:
    # A machine edge the map does not show juts into the lane above cell (1, 2); the pose is
    # 12 cm off towards it, so every way to (1, 2) and to the cell round it above hits it.
    g = Grid(np.ones((3, 6), dtype=bool))
    cx, cy = centre(1, 0)
    ex0, ex1, ey0 = 1.0, 1.1, cy + 0.22

    def edge(x: float, y: float) -> bool:
        dx = max(ex0 - x, 0.0, x - ex1)
        dy = max(ey0 - y, 0.0)
        return math.hypot(dx, dy) < ROBOT_R

    cells = [(1, c) for c in range(6)]
    f = CellPathFollower("a", steps_from(cells), GEOM, neighbors=g.neighbors)
    log = drive(f, _OffsetUnicycle(Pose2D(cx, cy + 0.12, 0.0)), 60.0, blocked=edge)
    assert f.phase is Phase.DONE
    skipped = log["skipped"]
    assert isinstance(skipped, list)
    # Each cell is given up at most once: a detour never leads back through one.
    assert len(skipped) == len(set(skipped)) and (1, 2) in skipped
    done = log["done"]
    assert isinstance(done, list) and done[-1] == (1, 5)
    assert int(log["bumps"]) <= 2 * (f.max_recoveries + 1)  # type: ignore[call-overload]


# --- reservations ---------------------------------------------------------------------------


@settings(max_examples=12)
@given(
    a_turns=st.lists(st.sampled_from("NESW"), min_size=3, max_size=8),
    b_turns=st.lists(st.sampled_from("NESW"), min_size=3, max_size=8),
    dwell=st.sampled_from([0.0, 1.0, 2.5]),
)
def test_no_robot_heads_for_a_cell_another_holds(
    a_turns: list[str], b_turns: list[str], dwell: float
) -> None:
    step = {"N": (-1, 0), "S": (1, 0), "E": (0, 1), "W": (0, -1)}

    def walk(start: tuple[int, int], turns: list[str]) -> list[tuple[int, int]]:
        cells = [start]
        for d in turns:
            r, c = cells[-1][0] + step[d][0], cells[-1][1] + step[d][1]
            cells.append((min(max(r, 0), 7), min(max(c, 0), 7)))
        return [c for i, c in enumerate(cells) if i == 0 or c != cells[i - 1]]

    g = Grid(np.ones((8, 8), dtype=bool))
    res = CellReservations()
    pa, pb = walk((3, 2), a_turns), walk((3, 5), b_turns)
    fa = CellPathFollower(
        "a", steps_from(pa, [dwell] * len(pa)), GEOM, reservations=res, neighbors=g.neighbors
    )
    fb = CellPathFollower(
        "b", steps_from(pb, [dwell] * len(pb)), GEOM, reservations=res, neighbors=g.neighbors
    )
    ua = Unicycle(Pose2D(*centre(*pa[0])))
    ub = Unicycle(Pose2D(*centre(*pb[0])))
    t = 0.0
    for _ in range(int(200 * RATE_HZ)):
        for f, u in ((fa, ua), (fb, ub)):
            out = f.update(u.pose, t)
            if out.phase in (Phase.DRIVE, Phase.DWELL):
                assert f.current_cell is not None
                assert res.holder(f.current_cell) == f.robot
                u.step(WheelSpeeds(out.wheels.left_mm_s, out.wheels.right_mm_s), DT)
        assert not (res.held_by("a") & res.held_by("b"))
        t += DT
        if fa.phase is Phase.DONE and fb.phase is Phase.DONE:
            break
    assert fa.phase is Phase.DONE and fb.phase is Phase.DONE
