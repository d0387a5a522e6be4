"""The tracker's "moved enough to match again" test in scalars agrees with the SE(2)
increment it stands for."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from controller.fleet.pose import PoseTracker, pose_array
from controller.localization.se2 import between
from oi.odometry import Pose2D

coord = st.floats(-50.0, 50.0)
angle = st.floats(-10.0, 10.0)


@given(
    last=st.tuples(coord, coord, angle),
    odom=st.tuples(coord, coord, angle),
    every_m=st.floats(0.0, 2.0),
    every_rad=st.floats(0.0, 3.0),
)
def test_moved_enough_matches_the_se2_increment(
    last: tuple[float, float, float],
    odom: tuple[float, float, float],
    every_m: float,
    every_rad: float,
) -> None:
    tracker = PoseTracker(Pose2D(0.0, 0.0, 0.0), every_m, every_rad)
    od = Pose2D(*odom)
    inc = between(np.array(last), pose_array(od))
    dist, turn = math.hypot(float(inc[0]), float(inc[1])), abs(float(inc[2]))
    # Away from the thresholds (float rounding may tip a tie either way).
    if abs(dist - every_m) > 1e-9 and abs(turn - every_rad) > 1e-9 and abs(turn - math.pi) > 1e-9:
        expected = bool(dist >= every_m or turn >= every_rad)
        assert tracker.moved_enough(np.array(last), od) is expected


def test_a_still_robot_is_not_matched_again_and_a_moved_one_is() -> None:
    tracker = PoseTracker(Pose2D(0.0, 0.0, 0.0), 0.10, 0.2)
    last = np.array([1.0, 1.0, 3.1])
    assert not tracker.moved_enough(last, Pose2D(1.05, 1.0, -3.1))  # 0.08 rad across the wrap
    assert tracker.moved_enough(last, Pose2D(1.0, 1.11, 3.1))
    assert tracker.moved_enough(last, Pose2D(1.0, 1.0, -2.9))  # 0.28 rad across the wrap
