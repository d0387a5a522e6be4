"""Tests motion's path follower on a simulated unicycle, dwell, limits, and cell reservations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule

from controller.motion.cells import CellCenters, PathStep, steps_from
from controller.motion.follower import CellPathFollower, Phase
from controller.motion.pursuit import MotionLimits, WheelSpeeds
from controller.motion.reservations import CellReservations, clearance_offsets, detour
from oi.odometry import Pose2D
from planner.grid import Grid

CELL = 0.4
RATE_HZ = 20.0


def centre(r: int, c: int) -> tuple[float, float]:
    return ((c + 0.5) * CELL, -(r + 0.5) * CELL)


GEOM = CellCenters(centre)


class Unicycle:
    """Differential drive integrated exactly from Drive Direct wheel speeds."""

    def __init__(self, pose: Pose2D, wheel_base: float = 0.235) -> None:
        self.x, self.y, self.th = pose.x, pose.y, pose.theta
        self.b = wheel_base

    def step(self, w: WheelSpeeds, dt: float) -> None:
        vl, vr = w.left_mm_s / 1000.0, w.right_mm_s / 1000.0
        v, om = 0.5 * (vl + vr), (vr - vl) / self.b
        self.x += v * dt * math.cos(self.th + 0.5 * om * dt)
        self.y += v * dt * math.sin(self.th + 0.5 * om * dt)
        self.th = (self.th + om * dt + math.pi) % (2 * math.pi) - math.pi

    @property
    def pose(self) -> Pose2D:
        return Pose2D(self.x, self.y, self.th)


def run(
    followers: list[tuple[CellPathFollower, Unicycle]], seconds: float
) -> dict[str, dict[str, object]]:
    dt = 1.0 / RATE_HZ
    log: dict[str, dict[str, object]] = {
        f.robot: {"done": [], "skipped": [], "wheels": [], "poses": [], "dwell_t": 0.0}
        for f, _ in followers
    }
    t = 0.0
    for _ in range(int(seconds * RATE_HZ)):
        for f, body in followers:
            out = f.update(body.pose, t)
            entry = log[f.robot]
            entry["done"].extend(out.cells_done)  # type: ignore[attr-defined]
            entry["skipped"].extend(out.cells_skipped)  # type: ignore[attr-defined]
            entry["wheels"].append(out.wheels)  # type: ignore[attr-defined]
            entry["poses"].append(body.pose)  # type: ignore[attr-defined]
            if out.phase is Phase.DWELL:
                assert out.wheels == WheelSpeeds(0, 0) and out.cleaning
                entry["dwell_t"] = float(entry["dwell_t"]) + dt  # type: ignore[arg-type]
            here = (int(-body.y // CELL), int(body.x // CELL))
            in_cell = entry.setdefault("in_cell", {})
            in_cell[here] = in_cell.get(here, 0.0) + dt  # type: ignore[union-attr, attr-defined]
            body.step(out.wheels, dt)
        t += dt
        if all(f.phase is Phase.DONE for f, _ in followers):
            break
    return log


def test_follows_a_lawnmower_path_and_dwells() -> None:
    cells = [(0, c) for c in range(6)] + [(1, c) for c in range(5, -1, -1)] + [(2, 0), (2, 1)]
    dwell = [0.0] * len(cells)
    dwell[5] = 2.0
    dwell[9] = 1.0
    f = CellPathFollower("a", steps_from(cells, dwell), GEOM)
    body = Unicycle(Pose2D(*centre(0, 0), theta=math.pi / 2))  # facing the wrong way
    log = run([(f, body)], 120.0)
    assert f.phase is Phase.DONE
    assert log["a"]["done"] == cells
    end = centre(2, 1)
    assert math.hypot(body.x - end[0], body.y - end[1]) <= f.arrive_tol_m + 0.02
    # Dwell is a slow pass: the robot spends the transit time plus the dwell in the cell
    # (the first dwell cell is a corner, which pure pursuit cuts).
    in_cell = log["a"]["in_cell"]
    transit = CELL / f.limits.max_speed
    assert in_cell[(0, 5)] >= transit + 2.0 - 0.3, in_cell  # type: ignore[index]
    assert in_cell[(1, 2)] >= transit + 1.0 - 0.3, in_cell  # type: ignore[index]
    assert in_cell[(1, 3)] <= transit + 0.5, in_cell  # type: ignore[index]
    # Stays near the polyline of cell centres: never more than half a cell off it.
    pts = np.array([centre(*c) for c in cells])
    for p in log["a"]["poses"]:  # type: ignore[attr-defined]
        d = np.min(np.hypot(pts[:, 0] - p.x, pts[:, 1] - p.y))
        assert d <= CELL * 0.75


def test_respects_speed_and_acceleration_limits() -> None:
    limits = MotionLimits(max_speed=0.3, max_accel=0.4)
    cells = [(0, c) for c in range(12)]
    f = CellPathFollower("a", steps_from(cells), GEOM, limits=limits)
    body = Unicycle(Pose2D(*centre(0, 0)))
    log = run([(f, body)], 60.0)
    assert f.phase is Phase.DONE
    wheels = log["a"]["wheels"]
    v = np.array([(w.left_mm_s + w.right_mm_s) / 2000.0 for w in wheels])  # type: ignore[attr-defined]
    assert v.max() <= 0.3 + 1e-3
    assert v.max() >= 0.29  # actually reaches cruise speed on a straight
    dv = np.abs(np.diff(v)) * RATE_HZ
    assert dv.max() <= 0.4 + 0.03  # rounding to whole mm/s
    for w in wheels:  # type: ignore[attr-defined]
        assert abs(w.left_mm_s) <= 500 and abs(w.right_mm_s) <= 500


@given(
    turns=st.lists(st.sampled_from("NESW"), min_size=2, max_size=12),
    heading=st.floats(-math.pi, math.pi),
)
def test_converges_on_random_paths(turns: list[str], heading: float) -> None:
    step = {"N": (-1, 0), "S": (1, 0), "E": (0, 1), "W": (0, -1)}
    cells = [(20, 20)]
    for d in turns:
        dr, dc = step[d]
        cells.append((cells[-1][0] + dr, cells[-1][1] + dc))
    f = CellPathFollower("a", steps_from(cells, [0.0] * (len(cells) - 1) + [0.5]), GEOM)
    body = Unicycle(Pose2D(*centre(*cells[0]), theta=heading))
    run([(f, body)], 10.0 + 4.0 * len(cells))
    assert f.phase is Phase.DONE
    end = centre(*cells[-1])
    assert math.hypot(body.x - end[0], body.y - end[1]) <= f.arrive_tol_m + 0.02


def test_finish_current_cell_stops_early() -> None:
    cells = [(0, c) for c in range(8)]
    dwell = [1.0] * 8
    f = CellPathFollower("a", steps_from(cells, dwell), GEOM)
    body = Unicycle(Pose2D(*centre(0, 0)))
    dt = 1.0 / RATE_HZ
    t = 0.0
    done: list[tuple[int, int]] = []
    while len(done) < 3:
        out = f.update(body.pose, t)
        done += out.cells_done
        body.step(out.wheels, dt)
        t += dt
    f.finish_current_cell()
    for _ in range(400):
        out = f.update(body.pose, t)
        done += out.cells_done
        body.step(out.wheels, dt)
        t += dt
    assert f.phase is Phase.DONE and done == cells[:4]
    assert [s.cell for s in f.remaining] == cells[4:]


def test_limits_validate() -> None:
    with pytest.raises(ValueError, match="max_speed"):
        MotionLimits(max_speed=0.6)
    with pytest.raises(ValueError, match="dwell_s"):
        PathStep((0, 0), -1.0)
    with pytest.raises(ValueError, match="dwell_s must have one value per cell"):
        steps_from([(0, 0)], [1.0, 2.0])


# --- reservations ---------------------------------------------------------------------------


class ReservationMachine(RuleBasedStateMachine):
    robots = ("a", "b", "c")
    cells = tuple((r, c) for r in range(3) for c in range(3))
    spread: tuple[tuple[int, int], ...] = ()

    def __init__(self) -> None:
        super().__init__()
        self.res = CellReservations(self.spread)

    def _near(self, cell: tuple[int, int]) -> list[tuple[int, int]]:
        return [cell] + [(cell[0] + dr, cell[1] + dc) for dr, dc in self.spread]

    @rule(robot=st.sampled_from(robots), cell=st.sampled_from(cells))
    def reserve(self, robot: str, cell: tuple[int, int]) -> None:
        before = self.res.holder(cell)
        others = {self.res.holder(n) for n in self._near(cell)} - {None, robot}
        ok = self.res.try_reserve(robot, cell)
        assert ok == (not others)
        assert self.res.holder(cell) == (robot if ok else before)
        assert ok or self.res.waiting_for(robot) == cell

    @rule(robot=st.sampled_from(robots), cell=st.sampled_from(cells))
    def release(self, robot: str, cell: tuple[int, int]) -> None:
        before = self.res.holder(cell)
        self.res.release(robot, cell)
        assert self.res.holder(cell) == (None if before == robot else before)

    @rule(robot=st.sampled_from(robots))
    def release_all(self, robot: str) -> None:
        self.res.release_all(robot)
        assert not self.res.held_by(robot)

    @invariant()
    def never_double_booked(self) -> None:
        seen: dict[tuple[int, int], str] = {}
        for r in self.robots:
            for cell in self.res.held_by(r):
                assert cell not in seen, f"{cell} held by {seen.get(cell)} and {r}"
                seen[cell] = r
                assert self.res.holder(cell) == r
        for cell in self.cells:
            h = self.res.holder(cell)
            assert h is None or cell in self.res.held_by(h)

    @invariant()
    def held_cells_keep_their_clearance(self) -> None:
        for r in self.robots:
            held = self.res.held_by(r)
            assert self.res.shadow(r) == {n for cell in held for n in self._near(cell)}
            for cell in self.res.held_by(r):
                for n in self._near(cell)[1:]:
                    assert self.res.holder(n) in (None, r), f"{r} at {cell}, {n} held too"


class SpreadReservationMachine(ReservationMachine):
    """The same with the 4-neighbours kept clear, as 0.3 m cells under 0.34 m robots need."""

    spread = ((-1, 0), (0, -1), (0, 1), (1, 0))


# Half the CI profile's examples: the wall follower's tests took their time (CI budget).
ReservationMachine.TestCase.settings = settings(max_examples=30)
TestReservations = ReservationMachine.TestCase
TestSpreadReservations = SpreadReservationMachine.TestCase


@given(st.floats(0.05, 1.0), st.floats(0.0, 1.5))
def test_clearance_offsets_are_the_cells_closer_than_the_clearance(
    cell: float, clearance: float
) -> None:
    got = set(clearance_offsets(cell, clearance))
    k = math.ceil(clearance / cell) + 1
    for dr in range(-k, k + 1):
        for dc in range(-k, k + 1):
            near = (dr, dc) != (0, 0) and cell * math.hypot(dr, dc) < clearance
            assert ((dr, dc) in got) == near, (dr, dc)


def test_clearance_offsets_of_the_fleets_cells() -> None:
    # Two 0.17 m robots and a 4 cm gap: 0.3 m cells keep the side neighbours clear, 0.4 m
    # cells need nothing more than the cell itself.
    assert set(clearance_offsets(0.3, 0.38)) == {(-1, 0), (0, -1), (0, 1), (1, 0)}
    assert clearance_offsets(0.4, 0.38) == ()
    with pytest.raises(ValueError, match="cell_size"):
        clearance_offsets(0.0, 0.38)
    with pytest.raises(ValueError, match="clearance_m"):
        clearance_offsets(0.3, float("nan"))


def _side_by_side(spread: tuple[tuple[int, int], ...]) -> float:
    """Two robots in neighbouring lanes of 0.3 m cells; ``a`` dwells beside ``b``'s lane."""
    cell = 0.3
    geom = CellCenters(lambda r, c: ((c + 0.5) * cell, -(r + 0.5) * cell))
    g = Grid(np.ones((2, 7), dtype=bool), cell_size=cell)
    res = CellReservations(spread)
    fa = CellPathFollower(
        "a", steps_from([(0, c) for c in range(2, 7)], [0, 6.0, 0, 0, 0]), geom,
        reservations=res, neighbors=g.neighbors,
    )  # fmt: skip
    fb = CellPathFollower(
        "b", steps_from([(1, c) for c in range(6)]), geom, reservations=res, neighbors=g.neighbors
    )  # b ends beside a's last cell but one: a stays in its last cell, holding it
    ua = Unicycle(Pose2D(*geom.center_of(0, 2)))
    ub = Unicycle(Pose2D(*geom.center_of(1, 0)))
    log = run([(fa, ua), (fb, ub)], 60.0)
    assert fa.phase is Phase.DONE and fb.phase is Phase.DONE
    assert not fa.stats.skipped and not fb.stats.skipped
    return _min_separation(log)


