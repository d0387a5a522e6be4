"""Place recognition for loop closure: a scan matched against a whole old submap, wherever in
it and however turned, coarse to fine, and believed only when the best place is unique.

The recency search of :mod:`controller.localization.slam` looks for a node within a metre or
so of where the estimate puts it; once the estimate has drifted further than that (a long
loop through corridors), the robot can be back at a place it mapped and never see it.
Cartographer's global constraint builder (Hess et al. 2016) then matches the scan against
each candidate submap over the submap's whole extent.  The same is done here in two stages:

1. *Coarse*: the submap's likelihood field max-pooled to ``coarse_factor`` × its cells, the
   scan thinned, and the exact branch-and-bound search of
   :func:`~controller.localization.matcher.correlative_top` over every translation that puts
   the scan's origin within the submap's own path (widened by ``margin``) and every rotation
   within ``angular`` of the guess — keeping the best few distinct hypotheses.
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
from controller.localization.matcher import SearchWindow, correlative_top, match
from controller.localization.se2 import between, wrap

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PlaceConfig:
    """How a place search runs; see the module docstring."""

    coarse_factor: int = 4  # coarse cell = factor × the field's cell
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


def _thin(points: F64, n: int) -> F64:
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
    pts = _thin(points, cfg.coarse_points)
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
        if all(_apart(pose, q, cfg.min_separation) for q in seeds):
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
        (m.score for p, m in hypotheses if _apart(where, p, cfg.min_separation)), default=0.0
    )
    return best if h.score - rival >= cfg.uniqueness else None


def _apart(a: F64, b: F64, separation: float) -> bool:
    d = between(a, b)
    return bool(np.hypot(d[0], d[1]) > separation or abs(wrap(d[2])) > np.radians(10.0))
