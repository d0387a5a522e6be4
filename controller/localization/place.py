"""Place recognition for loop closure: a scan matched against a whole old submap, wherever in
it and however turned, coarse to fine, and believed only when the best place is unique.

The recency search of :mod:`controller.localization.slam` looks for a node within a metre or
so of where the estimate puts it; once the estimate has drifted further than that (a long
loop through corridors), the robot can be back at a place it mapped and never see it.
Cartographer's global constraint builder (Hess et al. 2016) then matches the scan against
each candidate submap over the submap's whole extent.  The same is done here in two stages:

1. *Coarse*: the submap's likelihood field max-pooled to ``coarse_factor`` × its cells, the
   scan thinned, and an exact branch-and-bound search over every translation that puts the
   scan's origin within the submap's own path (widened by ``margin``) and every rotation
   within ``angular`` of the guess — keeping the best few distinct hypotheses.
   :func:`search_submaps` (what :class:`~controller.localization.slam.Slam` uses) does this
   for every candidate submap in one search, so one submap's best score prunes the others';
   :func:`place_hypotheses` does it for one submap with
   :func:`~controller.localization.matcher.correlative_top`.
2. *Fine*: each hypothesis refined by the ordinary matcher in a small window on the full field.

A corridor or a row of identical doors matches equally well at several places; such a match
says nothing about where the robot is.  The best fine hypothesis must beat every other one
more than ``min_separation`` away by ``uniqueness`` of score (Lowe's ratio test, applied to
places), or no match is returned.  What passes still goes through the verifier
(:mod:`controller.localization.closures`) before it enters the graph.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from controller.localization.field import LikelihoodField
from controller.localization.matcher import SearchWindow, angular_step, correlative_top, match
from controller.localization.se2 import between, wrap

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


@dataclass(frozen=True)
class PlaceConfig:
    """How a place search runs; see the module docstring."""

    # Coarse cell = factor × the field's cell.  The joint search reads level 1 of it (see
    # :func:`search_submaps`), so a leaf scores over twice that: with 4 (40 cm) the best
    # places of a pillared corridor all saturate near 1 and the places refined are a lottery.
    coarse_factor: int = 2
    coarse_points: int = 120  # scan points kept for the coarse stage
    hypotheses: int = 4  # coarse hypotheses refined
    margin: float = 1.0  # m around the submap's path where the scan's origin may be
    refine_window: SearchWindow = field(
        default_factory=lambda: SearchWindow(linear=0.3, angular=np.radians(3.0))
    )
    min_separation: float = 1.0  # m (or 10°) apart for two hypotheses to be distinct places
    uniqueness: float = 0.06  # the best must beat any distinct place by this score
    # The refined match's largest translational std (m): a scan of two parallel walls fits
    # anywhere along them, and a place match that cannot say where along is no place.
    max_std: float = 0.05

    def __post_init__(self) -> None:
        if not 1 <= self.coarse_factor <= 32:
            raise ValueError(f"coarse_factor must be in [1, 32], got {self.coarse_factor!r}")
        if not 10 <= self.coarse_points <= 100_000:
            raise ValueError(f"coarse_points must be in [10, 100000], got {self.coarse_points!r}")
        if not 1 <= self.hypotheses <= 100:
            raise ValueError(f"hypotheses must be in [1, 100], got {self.hypotheses!r}")
        if not 0 <= self.margin <= 100 or not self.min_separation > 0:
            raise ValueError(
                f"margin must be in [0, 100] m and min_separation > 0, got "
                f"{self.margin!r}, {self.min_separation!r}"
            )
        if not self.max_std > 0:
            raise ValueError(f"max_std must be > 0 m, got {self.max_std!r}")
        if not 0 <= self.uniqueness <= 1:
            raise ValueError(f"uniqueness must be in [0, 1], got {self.uniqueness!r}")


@dataclass(frozen=True)
class PlaceMatch:
    """A refined place hypothesis: the scan's pose in the submap's frame, its fine score and
    the match's largest translational std (m)."""

    pose: F64
    score: float
    std: float


