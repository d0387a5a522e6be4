"""The joint multi-resolution place search (:func:`controller.localization.place.search_submaps`):
its bounds are admissible (a max-pooled grid never scores a pose below the fine grid, a pyramid
level never below any translation in its block), its branch and bound returns what exhaustive
search over every submap's leaves would, and it finds a transform planted in one of several
random submaps."""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.localization.field import LikelihoodField, field_from_occupied
from controller.localization.matcher import angular_step
from controller.localization.place import PlaceCandidate, coarse_field, search_submaps
from controller.localization.se2 import compose, transform_points
from controller.localization.synthetic import cast

RES = 0.05


def _random_field(rng: np.random.Generator, h: int, w: int) -> LikelihoodField:
    return LikelihoodField(rng.random((h, w)).astype(np.float32) ** 3, (-1.3, 0.7), RES)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), factor=st.integers(2, 6))
def test_the_coarse_grid_never_scores_below_the_fine_one(seed: int, factor: int) -> None:
    rng = np.random.default_rng(seed)
    fine = _random_field(rng, int(rng.integers(3, 60)), int(rng.integers(3, 60)))
    coarse = coarse_field(fine, factor)
    pts = rng.uniform(-2.0, 2.0, size=(50, 2))
    pose = np.array([*rng.uniform(-1.0, 2.0, size=2), rng.uniform(-np.pi, np.pi)])
    world = transform_points(pose, pts)
    # Per point, hence per pose: the bound a coarse cell gives is admissible.
    assert np.all(coarse.lookup(world) >= fine.lookup(world))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), k=st.integers(0, 5))
def test_a_pyramid_level_bounds_every_translation_of_its_block(seed: int, k: int) -> None:
    rng = np.random.default_rng(seed)
    f = _random_field(rng, int(rng.integers(3, 40)), int(rng.integers(3, 40)))
    lev = f.level(k)
    h, w = f.shape
    b = 1 << k
    for dy in range(b):
        for dx in range(b):
            shifted = f.values[min(dy, h - 1) :, min(dx, w - 1) :]
            assert np.all(lev[: shifted.shape[0], : shifted.shape[1]] >= shifted)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), factor=st.integers(2, 5))
def test_the_coarse_best_is_never_below_the_fine_score_of_a_pose_it_covers(
    seed: int, factor: int
) -> None:
    # Branch and bound's admissibility at its finest level: a pose whose translation lies in
    # a leaf's coarse cell (at the leaf's rotation) scores on the fine field no more than the
    # leaf's bound, so a coarse ``min_score`` equal to the fine threshold loses nothing.
    rng = np.random.default_rng(seed)
    # Sparse: a few walls' worth of cells, so a bound that leaves out a neighbour cell shows.
    h, w = int(rng.integers(10, 60)), int(rng.integers(10, 60))
    vals = (rng.random((h, w)) < 0.05) * rng.random((h, w))
    fine = LikelihoodField(vals.astype(np.float32), (-1.3, 0.7), RES)
    # One leaf: the box is a single coarse cell, so the search's best is that leaf's bound.
    coarse = coarse_field(fine, factor)
    corner = rng.uniform(-0.5, 1.5, size=2)
    guess = np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
    cand = PlaceCandidate(coarse, guess, corner[None, :], 0.0)
    pts = rng.uniform(-1.5, 1.5, size=(40, 2))
    hits = search_submaps([cand], pts, 0.0, count=1, slack=0.0, margin=0.0)
    assert len(hits) == 1
    for _ in range(20):
        t = corner + rng.uniform(0.0, coarse.resolution, size=2)
        pose = np.array([t[0], t[1], guess[2]])
        fine_score = float(fine.lookup(transform_points(pose, pts)).mean())
        assert hits[0].score >= fine_score - 1e-6, (hits, fine_score)


