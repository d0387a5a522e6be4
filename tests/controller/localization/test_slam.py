"""In SLAM on a simulated loop with noisy odometry, scan matching beats odometry, loop closure
removes drift, and every scan gets a pose."""

from __future__ import annotations

import numpy as np
import pytest

from controller.lidar.scan import Scan
from controller.localization.posegraph import PoseGraph
from controller.localization.se2 import between, compose
from controller.localization.slam import Slam, SlamConfig
from controller.localization.synthetic import cast, loop_path, loop_world, noisy_odometry

WORLD = loop_world()
TRUTH = loop_path(laps=1.3, step=0.1)


def _run(cfg: SlamConfig) -> tuple[np.ndarray, np.ndarray, Slam]:
    rng = np.random.default_rng(3)
    odom = noisy_odometry(TRUTH, 0.02, 0.01, rng, rot_bias=0.01)
    slam = Slam(cfg)
    for k, (p, o) in enumerate(zip(TRUTH, odom, strict=True)):
        slam.add(cast(WORLD, p, noise=0.01, rng=rng, t=0.1 * k), o)
    slam.finish()
    # SLAM's frame starts at its first node; put it where the truth starts.
    est = compose(TRUTH[0], slam.trajectory())
    return np.hypot(*(est[:, :2] - TRUTH[:, :2]).T), np.hypot(*(odom[:, :2] - TRUTH[:, :2]).T), slam


@pytest.fixture(scope="module")
def full() -> tuple[np.ndarray, np.ndarray, Slam]:
    return _run(SlamConfig())


def test_matched_error_below_odometry_error(full: tuple[np.ndarray, np.ndarray, Slam]) -> None:
    err, odo_err, slam = full
    assert err.shape == (TRUTH.shape[0],)  # a pose for every scan, not only for nodes
    assert slam.stats.nodes < TRUTH.shape[0]
    assert err.mean() < odo_err.mean() / 3
    assert err.max() < 0.5 < odo_err.max()


def test_loop_closure_corrects_drift(full: tuple[np.ndarray, np.ndarray, Slam]) -> None:
    # Scan matching off (every local match rejected): the chain is pure odometry, and only
    # the loop closures against the first lap's submaps can pull the second lap back.
    err, odo_err, slam = _run(SlamConfig(local_min_score=1.0))
    assert slam.stats.closures > 5
    # With matching off, the first lap's submaps are drawn at odometry poses and some
    # closures against them disagree with their neighbours; the verifier keeps those out.
    assert err.mean() < odo_err.mean() * 0.6
    assert err[-1] < odo_err[-1] / 3
    # With matching on, closures still help at the end of the loop (against no closure of
    # either kind: the place search alone closes this loop too).
    no_close, _, _ = _run(SlamConfig(closure_max_candidates=0, place_every=0))
    assert full[0][-1] < no_close[-1]


def test_map_of_the_run_is_consistent(full: tuple[np.ndarray, np.ndarray, Slam]) -> None:
    grid = full[2].occupancy()
    ros = grid.to_ros()
    assert (ros == 100).sum() > 500 and (ros == 0).sum() > 10 * (ros == 100).sum() / 4
    # The start pose is free space (it is in the SLAM frame at the origin).
    ix = int((0.0 - grid.origin[0]) / grid.resolution)
    iy = int((0.0 - grid.origin[1]) / grid.resolution)
    assert ros[iy, ix] == 0


def test_pose_graph_recovers_loop() -> None:
    # A square of four odometry edges with a rotational bias, closed by one loop edge.
    g = PoseGraph()
    truth = np.array([[0, 0, 0], [1, 0, np.pi / 2], [1, 1, np.pi], [0, 1, -np.pi / 2]], float)
    drift = np.array([0.0, 0.0, 0.05])
    g.add_node(truth[0])
    for k in range(1, 4):
        z = compose(between(truth[k - 1], truth[k]), drift)
        g.add_node(compose(g.poses[k - 1], z))
        g.add_edge(k - 1, k, z, np.diag([100, 100, 100.0]))
    g.add_edge(3, 0, between(truth[3], truth[0]), np.diag([1e4, 1e4, 1e4]), robust=True)

    def off() -> float:
        return float(np.abs(between(truth, g.poses)).max())

    before = off()
    g.optimize(iterations=20)
    assert off() < before / 3
    with pytest.raises(ValueError, match="edge nodes"):
        g.add_edge(0, 7, [0, 0, 0], np.eye(3))


def test_robust_kernel_limits_a_bad_closure() -> None:
    g = PoseGraph()
    for k in range(10):
        g.add_node([0.5 * k, 0.0, 0.0])
        if k:
            g.add_edge(k - 1, k, [0.5, 0, 0], np.diag([400, 400, 2500.0]))
    g.add_edge(0, 9, [0.0, 3.0, 0.0], np.diag([400, 400, 2500.0]), robust=True)  # wrong by 5 m
    g.optimize(iterations=20)
    assert abs(g.poses[9, 1]) < 0.3


def test_config_is_checked() -> None:
    with pytest.raises(ValueError, match="resolution"):
        SlamConfig(resolution=0.0)
    with pytest.raises(ValueError, match="closure_min_score"):
        SlamConfig(closure_min_score=2.0)
    s = Slam()
    assert s.trajectory().shape == (0, 3)
    empty = Scan(0.0, np.zeros(3), np.full(3, np.nan))
    s.add(empty, [0, 0, 0])
    s.add(empty, [1, 0, 0])
    assert s.trajectory()[-1, 0] == pytest.approx(1.0)


def test_odometry_fault_is_caught_by_the_laser() -> None:
    # A stretch where odometry reports driving forward while the robot backs up (the sign of
    # reverse driving lost, as in the FR079 log): the local match at the odometry pose is poor,
    # the wide recovery search finds the truth.
    fwd = TRUTH[100:160]  # up the east side: backing up, the end wall shows how far
    back = fwd[::-1][1:22]  # while the end wall is within range
    truth = np.concatenate([fwd, back])
    rng = np.random.default_rng(11)
    odom = noisy_odometry(truth, 0.01, 0.005, rng)
    # Re-integrate odometry with the reverse stretch's translation sign flipped.
    inc = between(odom[:-1], odom[1:])
    inc[59:, :2] *= -1
    bad = [odom[0]]
    for d in inc:
        bad.append(compose(bad[-1], d))
    slam = Slam()
    for k, (p, o) in enumerate(zip(truth, bad, strict=True)):
        slam.add(cast(WORLD, p, noise=0.01, rng=rng, t=0.1 * k), o)
    slam.finish()
    est = compose(truth[0], slam.trajectory())
    err = np.hypot(*(est[:, :2] - truth[:, :2]).T)
    odo_err = np.hypot(*(np.asarray(bad)[:, :2] - truth[:, :2]).T)
    assert slam.stats.recovered > 0
    assert odo_err[-1] > 3.0 and err[-1] < 0.2