def coarse_field(f: LikelihoodField, factor: int) -> LikelihoodField:
    """``f`` max-pooled over ``factor`` × ``factor`` blocks: a wall anywhere in a block scores
    there, so a scan placed within a coarse cell of its true pose still scores high."""
    if factor <= 1:
        return f
    h, w = f.shape
    hp, wp = -(-h // factor) * factor, -(-w // factor) * factor
    v = np.zeros((hp, wp), dtype=np.float32)
    v[:h, :w] = f.values
    pooled = v.reshape(hp // factor, factor, wp // factor, factor).max(axis=(1, 3))
    # At least 3×3 with a zero border (LikelihoodField zeroes its outer ring).
    pooled = np.pad(pooled, 1)
    res = f.resolution * factor
    return LikelihoodField(pooled, (f.origin[0] - res, f.origin[1] - res), res)


def thin_points(points: F64, n: int) -> F64:
    if points.shape[0] <= n:
        return points
    return points[np.linspace(0, points.shape[0] - 1, n).astype(np.int64)]


def place_hypotheses(
    fine: LikelihoodField,
    coarse: LikelihoodField,
    points: F64,
    guess: F64,
    path: F64,
    angular: float,
    min_score: float,
    config: PlaceConfig | None = None,
) -> list[PlaceMatch]:
    """The distinct places, best first, where ``points`` (robot frame) fit the submap whose
    fields are ``fine`` and ``coarse``: translations within ``config.margin`` of the bounding
    box of ``path`` (the submap's node positions, (k, 2), in its frame), rotations within
    ``angular`` of ``guess[2]``; refined on the fine field.  Use :func:`unique_best` to pick."""
    cfg = config or PlaceConfig()
    if points.shape[0] < 10 or path.shape[0] == 0:
        return []
    lo = path.min(axis=0) - cfg.margin
    hi = path.max(axis=0) + cfg.margin
    centre = 0.5 * (lo + hi)
    half = float(max(hi[0] - lo[0], hi[1] - lo[1])) / 2.0
    start = np.array([centre[0], centre[1], guess[2]])
    window = SearchWindow(linear=min(half, 100.0), angular=min(float(angular), np.pi))
    pts = thin_points(points, cfg.coarse_points)
    # A slack of a tenth of the score keeps runner-up places alive through the pruning, so
    # the uniqueness test sees them.
    coarse_top = correlative_top(
        coarse,
        pts,
        start,
        window,
        count=8 * cfg.hypotheses,
        slack=0.1,
        min_score=0.5 * min_score,
    )
    # Distinct places only: a hypothesis within ``min_separation`` of a better one is the
    # same place (turned a little, or a cell off), not a rival.
    seeds: list[F64] = []
    for pose, _ in coarse_top:
        if all(distinct_places(pose, q, cfg.min_separation) for q in seeds):
            seeds.append(pose)
        if len(seeds) >= cfg.hypotheses:
            break
    out: list[PlaceMatch] = []
    for pose in seeds:
        m = match(fine, points, pose, cfg.refine_window, 0.0)
        if m is not None:
            cov = m.covariance[:2, :2]
            std = float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (cov + cov.T)).max(), 0.0)))
            out.append(PlaceMatch(m.pose, m.score, std))
    out.sort(key=lambda h: -h.score)
    return out


def unique_best(
    hypotheses: list[tuple[F64, PlaceMatch]], min_score: float, config: PlaceConfig | None = None
) -> int | None:
    """Index of the best of ``hypotheses`` ((pose in a common frame, match) pairs, from one
    submap or several) if it scores ``min_score``, is well constrained (``max_std``) and
    beats every place more than ``min_separation`` away from it by ``uniqueness``; else
    ``None``."""
    cfg = config or PlaceConfig()
    if not hypotheses:
        return None
    best = max(range(len(hypotheses)), key=lambda i: hypotheses[i][1].score)
    where, h = hypotheses[best]
    if h.score < min_score or h.std > cfg.max_std:
        return None
    rival = max(
        (m.score for p, m in hypotheses if distinct_places(where, p, cfg.min_separation)),
        default=0.0,
    )
    return best if h.score - rival >= cfg.uniqueness else None


def distinct_places(a: F64, b: F64, separation: float) -> bool:
    d = between(a, b)
    return bool(np.hypot(d[0], d[1]) > separation or abs(wrap(d[2])) > np.radians(10.0))


@dataclass(frozen=True)
class PlaceCandidate:
    """One submap in a joint place search: its max-pooled field (submap frame), the scan's
    estimated pose in that frame (``guess``), its node positions (``path``, (k, 2)) and the
    half-width of the rotations searched around ``guess[2]`` (``angular``, rad)."""

    coarse: LikelihoodField
    guess: F64
    path: F64
    angular: float


@dataclass(frozen=True)
class CoarseHit:
    """A cell-exact pose of the scan in candidate ``index``'s frame and its coarse score."""

    index: int
    pose: F64
    score: float


