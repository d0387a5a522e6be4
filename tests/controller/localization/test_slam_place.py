"""Place recognition: a loop whose drift exceeds the recency search's window is closed by a
whole-submap place match that pulls the map back; a corridor that fits anywhere along its
length yields no place."""

from __future__ import annotations

import numpy as np
import pytest

from controller.localization.field import field_from_occupied
from controller.localization.place import (
    PlaceConfig,
    coarse_field,
    place_hypotheses,
    unique_best,
)
from controller.localization.se2 import between, compose
from controller.localization.slam import Slam, SlamConfig
from controller.localization.synthetic import (
    cast,
    noisy_odometry,
    office,
    polygon_path,
    ring_world,
)

RES = 0.05


def _field_of(segments: np.ndarray, size: tuple[float, float]) -> tuple:
    """The likelihood field of a world's walls (occupied cells sampled along the segments)."""
    w, h = int(size[0] / RES) + 2, int(size[1] / RES) + 2
    occ = np.zeros((h, w), dtype=bool)
    for x0, y0, x1, y1 in segments:
        n = int(np.hypot(x1 - x0, y1 - y0) / (RES / 2)) + 2
        xs, ys = np.linspace(x0, x1, n), np.linspace(y0, y1, n)
        ix = np.clip((xs / RES).astype(int), 0, w - 1)
        iy = np.clip((ys / RES).astype(int), 0, h - 1)
        occ[iy, ix] = True
    f = field_from_occupied(occ, (0.0, 0.0), RES, 0.05)
    return f, coarse_field(f, 4)


def test_a_distinct_place_is_found_far_from_the_guess() -> None:
    world = office(12.0, 8.0)
    fine, coarse = _field_of(world, (12.0, 8.0))
    truth = np.array([3.0, 2.5, 0.4])
    scan = cast(world, truth, n_beams=361, fov=np.radians(240.0), max_range=8.0)
    guess = truth + np.array([2.5, -1.8, np.radians(20.0)])  # metres and degrees off
    path = np.array([[1.0, 1.0], [11.0, 7.0]])
    hyps = place_hypotheses(fine, coarse, scan.points(), guess, path, np.radians(30.0), 0.5)
    best = unique_best([(h.pose, h) for h in hyps], 0.5)
    assert best is not None
    d = between(truth, hyps[best].pose)
    assert np.hypot(d[0], d[1]) < 0.05 and abs(d[2]) < np.radians(1.0)


def test_a_corridor_is_no_place() -> None:
    # Two long parallel walls: the scan fits anywhere along them.
    world = np.array([[0.0, 0.0, 40.0, 0.0], [0.0, 2.5, 40.0, 2.5]])
    fine, coarse = _field_of(world, (40.0, 2.5))
    truth = np.array([20.0, 1.25, 0.0])
    scan = cast(world, truth, n_beams=181, max_range=5.6)
    path = np.array([[5.0, 1.25], [35.0, 1.25]])
    hyps = place_hypotheses(fine, coarse, scan.points(), truth, path, np.radians(10.0), 0.5)
    assert hyps  # it fits, well, in many places ...
    assert unique_best([(h.pose, h) for h in hyps], 0.5) is None  # ... so in none


def test_place_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="coarse_factor"):
        PlaceConfig(coarse_factor=0)
    with pytest.raises(ValueError, match="max_std"):
        PlaceConfig(max_std=0.0)


def _ring_run(place_every: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, Slam]:
    """A corridor ring (pillars along the bottom and left corridors only) driven 1.3 times
    with a 5.6 m laser; the wheels slip (odometry 15 % short) through the featureless right
    and top corridors, where the laser cannot see the robot's progress along them."""
    segs, centre = ring_world(40.0, 24.0, 3.0, seed=1, pillar_sides=(0, 3))
    truth = polygon_path(centre, laps=1.3, step=0.15)
    rng = np.random.default_rng(1)
    odom = noisy_odometry(truth, 0.02, 0.01, rng)
    inc = between(odom[:-1], odom[1:])
    inc[260:600, :2] *= 0.85
    for k in range(1, odom.shape[0]):
        odom[k] = compose(odom[k - 1], inc[k - 1])
    slam = Slam(SlamConfig(place_every=place_every))
    online = np.array(
        [
            slam.add(cast(segs, p, noise=0.01, rng=rng, t=0.15 * k), o)
            for k, (p, o) in enumerate(zip(truth, odom, strict=True))
        ]
    )
    slam.finish()
    return between(truth[0], truth), online, slam.trajectory(), slam


@pytest.fixture(scope="module")
def ring() -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, Slam]]:
    return {pe: _ring_run(pe) for pe in (0, 8)}


def _loop_error(truth: np.ndarray, est: np.ndarray) -> np.ndarray:
    """Per scan of the first 0.3 lap, the error of its relative pose to the same place one
    lap later: zero when the map is consistent where the loop meets itself."""
    lap = round(truth.shape[0] / 1.3)
    i = np.arange(truth.shape[0] - lap)
    e = between(between(est[i], est[i + lap]), between(truth[i], truth[i + lap]))
    return np.asarray(np.hypot(e[:, 0], e[:, 1]))


def test_place_closure_pulls_a_drifted_loop_back(ring: dict) -> None:
    truth, online, final, slam = ring[8]
    lap = round(truth.shape[0] / 1.3)
    # On returning to the start the estimate is metres off: more than the recency closure
    # search's window reaches ...
    returned = np.hypot(*(online[lap, :2] - truth[lap, :2]))
    assert returned > 2 * slam.config.closure_window.linear
    # ... the place search finds it, and the map meets itself again.
    assert slam.stats.place_verified >= 1
    assert _loop_error(truth, final).mean() < 0.1


def test_without_place_search_the_loop_stays_open(ring: dict) -> None:
    truth, _, final, slam = ring[0]
    assert slam.stats.place_attempts == 0
    assert _loop_error(truth, final).mean() > 1.0