def test_reservations_with_a_spread_keep_robots_in_side_by_side_cells_apart() -> None:
    # Without the spread b drives past a (dwelling at (0, 3)) one 0.3 m lane away: their
    # 0.34 m bodies would overlap.  With it b waits until a has moved on.
    assert _side_by_side(()) < 0.34
    assert _side_by_side(((-1, 0), (0, -1), (0, 1), (1, 0))) > 0.38


def test_deadlock_cycle_detected() -> None:
    res = CellReservations()
    assert res.try_reserve("a", (0, 0)) and res.try_reserve("b", (0, 1))
    assert not res.try_reserve("a", (0, 1))
    assert not res.deadlocked("a")
    assert not res.try_reserve("b", (0, 0))
    assert res.deadlocked("a") and res.deadlocked("b")
    res.stop_waiting("b")
    assert not res.deadlocked("a")


def test_detour_avoids_blocked() -> None:
    g = Grid(np.ones((3, 3), dtype=bool))
    path = detour((1, 0), (1, 2), g.neighbors, lambda c: c == (1, 1))
    assert path is not None and path[0] == (1, 0) and path[-1] == (1, 2)
    assert (1, 1) not in path and len(path) == 5
    walled = Grid(np.array([[1, 0, 1]], dtype=bool))
    assert detour((0, 0), (0, 2), walled.neighbors, lambda c: False) is None


