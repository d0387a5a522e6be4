"""In a featureless corridor local SLAM tracking does no worse than odometry: the scan cannot
say how far along the corridor the robot is, and the matcher must not pretend it can."""

from __future__ import annotations

import numpy as np
import pytest

from controller.localization.matcher import surface_directions
from controller.localization.se2 import between, compose
from controller.localization.slam import Slam, SlamConfig
from controller.localization.synthetic import cast, corridor_world, noisy_odometry, office

STEP = 0.1  # m between scans


def _run(
    cfg: SlamConfig, angle: float, niches: int, seed: int, n: int = 220
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Truth, SLAM and odometry down the middle of a 60 m corridor, weaving gently; the laser
    (20 m, 181 beams) never sees either end."""
    world, axis = corridor_world(60.0, 2.4, angle, niches, seed)
    normal = np.array([-axis[1], axis[0]])
    s = 10.0 + STEP * np.arange(n)
    off = 1.2 + 0.15 * np.sin(s * 0.5)
    xy = s[:, None] * axis + off[:, None] * normal
    d = np.gradient(xy, axis=0)
    truth = np.column_stack((xy, np.arctan2(d[:, 1], d[:, 0])))
    rng = np.random.default_rng(seed)
    odom = noisy_odometry(truth, 0.02, 0.005, rng)
    slam = Slam(cfg)
    for k, (p, o) in enumerate(zip(truth, odom, strict=True)):
        slam.add(cast(world, p, n_beams=181, max_range=20.0, noise=0.01, rng=rng, t=0.1 * k), o)
    slam.finish()
    return truth, compose(truth[0], slam.trajectory()), odom


def _relative_error(truth: np.ndarray, est: np.ndarray, gap: int) -> float:
    """Mean translational error of the relations ``gap`` scans apart (the Freiburg metric)."""
    i = np.arange(0, truth.shape[0] - gap, 3)
    e = between(est[i], est[i + gap])[:, :2] - between(truth[i], truth[i + gap])[:, :2]
    return float(np.hypot(e[:, 0], e[:, 1]).mean())


@pytest.mark.parametrize(("angle", "seed"), [(0.0, 1), (0.45, 2)])
def test_tracking_in_a_bare_corridor_is_no_worse_than_odometry(angle: float, seed: int) -> None:
    truth, est, odom = _run(SlamConfig(), angle, 0, seed)
    for gap in (10, 30):  # 1 m and 3 m of corridor
        ours, odo = _relative_error(truth, est, gap), _relative_error(truth, odom, gap)
        assert ours <= 1.3 * odo + 0.003, (gap, ours, odo)
    # Across the corridor and in heading the walls still correct odometry's drift.
    assert _relative_error(truth, est, 100) < _relative_error(truth, odom, 100)


def test_without_the_degeneracy_cut_the_matcher_drags_the_robot_back() -> None:
    # What the test above guards against: matched to the old scans' own sampling of the
    # walls, every node is pulled back towards the one before it.
    truth, est, odom = _run(SlamConfig(degenerate_share=0.0), 0.0, 0, 1, n=120)
    assert _relative_error(truth, est, 10) > 3 * _relative_error(truth, odom, 10)


def test_door_niches_halve_the_slide_and_keep_the_long_run_better() -> None:
    # Door recesses every 5 m constrain the axis a little (λ₀ ≈ 0.02-0.08): part of the
    # match's correction along it is kept, and with it part of the slide.  Measured: 1 m
    # relations 1.5 cm against odometry's 0.8 cm (3.1 cm with the cut off); 10 m relations
    # 2.5 cm against odometry's 3.6 cm.
    truth, est, odom = _run(SlamConfig(), 0.2, 12, 3)
    _, uncut, _ = _run(SlamConfig(degenerate_share=0.0), 0.2, 12, 3)
    assert _relative_error(truth, est, 10) < 0.7 * _relative_error(truth, uncut, 10)
    assert _relative_error(truth, est, 10) < 2.5 * _relative_error(truth, odom, 10)
    assert _relative_error(truth, est, 100) < _relative_error(truth, odom, 100)


def test_surface_directions_find_the_corridor_axis() -> None:
    world, axis = corridor_world(60.0, 2.4, 0.7, 0, 0)
    pose = np.array([*(20.0 * axis + 1.2 * np.array([-axis[1], axis[0]])), 0.7])
    pts = cast(world, pose, n_beams=181, max_range=20.0).points()
    lam, vec = surface_directions(pts)
    assert lam[0] < 0.02 and lam.sum() == pytest.approx(1.0)
    # The weak direction, in the scan's frame, is the corridor's axis (the robot faces it).
    assert abs(vec[0, 0]) > 0.99
    # A room constrains both directions.
    room = cast(office(), np.array([3.0, 2.0, 0.3]), n_beams=181, max_range=20.0).points()
    assert surface_directions(room)[0][0] > 0.2
    # Too few points: nothing is known, nothing is called degenerate.
    assert surface_directions(pts[:5])[0].tolist() == [0.5, 0.5]
    with pytest.raises(ValueError, match="max_gap"):
        surface_directions(pts, max_gap=0.0)
