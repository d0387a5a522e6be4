"""A robot found off its dock after a restart lands within centimetres of the truth: among
places that fit its scan alike the one near its stored pose is kept, and the map's walls are
matched on their faces, not anywhere inside them."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from controller.fleet.relocalize import has_clearance, relocalize_near
from controller.lidar.scan import Scan
from controller.localization.localizer import Localizer
from controller.sim.raycast import Fan, scan_fan
from controller.sim.world import World
from controller.sim.worldfile import load_world
from oi.odometry import Pose2D
from tests.support.harness import map_from_world, write_small_world

# The URG-04LX's fan: 682 beams over 240 degrees, 5.6 m.
ANGLES = np.radians(-119.53 + 0.3516 * np.arange(682))
FAN = Fan(ANGLES)
PIT = (3.7, 2.5, 4.3, 3.1)


class Hall:
    """The small hall with a cabinet (nearly alike turned half round) and its map."""

    def __init__(self, d: Path) -> None:
        path = write_small_world(d, cliff=list(PIT), cabinet=True)
        self.world: World = load_world(path)[0]
        self.occ, self.res, self.origin = map_from_world(path)

    def free(self, x: float, y: float, clearance: float = 0.2) -> bool:
        in_pit = PIT[0] - 0.2 < x < PIT[2] and PIT[1] - 0.2 < y < PIT[3]
        return not in_pit and has_clearance(self.occ, self.res, self.origin, x, y, clearance)

    def scan(self, pose: tuple[float, float, float], other: tuple[float, float] | None,
             rng: np.random.Generator) -> Scan:  # fmt: skip
        circles = np.array([[other[0], other[1], 0.17]]) if other is not None else None
        r = scan_fan(self.world, pose[0], pose[1], pose[2], FAN, 5.6, circles)
        r = r + rng.normal(0.0, 0.01, r.shape)  # the URG's +-1 cm at these ranges
        return Scan(0.0, ANGLES, np.where(np.isfinite(r) & (r < 5.6), r, np.nan))


@pytest.fixture(scope="module")
def hall(tmp_path_factory: pytest.TempPathFactory) -> Hall:
    return Hall(tmp_path_factory.mktemp("hall"))


_xy = st.tuples(st.floats(0.3, 4.1), st.floats(0.6, 2.9))
_turn = st.floats(-math.pi, math.pi)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(
    xy=_xy,
    theta=_turn,
    start=st.tuples(st.floats(-0.05, 0.05), st.floats(-0.05, 0.05)),
    seed=st.integers(0, 2**16),
)
def test_a_still_robot_settles_where_its_scan_fits_on_the_walls_faces(
    hall: Hall, xy: tuple[float, float], theta: float, start: tuple[float, float], seed: int
) -> None:
    """Started up to 7 cm off, a still robot's pose settles within 4 cm of the truth.  Before
    (every occupied cell in the field, ``surface_field=False``): facing one 10 cm wall with
    the rest behind the fan, the best fit was up to 6.4 cm off, the returns slid into the
    wall, where the field was as high as on its face."""
    assume(hall.free(*xy))
    truth = (xy[0], xy[1], theta)
    scan = hall.scan(truth, None, np.random.default_rng(seed))
    guess = np.array([xy[0] + start[0], xy[1] + start[1], theta])
    loc = Localizer(hall.occ, guess, resolution=hall.res, origin=hall.origin)
    loc.confidence = 0.0  # nothing known yet: take the best fit
    for _ in range(3):
        pose, _conf = loc.settle(scan)
    assert math.hypot(pose[0] - truth[0], pose[1] - truth[1]) < 0.04, (truth, pose)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(
    xy=_xy,
    theta=_turn,
    drove=st.tuples(st.floats(0.2, 0.8), st.floats(-math.pi, math.pi), st.floats(-0.5, 0.5)),
    other=_xy,
    seed=st.integers(0, 2**16),
)
def test_the_place_near_the_stored_pose_is_kept_among_alike_ones(
    hall: Hall,
    xy: tuple[float, float],
    theta: float,
    drove: tuple[float, float, float],
    other: tuple[float, float],
    seed: int,
) -> None:
    """The robot drove on 0.2-0.8 m and turned up to 0.5 rad after its pose was stored (a
    crash, then the halt); another robot stands in view.  Before: 3 of 24 such restarts were
    put 1.7-2.9 m off, on a place that fit the scan a little better (0.83 against 0.81)."""
    assume(hall.free(*xy) and hall.free(*other, clearance=0.17))
    assume(math.hypot(xy[0] - other[0], xy[1] - other[1]) > 0.6)
    dist, bearing, turn = drove
    seed_pose = Pose2D(xy[0] + dist * math.cos(bearing), xy[1] + dist * math.sin(bearing),
                       theta + turn)  # fmt: skip
    scan = hall.scan((xy[0], xy[1], theta), other, np.random.default_rng(seed))
    found = relocalize_near(hall.occ, hall.res, hall.origin, seed_pose, scan, np.zeros(3))
    err = math.hypot(found.pose.x - xy[0], found.pose.y - xy[1])
    off = abs((found.pose.theta - theta + math.pi) % (2 * math.pi) - math.pi)
    assert err < 0.05 and off < math.radians(3.0), (xy, theta, seed_pose, found)