def _min_separation(log: dict[str, dict[str, object]]) -> float:
    pa, pb = log["a"]["poses"], log["b"]["poses"]
    n = min(len(pa), len(pb))  # type: ignore[arg-type]
    return min(math.hypot(pa[i].x - pb[i].x, pa[i].y - pb[i].y) for i in range(n))  # type: ignore[index]


def test_crossing_robots_never_share_a_cell_and_both_finish() -> None:
    # a drives along row 2 west→east, b along column 2 north→south: they cross at (2, 2).
    g = Grid(np.ones((5, 5), dtype=bool))
    res = CellReservations()
    a_cells = [(2, c) for c in range(5)]
    b_cells = [(r, 2) for r in range(5)]
    fa = CellPathFollower("a", steps_from(a_cells), GEOM, reservations=res, neighbors=g.neighbors)
    fb = CellPathFollower("b", steps_from(b_cells), GEOM, reservations=res, neighbors=g.neighbors)
    ua = Unicycle(Pose2D(*centre(2, 0)))
    ub = Unicycle(Pose2D(*centre(0, 2), theta=-math.pi / 2))
    log = run([(fa, ua), (fb, ub)], 60.0)
    assert fa.phase is Phase.DONE and fb.phase is Phase.DONE
    assert _min_separation(log) > 0.2


