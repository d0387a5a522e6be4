"""Evaluates localization in the simulated world with robots driven over their own OI and SCIP
bytes, comparing every scan's estimate with ground truth and with odometry alone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.eval.simeval import (
    FACTORY_SURVEY,
    RobotLog,
    RouteFollower,
    SurveyConfig,
    _floor_plan,
    pose_errors,
    simulate,
    summarize,
)
from controller.sim.worldfile import build_world


@pytest.fixture(scope="module")
def run() -> list[RobotLog]:
    # 45 s of virtual time: robot 1 maps (undocks, turns, drives the south corridor and into
    # the east aisle), robot 2 follows 5 s later and tracks in the floor plan.
    return simulate(SurveyConfig(duration_s=45.0, n_robots=2, stagger_s=5.0, seed=1))


def test_every_robot_moved_and_got_a_pose_per_scan(run: list[RobotLog]) -> None:
    assert [log.role for log in run] == ["slam", "localizer"]
    for log in run:
        # 10 Hz for ~46 s; a scan is only dropped while the OI has sent no frame yet.
        assert 440 <= len(log.t) <= 461
        assert len(log.estimate) == len(log.truth) == len(log.odometry) == len(log.t)
        assert log.distance_m > 5.0
        travelled = np.hypot(*(log.truth[-1][:2] - log.truth[0][:2]))
        assert travelled > 3.0
    assert run[0].final is not None and run[0].final.shape == (len(run[0].t), 3)


def test_start_is_the_dock_not_a_fit_to_truth(run: list[RobotLog]) -> None:
    for log in run:
        np.testing.assert_allclose(log.truth[0], log.start_pose, atol=1e-9)
    # SLAM's frame is its first scan's, placed at the dock; the localizer starts at the dock
    # and its first match moves it only by what the scan says.
    np.testing.assert_allclose(run[0].estimate[0], run[0].start_pose, atol=1e-12)
    assert np.hypot(*(run[1].estimate[0][:2] - run[1].start_pose[:2])) < 0.02


def test_matched_error_below_odometry_and_under_bound(run: list[RobotLog]) -> None:
    for log in run:
        est, tru, odo = (np.array(v) for v in (log.estimate, log.truth, log.odometry))
        ours = pose_errors(est, tru)
        odom = pose_errors(odo, tru)
        assert ours["trans_rms_m"] < odom["trans_rms_m"] / 2, log.name
        assert ours["heading_rms_deg"] < odom["heading_rms_deg"] / 2, log.name
        assert ours["trans_rms_m"] < 0.03, log.name
        assert ours["trans_max_m"] < 0.08, log.name
        assert ours["heading_rms_deg"] < 1.0, log.name


def test_summary_reports_fleet_and_baseline(run: list[RobotLog]) -> None:
    s = summarize(run, wall_s=1.0)
    assert s["scans"] == sum(len(log.t) for log in run)
    assert s["scans_per_cpu_s"] > 0
    r1 = s["robots"]["r1"]
    assert {"online", "odometry_only", "after_final_optimisation", "loop_closures"} <= set(r1)
    assert "confidence_min" in s["robots"]["r2"]


def test_follower_undocks_turns_then_drives() -> None:
    f = RouteFollower([(2.0, 0.0), (2.0, 2.0)], 0.25, 0.6, 0.1, undock_m=0.5)
    right, left = f.command(np.array([0.0, 0.0, 0.0]), blocked=False)
    assert right == left < 0  # backing straight off the dock
    right, left = f.command(np.array([-0.6, 0.0, 0.0]), blocked=False)
    assert right == left > 0 and f.undocked  # facing the waypoint: straight ahead
    right, left = f.command(np.array([-0.6, 0.0, 0.0]), blocked=True)
    assert right == left == 0  # someone ahead: wait
    right, left = f.command(np.array([1.95, 0.0, 0.0]), blocked=False)
    assert f.index == 1 and right == -left and right > 0  # reached: turn left on the spot
    f.command(np.array([2.0, 1.95, math.pi / 2]), blocked=False)
    assert f.index == 0 and f.laps == 1


def test_floor_plan_puts_surfaces_on_cell_centres() -> None:
    inner = np.zeros((40, 40), dtype=bool)
    world, _ = build_world(inner, 0.05, (0.0, 0.0), obstacles=[[0.5, 0.5, 1.0, 1.0]])
    grid, origin = _floor_plan(world)
    iy, ix = np.nonzero(grid == 100)
    x = origin[0] + (ix + 0.5) * world.resolution
    y = origin[1] + (iy + 0.5) * world.resolution
    block = (x > 0.2) & (x < 1.3) & (y > 0.2) & (y < 1.3)
    on_edge = np.isclose(x[block], 0.5) | np.isclose(x[block], 1.0)
    on_edge |= np.isclose(y[block], 0.5) | np.isclose(y[block], 1.0)
    assert block.sum() > 30 and on_edge.all()


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="n_robots"):
        SurveyConfig(n_robots=4)
    with pytest.raises(ValueError, match="speed_m_s"):
        SurveyConfig(speed_m_s=0.6)
    with pytest.raises(ValueError, match="route"):
        SurveyConfig(route=FACTORY_SURVEY[:1])
    with pytest.raises(ValueError, match="estimate"):
        pose_errors(np.zeros((3, 3)), np.zeros((2, 3)))
