"""Adopting a map puts every robot up for relocalization; a caller's set_localizers vouches
for the present poses instead (the survey path, timed as before); the clearance test of a
global answer agrees with a brute-force one."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.fleet.fleet import Fleet
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions, RobotSpec
from controller.fleet.pose import PoseQuality, PoseTracker
from controller.fleet.relocalize import has_clearance
from controller.runtime.store import Store
from oi.odometry import Pose2D


def _hall() -> tuple[np.ndarray, float, tuple[float, float, float]]:
    occ = np.zeros((64, 88), dtype=np.int8)
    occ[:2, :] = occ[-2:, :] = 100
    occ[:, :2] = occ[:, -2:] = 100
    return occ, 0.05, (0.0, 0.0, 0.0)


def _fleet(tmp_path: Path) -> Fleet:
    specs = [
        RobotSpec(f"r{i}", f"memory://r{i}/oi", f"memory://r{i}/laser", (1.0 + i, 0.4, 0.0))
        for i in range(3)
    ]
    return Fleet(specs, Store(tmp_path), options=FleetOptions(localization_workers=1))


def test_a_map_set_puts_every_robot_up_for_relocalization(tmp_path: Path) -> None:
    f = _fleet(tmp_path)
    try:
        set_map(f, *_hall())
        assert all(u.relocalize_pending for u in f.units.values())
        assert all(u.tracker.quality is PoseQuality.ASSUMED for u in f.units.values())
        assert all(u.snapshot()["relocalize_pending"] for u in f.units.values())
        f.set_localizers(f.units.values())  # the survey: docked robots, poses vouched for
        assert not any(u.relocalize_pending for u in f.units.values())
        assert all(u.tracker.matcher is not None for u in f.units.values())
        f.request_relocalization("r1")
        assert [u.name for u in f.units.values() if u.relocalize_pending] == ["r1"]
        # Nothing matched yet: no pose is worth keeping over the one a crashed run left.
        assert all(u.stored_pose_record() is None for u in f.units.values())
    finally:
        f.store.close()
        f.executor.shutdown()


def test_quality_follows_the_last_match() -> None:
    t = PoseTracker(Pose2D(), 0.1, 0.1)
    assert t.quality is PoseQuality.ASSUMED  # no matcher
    t.matcher = object()
    assert t.quality is PoseQuality.ASSUMED and not t.vouched  # no match yet
    t.adopt(Pose2D(1.0, 2.0, 0.0), Pose2D(), 0.9)
    assert t.quality is PoseQuality.TRACKING and t.vouched
    t.confidence = 0.2
    assert t.quality is PoseQuality.LOW and not t.vouched
    t.reset(Pose2D(), Pose2D())
    assert t.quality is PoseQuality.ASSUMED


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.integers(0, 19), st.integers(0, 19)), max_size=30),
    st.floats(-0.2, 1.2),
    st.floats(-0.2, 1.2),
    st.floats(0.0, 0.3),
)
def test_clearance_matches_brute_force(
    solid: list[tuple[int, int]], x: float, y: float, clearance: float
) -> None:
    occ = np.zeros((20, 20), dtype=np.int8)
    for r, c in solid:
        occ[r, c] = 100
    res, origin = 0.05, (0.0, 0.0, 0.0)
    r0, c0 = math.floor(y / res), math.floor(x / res)
    inside = 0 <= r0 < 20 and 0 <= c0 < 20
    clear = inside and occ[r0, c0] == 0
    if clear:
        for r, c in solid:
            cx, cy = (c + 0.5) * res, (r + 0.5) * res
            if math.hypot(cx - x, cy - y) <= clearance:
                clear = False
    assert has_clearance(occ, res, origin, x, y, clearance) == clear