def test_head_on_robots_resolve_the_deadlock() -> None:
    # A corridor two cells wide: a and b want each other's cells; one must go round.
    g = Grid(np.ones((2, 6), dtype=bool))
    res = CellReservations()
    a_cells = [(0, c) for c in range(6)]
    b_cells = [(0, c) for c in range(5, -1, -1)]
    fa = CellPathFollower(
        "a", steps_from(a_cells), GEOM, reservations=res, neighbors=g.neighbors, wait_timeout_s=2.0
    )
    fb = CellPathFollower(
        "b", steps_from(b_cells), GEOM, reservations=res, neighbors=g.neighbors, wait_timeout_s=2.0
    )
    ua = Unicycle(Pose2D(*centre(0, 0)))
    ub = Unicycle(Pose2D(*centre(0, 5), theta=math.pi))
    log = run([(fa, ua), (fb, ub)], 120.0)
    assert fa.phase is Phase.DONE and fb.phase is Phase.DONE
    assert fa.stats.reroutes + fb.stats.reroutes >= 1
    assert _min_separation(log) > 0.2


def test_a_loop_back_to_where_the_robot_stands_is_driven_not_skipped() -> None:
    # Found in experiment run 0, arm (c): a robot stood at (7, 9) after its dwell, and its
    # next leg went up one aisle lane, across and back down the lane beside it to (7, 9)
    # again, 12 cells later.  The closest point of the leg was then a tie between the leg's
    # start and the return's end, and a few millimetres of localization jitter picked the
    # return: 11 cells reported done that the robot never drove.
    loop = [(7, 10), (6, 10), (5, 10), (4, 10), (3, 10), (2, 10), (2, 9)]
    loop += [(3, 9), (4, 9), (5, 9), (6, 9), (7, 9), (8, 9)]
    f = CellPathFollower("a", steps_from(loop), GEOM)
    body = Unicycle(Pose2D(*centre(7, 9), theta=-math.pi / 2))  # came down from (6, 9)
    dt = 1.0 / RATE_HZ
    nearest = {c: math.inf for c in loop}
    t = 0.0
    for k in range(int(60 * RATE_HZ)):
        jitter = 0.003 if k % 2 == 0 else -0.003  # the estimate wobbles along the lane
        out = f.update(Pose2D(body.x, body.y + jitter, body.th), t)
        for c in out.cells_done:
            # Every cell reported done was reached first (or cut past by pure pursuit).
            assert nearest[c] <= 0.5 * CELL, (c, nearest[c])
        body.step(out.wheels, dt)
        for c in loop:
            nearest[c] = min(nearest[c], math.dist((body.x, body.y), centre(*c)))
        t += dt
        if f.phase is Phase.DONE:
            break
    assert f.phase is Phase.DONE
    assert max(nearest.values()) <= 0.5 * CELL


