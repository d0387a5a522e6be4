"""Scan matching in a synthetic room recovers known offsets by correlative search + Gauss–Newton."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.localization.field import LikelihoodField
from controller.localization.matcher import (
    PRIOR_MIN_RESIDUAL,
    SearchWindow,
    correlative,
    match,
    prior_information,
)
from controller.localization.se2 import compose, transform_points
from controller.localization.submap import Submap
from controller.localization.synthetic import cast, office

ROOM = office()
TRUE = np.array([3.0, 2.5, 0.3])
WINDOW = SearchWindow(linear=0.3, angular=np.radians(10.0))


def _room_field() -> LikelihoodField:
    # The map is built from scans at a few poses, as SLAM would; the test scan is another one.
    sm = Submap(np.zeros(3), 0, 0.05, 0.05)
    for k, p in enumerate([(3.0, 2.5, 0.0), (3.0, 2.5, 2.0), (3.0, 2.5, 4.0), (2.0, 4.0, 1.0)]):
        scan = cast(ROOM, p, n_beams=360, fov=2 * np.pi, max_range=8.0)
        sm.insert(k, np.asarray(p, dtype=np.float64), scan.points())
    return sm.field


FIELD = _room_field()
POINTS = cast(ROOM, TRUE, max_range=5.6, noise=0.01, rng=np.random.default_rng(1)).points()


@given(st.floats(-0.25, 0.25), st.floats(-0.25, 0.25), st.floats(np.radians(-8.0), np.radians(8.0)))
def test_recovers_offset_inside_window(dx: float, dy: float, dth: float) -> None:
    guess = TRUE + np.array([dx, dy, dth])
    m = match(FIELD, POINTS, guess, WINDOW, min_score=0.1)
    assert m is not None
    err = np.hypot(*(m.pose[:2] - TRUE[:2]))
    assert err < 0.03, (m.pose, TRUE)
    assert abs(m.pose[2] - TRUE[2]) < np.radians(1.0)
    assert m.score > 0.5


def test_branch_and_bound_equals_exhaustive_search() -> None:
    guess = TRUE + np.array([0.12, -0.07, 0.05])
    bb = correlative(FIELD, POINTS, guess, WINDOW)
    full = correlative(FIELD, POINTS, guess, WINDOW, max_depth=0)
    assert bb is not None and full is not None
    assert bb[1] == pytest.approx(full[1], abs=1e-9)


def test_outside_the_window_is_not_found_and_min_score_gates() -> None:
    far = TRUE + np.array([1.0, 0.0, 0.0])
    m = match(FIELD, POINTS, far, SearchWindow(0.1, np.radians(2.0)), min_score=0.1)
    assert m is None or np.hypot(*(m.pose[:2] - TRUE[:2])) > 0.5
    assert correlative(FIELD, POINTS, TRUE, WINDOW, min_score=1.01) is None


def test_window_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="linear"):
        SearchWindow(-1.0, 0.1)
    with pytest.raises(ValueError, match="angular"):
        SearchWindow(0.1, 4.0)


def test_match_composes_with_frames() -> None:
    # The same scan matched in a shifted copy of the field lands shifted by the same amount.
    shifted = LikelihoodField(FIELD.values.copy(), (FIELD.origin[0] + 1.0, FIELD.origin[1]), 0.05)
    m = match(shifted, POINTS, compose([1.0, 0.0, 0.0], TRUE), WINDOW)
    assert m is not None
    assert m.pose[0] == pytest.approx(TRUE[0] + 1.0, abs=0.03)


def test_prior_information_is_the_search_penalty_in_refinement_units() -> None:
    # I = 2 n r̄ diag(w_t, w_t, w_r), r̄ the mean residual at the pose, floored.
    w = (5.0, 6.5)
    r_mean = float(np.mean(1.0 - FIELD.bilinear(transform_points(TRUE, POINTS))[0]))
    info = prior_information(FIELD, POINTS, TRUE, w)
    n = POINTS.shape[0]
    assert info == pytest.approx(np.diag([5.0, 5.0, 6.5]) * 2.0 * n * r_mean)
    # A worse fit leans more on the prior, a perfect one keeps the floor.
    off = TRUE + np.array([0.04, 0.0, 0.02])
    assert prior_information(FIELD, POINTS, off, w)[2, 2] > info[2, 2]
    perfect = LikelihoodField(np.ones_like(FIELD.values), FIELD.origin, FIELD.resolution)
    floor = prior_information(perfect, POINTS, TRUE, w)
    assert floor == pytest.approx(np.diag([5.0, 5.0, 6.5]) * 2.0 * n * PRIOR_MIN_RESIDUAL)
    assert not prior_information(FIELD, POINTS[:0], TRUE, w).any()
    with pytest.raises(ValueError, match="prior_weight"):
        prior_information(FIELD, POINTS, TRUE, (-1.0, 6.5))


def test_odometry_prior_keeps_little_of_a_heading_error() -> None:
    # What a match keeps of the prediction's heading error goes, in SLAM, into the map, and
    # the next scan is matched against that map.  With the prior at n·w the refinement kept
    # 13 % of it here (median over these offsets; 14 % in the factory survey, whose maps then
    # came out turned by up to 2°).  With the search's own trade-off it keeps about 7 %.
    rng = np.random.default_rng(0)
    kept = []
    for _ in range(24):
        off = np.array([*rng.uniform(-0.05, 0.05, 2), np.radians(rng.uniform(-3.0, 3.0))])
        guess = TRUE + off
        free = match(FIELD, POINTS, guess, WINDOW)
        pulled = match(FIELD, POINTS, guess, WINDOW, prior_weight=(5.0, 6.5), refine_prior="search")
        assert free is not None and pulled is not None
        kept.append(float(pulled.pose[2] - free.pose[2]) / float(guess[2] - free.pose[2]))
    assert float(np.median(kept)) < 0.10, kept
    with pytest.raises(ValueError, match="refine_prior"):
        match(FIELD, POINTS, TRUE, WINDOW, refine_prior="odometry")  # type: ignore[arg-type]
