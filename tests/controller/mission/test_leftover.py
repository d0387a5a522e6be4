"""A cell whose wall-hugging point the robot cannot reach is cleaned at its centre, not lost.

A live mission (factory, 3 robots) ended at 273 of 274 cells: the leftover cell's sweep point
(controller/mapping/sweep.py) lay at a machine's corner, where the SLAM map was a few centimetres off;
the robot bumped into the machine on every try, gave the cell up after its bounded retries
(reported skipped, outcome 'done'), and every sweep round sent it there the same way.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions
from controller.mapping.mapfiles import load_ros_map
from controller.mission.mission import Mission
from controller.motion.cells import CellCenters, PathStep, steps_from
from controller.motion.follower import CellPathFollower, Phase
from controller.motion.pursuit import MotionLimits
from controller.robot.state import Event
from controller.sim.worldfile import DEFAULT_WORLD, keepout_of
from oi.odometry import Pose2D
from tests.support.harness import run_fleet

_FACTORY = DEFAULT_WORLD


def _centre(r: int, c: int) -> tuple[float, float]:
    return (c + 0.5) * 0.4, (r + 0.5) * 0.4


def _run(follower: CellPathFollower, wall_x: float, start: Pose2D) -> list[Any]:
    """A unicycle that cannot pass ``x = wall_x``: touching it is a bump (halt + back off)."""
    x, y, th = start.x, start.y, start.theta
    t, dt = 0.0, 0.05
    events: list[Any] = []
    back_until = -1.0
    while t < 60.0:
        t += dt
        if t < back_until:
            x -= 0.1 * dt * math.cos(th)
            y -= 0.1 * dt * math.sin(th)
            continue
        out = follower.update(Pose2D(x, y, th), t)
        events.extend(("done", c) for c in out.cells_done)
        events.extend(
            ("skipped", c, w) for c, w in zip(out.cells_skipped, out.skip_reasons, strict=True)
        )
        if out.phase is Phase.DONE:
            break
        v = (out.wheels.left_mm_s + out.wheels.right_mm_s) / 2000.0
        w = (out.wheels.right_mm_s - out.wheels.left_mm_s) / 1000.0 / follower.limits.wheel_base
        th += w * dt
        nx, ny = x + v * dt * math.cos(th), y + v * dt * math.sin(th)
        if nx + 0.17 >= wall_x:
            follower.halt()  # the bumper: the agent stops the wheels and backs off
            back_until = t + 0.4
            continue
        x, y = nx, ny
    return events


def _hugging(cell: tuple[int, int], point: tuple[float, float]) -> CellCenters:
    return CellCenters(lambda r, c: point if (r, c) == cell else _centre(r, c))


# Cell (0, 1) has its centre at (0.6, 0.2); a wall at x = 0.85 leaves the centre 0.08 m to
# spare, and its hug point (0.75, 0.2) would put the body inside the wall.
_HUG_CELL = (0, 1)


def _hug_follower(with_centres: bool) -> CellPathFollower:
    return CellPathFollower(
        "r1",
        [PathStep((0, 0)), PathStep(_HUG_CELL, 1.0)],
        _hugging(_HUG_CELL, (0.75, 0.2)),
        limits=MotionLimits(),
        centres=CellCenters(_centre) if with_centres else None,
    )


def test_unreachable_hug_point_falls_back_to_the_cell_centre() -> None:
    cell = _HUG_CELL
    follow = _hug_follower(with_centres=True)
    events = _run(follow, 0.85, Pose2D(0.2, 0.2, 0.0))
    assert ("done", cell) in events, events
    assert not [e for e in events if e[0] == "skipped"], events


def test_a_hug_point_gets_one_straight_retry_before_the_centre() -> None:
    # Retrying a point the body cannot reach only rams the wall again: the first bump and
    # one straight retry, then the centre (measured: bumps came in fours at one spot).
    cell = _HUG_CELL
    follow = _hug_follower(with_centres=True)
    halts = 0
    halt = follow.halt

    def counted() -> None:
        nonlocal halts
        halts += 1
        halt()

    follow.halt = counted  # type: ignore[method-assign]
    events = _run(follow, 0.85, Pose2D(0.2, 0.2, 0.0))
    assert ("done", cell) in events, events
    assert halts == 2, halts


def test_without_centres_the_cell_is_given_up_for_bumps() -> None:
    # The failure mode as it was: bounded retries on the hug point, then the cell is lost.
    cell = _HUG_CELL
    follow = _hug_follower(with_centres=False)
    events = _run(follow, 0.85, Pose2D(0.2, 0.2, 0.0))
    assert ("skipped", cell, "bumps") in events, events
    assert ("done", cell) not in events


def test_robot_against_a_machine_cleans_its_cell_in_the_simulator(tmp_path: Path) -> None:
    """End to end on the simulated factory: the cell east of a machine has its point pushed
    into the machine (as a SLAM map a few cm off put it); the robot is sent to it the way a
    sweep round sends it, first without the fallback (given up), then with it (cleaned)."""
    if not _FACTORY.is_file():
        pytest.skip(f"no factory world at {_FACTORY}")
    spec = json.loads(_FACTORY.read_text())
    occ, res, origin = load_ros_map(_FACTORY.parent / spec["map"])
    keepout = keepout_of(_FACTORY)  # the world's drop-offs, as `cleanfleet sim` marks them

    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        set_map(f, np.ascontiguousarray(occ[::-1]), res, (origin[0], origin[1], origin[2]))
        f.set_localizers(f.active_units())
        m = Mission(f, ("clean",))
        g = f.grid.require()
        u = f.units["r3"]
        body = h.sim.bodies[2]
        # Off the dock first (a short drive), then stand it south of the cell.
        await m.drive(u, steps_from(g.shortest_path(m.current_cell(u), (16, 15))), Event.SURVEY)
        cell = g.cell_of(3.4, 3.0)  # east of the machine whose face is at x ~ 3.05
        assert g.free[cell] and not g.free[cell[0], cell[1] - 1]
        cx, cy = g.center_of(*cell)
        pts = np.array([[g.center_of(r, c) for c in range(g.cols)] for r in range(g.rows)])
        pts[cell] = (3.13, cy)  # 8 cm from the face: a 0.17 m body cannot get there
        f.grid.set_points(pts)
        seen: dict[str, Any] = {"cell": cell}
        for label, fallback in (("without", False), ("with", True)):
            pose = (cx - 0.05, cy - 0.35, math.pi / 2)
            body.x, body.y, body.theta = pose
            await clock.sleep(0.3)
            u.tracker.reset(Pose2D(*pose), u.odom() or Pose2D())
            f.set_localizers([u])
            saved = u.agent.centres
            if not fallback:
                u.agent.centres = None
            n0, s0 = len(u.agent.cells_done), len(u.agent.cells_skipped)
            outcome = await m.drive(u, steps_from([cell], [1.0]), Event.CLEAN)
            u.agent.centres = saved
            seen[label] = {
                "outcome": outcome,
                "done": list(u.agent.cells_done[n0:]),
                "skipped": list(u.agent.cells_skipped[s0:]),
            }
        return seen

    seen = run_fleet(
        _FACTORY,
        tmp_path / "state",
        scenario,
        # The scenario's cells ((16, 15), the cell east of the machine) are the 0.4 m grid's.
        options=FleetOptions(
            cell_size_m=0.4, survey_passes=1, seed=1, localization_workers=1, keepout=keepout
        ),
    )
    cell = seen["cell"]
    assert seen["without"]["skipped"] == [cell], seen  # the failure mode, reproduced
    assert seen["without"]["done"] == []
    assert seen["with"] == {"outcome": "done", "done": [cell], "skipped": []}, seen