@given(
    st.floats(-0.3, 0.3),
    st.floats(-0.3, 0.3),
    st.sets(st.tuples(st.integers(0, 3), st.integers(0, 3)), min_size=1, max_size=6),
)
def test_a_robot_standing_down_keeps_the_cells_its_body_reaches_into(
    dx: float, dy: float, held: set[tuple[int, int]]
) -> None:
    """After STOP or a fault the body stays covered wherever it stands (straddling two or
    four cells keeps them all), and every cell given back lies clear of it."""
    res = CellReservations()
    path = steps_from([(1, 1), (1, 2)])
    f = CellPathFollower("r1", path, GEOM, reservations=res)
    cx, cy = centre(1, 1)
    x, y = cx + dx, cy + dy
    f.update(Pose2D(x, y, 0.0), 0.0)  # reserves (1, 1), where it stands
    for cell in held:
        assert res.try_reserve("r1", cell)
    before = res.held_by("r1")
    f.stand_down()
    after = res.held_by("r1")
    assert after and after <= before

    def gap(cell: tuple[int, int]) -> float:
        ex, ey = centre(*cell)
        h = CELL / 2
        return math.hypot(max(abs(x - ex) - h, 0.0), max(abs(y - ey) - h, 0.0))

    radius = f.body_radius_m
    assert all(gap(c) < radius for c in after - {min(after, key=lambda c: (gap(c), c))})
    assert all(gap(c) >= radius for c in before - after)
    assert all(res.try_reserve("r2", c) for c in before - after)