def search_submaps(
    candidates: list[PlaceCandidate],
    points: F64,
    min_score: float,
    count: int,
    slack: float = 0.1,
    margin: float = 1.0,
    max_depth: int = 8,
    max_rows: int = 60_000,
) -> list[CoarseHit]:
    """One branch-and-bound search over every candidate submap at once: the ``count`` best
    cell-exact poses (at most one per submap, rotation and 4×4-cell block), best first, of
    robot-frame ``points`` on the candidates' coarse fields — every translation that puts the
    scan's origin within ``margin`` of the bounding box of a candidate's path, every rotation
    within its ``angular`` of its guess.  Candidates come nearest first: once they add up to
    ``max_rows`` rotations (memory: a row holds every point's cell), the rest are left out.

    The search tree's roots are (submap, rotation, block of 2^D × 2^D translations) for all
    candidates together, so the exact best score found anywhere prunes every submap's blocks:
    a whole submap whose best block bound is below it costs one bound per rotation.  A block's
    bound is read from level k of the submap's max pyramid
    (:meth:`~controller.localization.field.LikelihoodField.level`), an upper bound of the score
    of every translation in it, so the best leaf equals exhaustive search; with ``slack`` > 0
    every leaf within ``slack`` of the best survives, so runner-up places in other submaps
    are there for the uniqueness test.  Submap-by-submap search finds the same best but
    cannot prune one submap by another's score, and a few submaps per attempt may all miss
    the right one."""
    if count < 1 or not 0.0 <= slack <= 1.0:
        raise ValueError(f"need count >= 1 and slack in [0, 1], got {count!r}, {slack!r}")
    n = points.shape[0]
    if n == 0 or not candidates:
        return []
    res = candidates[0].coarse.resolution
    if any(abs(c.coarse.resolution - res) > 1e-12 for c in candidates):
        raise ValueError("all candidates' coarse fields must share one resolution")
    step = angular_step(points, res)
    # Per row (one candidate × one rotation): the candidate, the points' cells at the lowest
    # translation of its box, the box's size in cells.
    rows_c: list[int] = []
    rows_th: list[float] = []
    lo_all: list[F64] = []
    size_all: list[tuple[int, int]] = []
    for i, c in enumerate(candidates):
        if c.path.shape[0] == 0:
            lo_all.append(np.zeros(2))
            size_all.append((0, 0))
            continue
        na = int(np.floor(min(float(c.angular), np.pi) / step))
        if len(rows_c) + 2 * na + 1 > max_rows:
            lo_all.append(np.zeros(2))
            size_all.append((0, 0))
            continue
        lo, hi = c.path.min(axis=0) - margin, c.path.max(axis=0) + margin
        sx = int(np.floor((hi[0] - lo[0]) / res)) + 1
        sy = int(np.floor((hi[1] - lo[1]) / res)) + 1
        lo_all.append(lo)
        size_all.append((sx, sy))
        for j in range(-na, na + 1):
            rows_c.append(i)
            rows_th.append(float(c.guess[2]) + step * j)
    if not rows_c:
        return []
    rc = np.asarray(rows_c, dtype=np.int64)
    th = np.asarray(rows_th)
    lo_arr = np.asarray(lo_all)[rc]
    cs, sn = np.cos(th)[:, None], np.sin(th)[:, None]
    px = lo_arr[:, 0:1] + cs * points[:, 0] - sn * points[:, 1]
    py = lo_arr[:, 1:2] + sn * points[:, 0] + cs * points[:, 1]
    orig = np.array([candidates[i].coarse.origin for i in range(len(candidates))])[rc]
    cx = np.floor((px - orig[:, 0:1]) / res).astype(np.int64)
    cy = np.floor((py - orig[:, 1:2]) / res).astype(np.int64)
    shapes = np.array([c.coarse.shape for c in candidates], dtype=np.int64)  # (h, w)
    sizes = np.array(size_all, dtype=np.int64)
    size_x, size_y = sizes[rc, 0], sizes[rc, 1]
    biggest = int(max(size_x.max(), size_y.max()))
    depth = 0
    while (1 << depth) < biggest and depth < max_depth:
        depth += 1
    # Every candidate's pyramid levels, packed end to end: one flat array per level.  A leaf
    # stands for the translations of its whole coarse cell [t, t + cell): over them a point
    # moves within two coarse cells, so a leaf reads level 1 (the max over 2 × 2 cells) and a
    # block of 2^k leaves level k + 1 — then no pose of the fine field scores more than the
    # leaf whose cell holds its translation (same rotation), and ``min_score`` may be the
    # fine threshold itself.
    offsets = np.concatenate(([0], np.cumsum(shapes[:, 0] * shapes[:, 1])[:-1])).astype(np.int64)
    levels = [
        np.concatenate([c.coarse.level(k + 1).reshape(-1) for c in candidates])
        for k in range(depth + 1)
    ]

    def bound(k: int, r: I64, tx: I64, ty: I64) -> F64:
        # Rows stay ordered by candidate through the descent (roots are built in row order,
        # children repeat their parent), so each candidate's blocks are one slice, clipped to
        # its own grid with scalar bounds.
        lev = levels[k]
        out = np.empty(r.shape[0], dtype=np.float64)
        cand = rc[r]
        cuts = np.flatnonzero(np.diff(cand)) + 1
        chunk = max(1, 1_000_000 // n)
        for a, z in zip(np.r_[0, cuts], np.r_[cuts, r.size], strict=True):
            i = int(cand[a])
            hi_x, hi_y = int(shapes[i, 1]) - 1, int(shapes[i, 0]) - 1
            for s in range(int(a), int(z), chunk):
                sl = slice(s, min(s + chunk, int(z)))
                rr = r[sl]
                ix = cx[rr] + tx[sl, None]
                iy = cy[rr] + ty[sl, None]
                np.clip(ix, 0, hi_x, out=ix)
                np.clip(iy, 0, hi_y, out=iy)
                iy *= hi_x + 1
                iy += ix
                iy += int(offsets[i])
                out[sl] = lev.take(iy).sum(axis=1, dtype=np.float64)
        out /= n
        return out

    def children(r: I64, tx: I64, ty: I64, k: int) -> tuple[I64, I64, I64]:
        half = 1 << (k - 1)
        orr = np.repeat(r, 4)
        ox = np.repeat(tx, 4) + np.tile(np.array([0, half, 0, half]), r.size)
        oy = np.repeat(ty, 4) + np.tile(np.array([0, 0, half, half]), r.size)
        ok = (ox < size_x[orr]) & (oy < size_y[orr])
        return orr[ok], ox[ok], oy[ok]

    b = 1 << depth
    nbx = -(-size_x // b)
    nby = -(-size_y // b)
    per_row = nbx * nby
    r = np.repeat(np.arange(rc.size, dtype=np.int64), per_row)
    within = np.arange(r.size, dtype=np.int64) - np.repeat(np.cumsum(per_row) - per_row, per_row)
    tx = (within // nby[r]) * b
    ty = (within % nby[r]) * b
    # A greedy depth-first descent from the best root gives an exact score that prunes most
    # blocks of every submap before the breadth-first pass.
    best_score = float(min_score)
    gr, gx_, gy_ = r, tx, ty
    for k in range(depth, -1, -1):
        if gr.size == 0:
            break
        bd = bound(k, gr, gx_, gy_)
        j = int(np.argmax(bd))
        if k == 0:
            best_score = max(best_score, float(bd[j]))
            break
        gr, gx_, gy_ = children(gr[j : j + 1], gx_[j : j + 1], gy_[j : j + 1], k)
    floor = max(float(min_score), best_score - slack)
    leaves: tuple[I64, I64, I64, F64] | None = None
    for k in range(depth, -1, -1):
        if r.size == 0:
            break
        bd = bound(k, r, tx, ty)
        keep = bd >= floor
        if k == 0:
            leaves = (r[keep], tx[keep], ty[keep], bd[keep])
            break
        r, tx, ty = children(r[keep], tx[keep], ty[keep], k)
    if leaves is None or leaves[0].size == 0:
        return []
    lr, lx, ly, ls = leaves
    order = np.argsort(-ls, kind="stable")
    out: list[CoarseHit] = []
    seen: set[tuple[int, int, int, int]] = set()
    for j in order:
        row = int(lr[j])
        key = (int(rc[row]), int(np.floor(th[row] / (4 * step))), int(lx[j]) // 4, int(ly[j]) // 4)
        if key in seen:
            continue
        seen.add(key)
        i = int(rc[row])
        lo = lo_all[i]
        pose = np.array([lo[0] + lx[j] * res, lo[1] + ly[j] * res, wrap(float(th[row]))])
        out.append(CoarseHit(i, pose, float(ls[j])))
        if len(out) >= count:
            break
    return out
