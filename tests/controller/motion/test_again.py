"""A step marked plain is driven through its cell's plain centre, not the point moved towards
its wall that the edge pass took; the tour's second pass of a strip cell is such a step."""

from __future__ import annotations

import math

from controller.motion.cells import CellCenters, PathStep, plain_passes, steps_from
from controller.motion.follower import CellPathFollower, Phase
from oi.odometry import Pose2D
from tests.controller.motion.test_follower import CELL, Unicycle, centre, run

# Row 0 runs along a wall to its north: its points are moved 0.12 m towards it.
MOVE = 0.12


def moved(r: int, c: int) -> tuple[float, float]:
    x, y = centre(r, c)
    return (x, y + MOVE) if r == 0 else (x, y)


def _closest(poses: list[Pose2D], p: tuple[float, float]) -> float:
    return min(math.dist((q.x, q.y), p) for q in poses)


def test_the_second_pass_of_a_cell_takes_its_centre() -> None:
    # Along the wall row west to east, down a row, and back along the wall row's cells.
    cells = [(0, c) for c in range(5)] + [(1, 4)] + [(0, c) for c in range(4, -1, -1)]
    steps = steps_from(cells, plain=plain_passes(cells, {(0, c) for c in range(5)}))
    x, y = moved(0, 0)
    body = Unicycle(Pose2D(x, y, 0.0))
    f = CellPathFollower("r1", steps, CellCenters(moved), centres=CellCenters(centre))
    log = run([(f, body)], 120.0)
    assert f.phase is Phase.DONE
    poses: list[Pose2D] = log["r1"]["poses"]  # type: ignore[assignment]
    turn = next(i for i, p in enumerate(poses) if p.y < centre(1, 4)[1] + 0.05)
    out, back = poses[:turn], poses[turn:]
    for c in (1, 2, 3):  # the middle of the wall row: first along the wall
        assert _closest(out, moved(0, c)) < 0.03
    for c in (1, 2):  # then back through the centres, once the U-turn has settled
        assert _closest(back, centre(0, c)) < 0.03
        level = [p.y for p in back if abs(p.x - centre(0, c)[0]) < 0.05]
        assert min(abs(y - moved(0, c)[1]) for y in level) > 0.08


def test_a_step_marked_plain_takes_its_centre_the_first_time_too() -> None:
    steps = [PathStep((0, c), plain=True) for c in range(4)]
    x, y = centre(0, 0)
    body = Unicycle(Pose2D(x, y, 0.0))
    f = CellPathFollower("r1", steps, CellCenters(moved), centres=CellCenters(centre))
    log = run([(f, body)], 60.0)
    poses: list[Pose2D] = log["r1"]["poses"]  # type: ignore[assignment]
    assert f.phase is Phase.DONE
    assert max(abs(p.y - centre(0, 0)[1]) for p in poses) < 0.03
    assert CELL > MOVE


def test_only_the_last_of_several_passes_of_a_strip_cell_is_plain() -> None:
    cells = [(0, 0), (0, 1), (0, 2), (0, 1), (1, 1), (0, 1), (0, 3)]
    assert plain_passes(cells, {(0, 1), (0, 3)}) == [False] * 5 + [True, False]
    assert plain_passes(cells, set()) == [False] * 7