def _exhaustive(cands: list[PlaceCandidate], pts: np.ndarray, margin: float) -> float:
    """Best mean value over every leaf the joint search has (same cells), each leaf read on
    the coarse field's level 1: the max over the 2 × 2 coarse cells its translations reach."""
    best = -1.0
    for c in cands:
        res = c.coarse.resolution
        step = angular_step(pts, res)
        lo = c.path.min(axis=0) - margin
        hi = c.path.max(axis=0) + margin
        sx = int(np.floor((hi[0] - lo[0]) / res)) + 1
        sy = int(np.floor((hi[1] - lo[1]) / res)) + 1
        na = int(np.floor(c.angular / step))
        h, w = c.coarse.shape
        for j in range(-na, na + 1):
            th = c.guess[2] + step * j
            p = transform_points(np.array([lo[0], lo[1], th]), pts)
            cx = np.floor((p[:, 0] - c.coarse.origin[0]) / res).astype(int)
            cy = np.floor((p[:, 1] - c.coarse.origin[1]) / res).astype(int)
            for tx in range(sx):
                for ty in range(sy):
                    ix = np.clip(cx + tx, 0, w - 1)
                    iy = np.clip(cy + ty, 0, h - 1)
                    best = max(best, float(c.coarse.level(1)[iy, ix].mean()))
    return best


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_sub=st.integers(1, 4))
def test_branch_and_bound_over_all_submaps_equals_exhaustive_search(seed: int, n_sub: int) -> None:
    rng = np.random.default_rng(seed)
    cands = []
    for _ in range(n_sub):
        fine = _random_field(rng, int(rng.integers(10, 50)), int(rng.integers(10, 50)))
        path = rng.uniform(-0.5, 1.5, size=(int(rng.integers(1, 5)), 2))
        guess = np.array([0.3, 1.0, rng.uniform(-np.pi, np.pi)])
        cands.append(PlaceCandidate(coarse_field(fine, 3), guess, path, np.radians(12.0)))
    pts = rng.uniform(-1.5, 1.5, size=(30, 2))
    hits = search_submaps(cands, pts, 0.0, count=5, slack=0.0, margin=0.3)
    assert hits
    assert abs(hits[0].score - _exhaustive(cands, pts, 0.3)) < 1e-6  # float32 sums
    assert all(a.score >= b.score for a, b in itertools.pairwise(hits))


def _rooms(rng: np.random.Generator) -> np.ndarray:
    """A random 10 × 8 m floor: outer walls and a few random wall pieces (x0, y0, x1, y1)."""
    segs = [[0, 0, 10, 0], [10, 0, 10, 8], [10, 8, 0, 8], [0, 8, 0, 0]]
    for _ in range(8):
        x, y = rng.uniform(1.0, 9.0), rng.uniform(1.0, 7.0)
        a, length = rng.uniform(0, np.pi), rng.uniform(0.5, 3.0)
        segs.append([x, y, x + length * np.cos(a), y + length * np.sin(a)])
    return np.asarray(segs, dtype=np.float64)


def _field_of(segments: np.ndarray) -> LikelihoodField:
    w, h = int(10.0 / RES) + 4, int(8.0 / RES) + 4
    occ = np.zeros((h, w), dtype=bool)
    for x0, y0, x1, y1 in segments:
        n = int(np.hypot(x1 - x0, y1 - y0) / (RES / 2)) + 2
        ix = np.clip((np.linspace(x0, x1, n) / RES).astype(int), 0, w - 1)
        iy = np.clip((np.linspace(y0, y1, n) / RES).astype(int), 0, h - 1)
        occ[iy, ix] = True
    return field_from_occupied(occ, (0.0, 0.0), RES, 0.05)


def test_it_finds_a_transform_planted_in_one_of_several_random_submaps() -> None:
    for seed in range(2):
        rng = np.random.default_rng(seed)
        worlds = [_rooms(rng) for _ in range(6)]
        coarse = [coarse_field(_field_of(w), 4) for w in worlds]
        planted = int(rng.integers(6))
        truth = np.array([rng.uniform(3.0, 7.0), rng.uniform(2.5, 5.5), rng.uniform(-np.pi, np.pi)])
        scan = cast(worlds[planted], truth, n_beams=181, max_range=8.0, noise=0.01, rng=rng)
        pts = scan.points()
        # The estimate is metres and tens of degrees off in every submap's frame.
        guess = compose(truth, np.array([1.5, -2.0, np.radians(25.0)]))
        path = np.array([[2.5, 2.0], [7.5, 6.0]])
        cands = [PlaceCandidate(c, guess, path, np.radians(40.0)) for c in coarse]
        hits = search_submaps(cands, pts[:: max(1, pts.shape[0] // 120)], 0.3, count=4)
        assert hits, seed
        best = hits[0]
        assert best.index == planted, (seed, best)
        d = best.pose - truth
        assert np.hypot(d[0], d[1]) <= 0.3 and abs(d[2]) <= np.radians(3.0), (seed, best.pose)


def test_bad_arguments_are_rejected() -> None:
    f = coarse_field(_random_field(np.random.default_rng(0), 20, 20), 4)
    c = PlaceCandidate(f, np.zeros(3), np.zeros((1, 2)), 0.1)
    pts = np.ones((20, 2))
    for kw in ({"count": 0}, {"count": 1, "slack": 2.0}):
        try:
            search_submaps([c], pts, 0.0, **kw)  # type: ignore[arg-type]
        except ValueError:
            continue
        raise AssertionError(kw)
    other = coarse_field(_random_field(np.random.default_rng(1), 20, 20), 3)
    try:
        search_submaps([c, PlaceCandidate(other, np.zeros(3), np.zeros((1, 2)), 0.1)], pts, 0.0, 1)
    except ValueError as e:
        assert "resolution" in str(e)
    else:
        raise AssertionError("mixed resolutions accepted")
