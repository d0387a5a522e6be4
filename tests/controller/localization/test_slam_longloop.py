"""A long corridor loop whose return is tens of metres off: the start's submaps are searched
over the drift the graph's chain to them allows, not the drift since the last closure (a small
loop closed on the way must not shrink the search), and the loop closes."""

from __future__ import annotations

import numpy as np
import pytest

from controller.localization.drift import DriftGraph
from controller.localization.se2 import between, compose
from controller.localization.slam import Slam, SlamConfig
from controller.localization.synthetic import cast, noisy_odometry, polyline_path, ring_world

W, H, STEP = 160.0, 40.0, 0.25


def _long_loop(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, Slam, int]:
    """A 160 × 40 m ring of 3 m corridors, pillars along three sides; the bottom corridor is
    bare and the wheels slip there (odometry 12 % short over 155 m).  The robot starts on the
    left side going down, drives the loop with a 20 m there-and-back on the right side (a
    small loop the recency search closes) and returns down the left side past the start."""
    segs, _ = ring_world(W, H, 3.0, seed=seed, pillar_sides=(1, 2, 3))
    xr, xl = W - 1.0, W - 2.0
    way = [(1.5, 30.0), (1.5, 1.5), (xr, 1.5), (xr, 30.0), (W - 1.5, 30.8), (xl, 30.0)]
    way += [(xl, 10.0), (W - 1.5, 9.2), (xr, 10.0), (xr, H - 1.5), (1.5, H - 1.5), (1.5, 5.0)]
    truth = polyline_path(way, STEP)
    rng = np.random.default_rng(seed)
    odom = noisy_odometry(truth, 0.02, 0.01, rng)
    inc = between(odom[:-1], odom[1:])
    bare = (truth[:-1, 1] < 2.5) & (truth[:-1, 0] > 3.0) & (truth[:-1, 0] < W - 3.0)
    inc[bare, :2] *= 0.88
    for k in range(1, odom.shape[0]):
        odom[k] = compose(odom[k - 1], inc[k - 1])
    slam = Slam(SlamConfig())
    online = np.array(
        [
            slam.add(cast(segs, p, noise=0.01, rng=rng, t=STEP * k), o)
            for k, (p, o) in enumerate(zip(truth, odom, strict=True))
        ]
    )
    slam.finish()
    half = truth.shape[0] // 2
    ret = half + int(np.flatnonzero((truth[half:, 0] < 2.0) & (truth[half:, 1] < 30.0))[0])
    return between(truth[0], truth), online, slam.trajectory(), slam, ret


def _meet_error(truth: np.ndarray, est: np.ndarray, ret: int) -> float:
    """Mean error of each start-leg scan's pose relative to the nearest return-leg scan: zero
    when the map meets itself where the loop closes."""
    start = np.arange(int(25.0 / STEP))
    d = np.hypot(
        truth[ret:, None, 0] - truth[None, start, 0], truth[ret:, None, 1] - truth[None, start, 1]
    )
    back = ret + d.argmin(axis=0)
    e = between(between(est[start], est[back]), between(truth[start], truth[back]))
    return float(np.hypot(e[:, 0], e[:, 1]).mean())


def test_the_return_tens_of_metres_off_closes_on_the_start_not_on_an_alias() -> None:
    # Seed 1 (seed 2 closes the same way and was dropped from CI for its 100 s; the loop of
    # seed 1 is the harder one): on the way back down the left side the estimate is tens of
    # metres and degrees off; the return scans fit the start corridor 16 m further along it
    # almost as well as where they are (0.958 against 0.970 at one attempt).  Every submap
    # within reach is searched at once, so the rival is seen and that attempt closes nothing;
    # a later one, where the true place is unique, closes the loop on the right place, and
    # the start leg and the return leg meet.
    truth, online, est, slam, ret = _long_loop(1)
    assert np.hypot(*(online[ret, :2] - truth[ret, :2])) > 15.0
    err = _meet_error(truth, est, ret)
    assert slam.stats.place_verified >= 1 and err < 0.1, (err, slam.stats)


def test_drift_graph_takes_closures_as_shortcuts() -> None:
    g = DriftGraph(closure_var=1e-4)
    for _ in range(10):
        g.add_submap(5.0, 1e-3)  # ten submaps 5 m apart along the path
    along, var = g.from_submap(9)
    assert along[0] == pytest.approx(45.0) and var[0] == pytest.approx(9e-3)
    g.close(9, 1)  # back near the start: submap 0 is now 5 m of chain away
    along, var = g.from_submap(9, length=2.0)
    assert along[0] == pytest.approx(7.0) and var[0] == pytest.approx(1.1e-3)
    assert along[5] == pytest.approx(22.0)  # from 9 back via 1 is 4 submaps, directly 4 too
    with pytest.raises(ValueError, match="out of range"):
        g.close(0, 10)
