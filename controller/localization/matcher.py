"""Scan matching — correlative branch-and-bound search, then Gauss–Newton.

The correlative search (Olson 2009, "Real-time correlative scan matching"; the
branch-and-bound over max-pooled grids of Hess et al. 2016) finds the best cell-exact pose in a
window of translations × rotations, exactly, without evaluating most of them.  The
Gauss–Newton step (Kohlbrecher et al. 2011, Hector SLAM) then refines that pose continuously
on the bilinearly interpolated field, with an optional odometry prior.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from controller.localization.field import LikelihoodField
from controller.localization.se2 import transform_points, wrap

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


@dataclass(frozen=True)
class SearchWindow:
    """Half-widths of the correlative search: ``linear`` metres in x and y, ``angular`` radians."""

    linear: float
    angular: float

    def __post_init__(self) -> None:
        if not 0 <= self.linear <= 100:
            raise ValueError(f"linear must be in [0, 100] m, got {self.linear!r}")
        if not 0 <= self.angular <= np.pi:
            raise ValueError(f"angular must be in [0, pi] rad, got {self.angular!r}")


@dataclass(frozen=True)
class Match:
    """A scan-match result: pose, mean field value of the points there (0…1), 3×3 covariance."""

    pose: F64
    score: float
    covariance: F64


def angular_step(points: F64, resolution: float) -> float:
    """Rotation step that moves the far points (90th percentile range) by about one cell."""
    r = np.hypot(points[:, 0], points[:, 1])
    far = float(np.percentile(r, 90)) if r.size else 1.0
    far = max(far, 4 * resolution)
    return float(np.arccos(1.0 - resolution**2 / (2.0 * far**2)))


def correlative(
    field: LikelihoodField,
    points: F64,
    guess: F64,
    window: SearchWindow,
    ang_step: float | None = None,
    min_score: float = 0.0,
    max_depth: int = 7,
    allowed: npt.NDArray[np.bool_] | None = None,
    prior_weight: tuple[float, float] | None = None,
) -> tuple[F64, float] | None:
    """Best pose (cell-exact) of robot-frame ``points``; see :func:`correlative_top`."""
    top = correlative_top(
        field, points, guess, window, 1, 0.0, ang_step, min_score, max_depth, allowed, prior_weight
    )
    return top[0] if top else None


def correlative_top(
    field: LikelihoodField,
    points: F64,
    guess: F64,
    window: SearchWindow,
    count: int = 1,
    slack: float = 0.0,
    ang_step: float | None = None,
    min_score: float = 0.0,
    max_depth: int = 7,
    allowed: npt.NDArray[np.bool_] | None = None,
    prior_weight: tuple[float, float] | None = None,
) -> list[tuple[F64, float]]:
    """The ``count`` best poses (cell-exact), best first, of robot-frame ``points`` of robot-frame ``points`` in ``field`` around ``guess``.

    Branch and bound: translations are grouped in blocks of 2^k cells whose score bound is
    read from pyramid level k; blocks whose bound is below the best exact score found so far
    are pruned, so the result equals exhaustive search.  Returns ``None`` when nothing scores
    ``min_score`` (mean field value, 0…1) or more.  With ``slack`` > 0 every pose within
    ``slack`` of the best survives the pruning, and the ``count`` best of those come back
    (at most one per rotation and 4×4-cell block, so they are distinct hypotheses).
    ``allowed`` (``[iy, ix]`` over the
    (2w+1)² translation offsets, w = ceil(linear / resolution)) restricts the search to
    those translations, e.g. the free cells of a known map.

    ``prior_weight`` (w_t per m², w_r per rad²) subtracts w_t·|Δt|² + w_r·Δθ² from the score
    of a pose Δ away from ``guess`` (Olson's motion prior): in a corridor, where the scan
    alone cannot tell how far along it the robot is, odometry decides.  Bounds subtract the
    smallest penalty inside a block, so the search stays exact.  The returned score is the
    penalised one.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    if not 0.0 <= slack <= 1.0:
        raise ValueError(f"slack must be in [0, 1], got {slack!r}")
    n = points.shape[0]
    if n == 0:
        return []
    res = field.resolution
    step = ang_step if ang_step is not None else angular_step(points, res)
    if not step > 0:
        raise ValueError(f"ang_step must be > 0 rad, got {step!r}")
    na = int(np.floor(window.angular / step))
    thetas = guess[2] + step * np.arange(-na, na + 1)
    dth2 = (step * np.arange(-na, na + 1)) ** 2
    wl = int(np.ceil(window.linear / res))
    # Cell of every point for every candidate rotation, with the window's lowest translation.
    c, s = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
    px = guess[0] + c * points[:, 0] - s * points[:, 1]
    py = guess[1] + s * points[:, 0] + c * points[:, 1]
    cx = np.floor((px - field.origin[0]) / res).astype(np.int64) - wl
    cy = np.floor((py - field.origin[1]) / res).astype(np.int64) - wl
    h, w = field.shape
    size = 2 * wl + 1
    depth = 0
    while (1 << depth) < size and depth < max_depth:
        depth += 1
    masks: list[npt.NDArray[np.bool_]] = []
    if allowed is not None:
        if allowed.shape != (size, size):
            raise ValueError(f"allowed must have shape ({size}, {size}), got {allowed.shape}")
        masks.append(allowed)
        for k in range(1, depth + 1):
            half = 1 << (k - 1)
            m = masks[-1].copy()
            m[:-half, :] |= masks[-1][half:, :]
            m[:, :-half] |= m[:, half:].copy()
            masks.append(m)

    def bound(k: int, a: I64, tx: I64, ty: I64) -> F64:
        lev = field.level(k).reshape(-1)
        out = np.empty(a.shape[0], dtype=np.float64)
        chunk = max(1, 1_000_000 // n)
        for i in range(0, a.shape[0], chunk):
            sl = slice(i, i + chunk)
            ix = cx[a[sl]] + tx[sl, None]
            iy = cy[a[sl]] + ty[sl, None]
            np.clip(ix, 0, w - 1, out=ix)
            np.clip(iy, 0, h - 1, out=iy)
            iy *= w
            iy += ix
            out[sl] = lev.take(iy).sum(axis=1, dtype=np.float64)
        out /= n
        if prior_weight is not None:
            bk = 1 << k
            # Nearest offset to the guess (wl) inside [t, t + bk - 1], per axis.
            ddx = np.maximum(0, np.maximum(tx - wl, wl - (tx + bk - 1))) * res
            ddy = np.maximum(0, np.maximum(ty - wl, wl - (ty + bk - 1))) * res
            out -= prior_weight[0] * (ddx**2 + ddy**2) + prior_weight[1] * dth2[a]
        if masks:
            out[~masks[k][ty, tx]] = -1.0
        return out

    b = 1 << depth
    starts = np.arange(0, size, b, dtype=np.int64)
    ga, gx, gy = np.meshgrid(np.arange(thetas.size), starts, starts, indexing="ij")
    a, tx, ty = ga.ravel(), gx.ravel(), gy.ravel()
    best_score = min_score
    best: tuple[int, int, int] | None = None
    # Depth-first greedy descent first, to get a good exact score that prunes most blocks.
    ga_, gx_, gy_ = a, tx, ty
    for k in range(depth, -1, -1):
        bd = bound(k, ga_, gx_, gy_)
        if k == 0:
            j = int(np.argmax(bd))
            if bd[j] >= best_score:
                best_score, best = float(bd[j]), (int(ga_[j]), int(gx_[j]), int(gy_[j]))
            break
        j = int(np.argmax(bd))
        ga_, gx_, gy_ = _children(ga_[j : j + 1], gx_[j : j + 1], gy_[j : j + 1], k, size)
    survivors: tuple[I64, I64, I64, F64] | None = None
    for k in range(depth, -1, -1):
        if a.size == 0:
            break
        bd = bound(k, a, tx, ty)
        keep = bd >= best_score - slack
        if k == 0:
            if keep.any():
                survivors = (a[keep], tx[keep], ty[keep], bd[keep])
            break
        a, tx, ty = _children(a[keep], tx[keep], ty[keep], k, size)
    if survivors is None:
        if best is None:
            return []
        survivors = (
            np.array([best[0]]),
            np.array([best[1]]),
            np.array([best[2]]),
            np.array([best_score]),
        )
    sa, sx, sy, sb = survivors
    ok = sb >= min_score
    sa, sx, sy, sb = sa[ok], sx[ok], sy[ok], sb[ok]
    order = np.argsort(-sb, kind="stable")
    out: list[tuple[F64, float]] = []
    seen: set[tuple[int, int, int]] = set()
    for j in order:
        key = (int(sa[j]) // 4 if count > 1 else int(sa[j]), int(sx[j]) // 4, int(sy[j]) // 4)
        if count > 1 and key in seen:
            continue
        seen.add(key)
        pose = np.array(
            [guess[0] + (sx[j] - wl) * res, guess[1] + (sy[j] - wl) * res, wrap(thetas[sa[j]])]
        )
        out.append((pose, float(sb[j])))
        if len(out) >= count:
            break
    return out


def _children(a: I64, tx: I64, ty: I64, k: int, size: int) -> tuple[I64, I64, I64]:
    half = 1 << (k - 1)
    oa = np.repeat(a, 4)
    ox = np.repeat(tx, 4) + np.tile(np.array([0, half, 0, half]), a.size)
    oy = np.repeat(ty, 4) + np.tile(np.array([0, 0, half, half]), a.size)
    ok = (ox < size) & (oy < size)
    return oa[ok], ox[ok], oy[ok]


def surface_directions(
    points: F64, max_gap: float = 0.3, gap_per_m: float = 0.05, max_bend: float = np.radians(30.0)
) -> tuple[F64, F64]:
    """How a scan's surfaces constrain its translation: eigenvalues (ascending, summing to 1)
    and eigenvectors (columns) of the mean n·nᵀ of its points' surface normals.

    A point constrains the translation only along its surface normal (point-to-line ICP's
    information, Censi 2007), so a direction that few normals point along is one the scan
    cannot fix: the axis of a corridor, λ₀ ≈ 0.  The normals come from the neighbours in scan
    order (``points`` as the beams ran, e.g. after :func:`~controller.localization.slam.voxel_filter`):
    a point counts only when both neighbours are within ``max_gap`` + ``gap_per_m`` × its range
    and the two segments bend by at most ``max_bend`` (corners and depth jumps say nothing
    reliable).  This reads the scene's geometry, not a field's gradient: a likelihood field
    drawn from sparse far returns has bumps along a featureless wall (one per old return), and
    its Hessian sees those as structure.  With fewer than 10 usable points the answer is
    isotropic (0.5, 0.5): nothing is known to be degenerate.
    """
    if not (max_gap > 0 and gap_per_m >= 0 and 0 < max_bend < np.pi):
        raise ValueError(
            f"need max_gap > 0, gap_per_m >= 0, 0 < max_bend < pi; got {max_gap}, "
            f"{gap_per_m}, {max_bend}"
        )
    iso = (np.array([0.5, 0.5]), np.eye(2))
    if points.shape[0] < 12:
        return iso
    a = points[1:-1] - points[:-2]
    b = points[2:] - points[1:-1]
    la = np.hypot(a[:, 0], a[:, 1])
    lb = np.hypot(b[:, 0], b[:, 1])
    r = np.hypot(points[1:-1, 0], points[1:-1, 1])
    gap = max_gap + gap_per_m * r
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.sum(a * b, axis=1) / (la * lb)
    ok = (la <= gap) & (lb <= gap) & (la > 0) & (lb > 0) & (cos >= np.cos(max_bend))
    if int(ok.sum()) < 10:
        return iso
    t = (a[ok] + b[ok]) / (la[ok] + lb[ok])[:, None]
    t /= np.hypot(t[:, 0], t[:, 1])[:, None]
    n = np.column_stack((-t[:, 1], t[:, 0]))
    cov = n.T @ n / n.shape[0]
    w, v = np.linalg.eigh(cov)
    return np.asarray(w, dtype=np.float64), np.asarray(v, dtype=np.float64)


#: Floor of the mean residual in :func:`prior_information`.
PRIOR_MIN_RESIDUAL = 0.01


def prior_information(
    field: LikelihoodField, points: F64, pose: F64, prior_weight: tuple[float, float]
) -> F64:
    """The refinement's prior information (3×3) that trades fit for distance from the prior
    as the correlative search's score penalty does (see :func:`correlative_top`).

    The search maximises mean M − w·|Δ|²; at its optimum ∇ mean M = 2w·Δ.  The refinement
    minimises Σ (1 − M)² + Δᵀ I Δ, whose gradient in the fit is −2 Σ (1 − M) ∇M
    ≈ −2 n·r̄·∇ mean M, with r̄ = mean (1 − M) at ``pose``.  The two agree for
    I = 2·n·r̄·diag(w_t, w_t, w_r).

    Measured, why it matters: a plain n·w is 1 / (2 r̄) ≈ 7 times stronger at the scores a
    mapping robot gets (mean M ≈ 0.93).  With it every local SLAM match kept 14 % of the
    odometry's heading error and half its translation error, and over a survey those
    leftovers added up: a factory map built on odometry that drifted 17° came out turned by
    2° (the bad `cleanfleet sim` runs); with this one a match keeps 3 % and 15-18 %.  ``r̄``
    is floored at 0.01 so a scan that fits perfectly still has a prior along directions the
    walls leave open.
    """
    wt, wr = (float(v) for v in prior_weight)
    if not (wt >= 0 and wr >= 0 and np.isfinite(wt) and np.isfinite(wr)):
        raise ValueError(f"prior_weight must be two finite weights >= 0, got {prior_weight!r}")
    n = points.shape[0]
    if n == 0:
        return np.zeros((3, 3))
    r_mean = float(np.mean(1.0 - field.bilinear(transform_points(pose, points))[0]))
    scale = 2.0 * n * max(r_mean, PRIOR_MIN_RESIDUAL)
    info: F64 = np.diag([wt, wt, wr]) * scale
    return info


def refine(
    field: LikelihoodField,
    points: F64,
    guess: F64,
    prior: F64 | None = None,
    prior_info: F64 | None = None,
    iterations: int = 12,
) -> Match:
    """Gauss–Newton on Σ (1 − M(T·p))² (+ an odometry prior), bilinear M (Hector SLAM).

    ``prior`` is a pose the result is pulled towards with information ``prior_info`` (3×3;
    :func:`prior_information` gives the one that matches a search's ``prior_weight``).
    The returned covariance is the inverse Gauss–Newton Hessian scaled by the residual variance.
    """
    pose = np.array(guess, dtype=np.float64)
    n = points.shape[0]
    if n == 0:
        raise ValueError("points must not be empty")
    px, py = points[:, 0], points[:, 1]
    use_prior = prior is not None and prior_info is not None

    def linearise(p: F64) -> tuple[float, F64, F64]:
        wp = transform_points(p, points)
        val, dx, dy = field.bilinear(wp)
        r = 1.0 - val
        c, s = np.cos(p[2]), np.sin(p[2])
        dth = dx * (-s * px - c * py) + dy * (c * px - s * py)
        J = np.column_stack((-dx, -dy, -dth))
        H = J.T @ J
        g = J.T @ r
        cost = float(r @ r)
        if use_prior:
            assert prior is not None and prior_info is not None
            e = p - prior
            e[2] = wrap(e[2])
            H = H + prior_info
            g = g + prior_info @ e
            cost += float(e @ prior_info @ e)
        return cost, H, g

    cost, H, g = linearise(pose)
    lam = 1e-3
    # Levenberg–Marquardt: the field is narrow (σ ≈ one cell), so a plain Gauss–Newton step
    # overshoots; a step is taken only if it lowers the cost.
    for _ in range(iterations):
        H_d = H + np.diag(lam * np.maximum(np.diag(H), 1e-9) + 1e-9)
        delta = -np.linalg.solve(H_d, g)
        cand = pose + delta
        cand[2] = float(wrap(cand[2]))
        c_new, H_new, g_new = linearise(cand)
        if c_new < cost:
            pose, cost, H, g = cand, c_new, H_new, g_new
            lam = max(lam / 3.0, 1e-7)
            if abs(delta[0]) < 1e-4 and abs(delta[1]) < 1e-4 and abs(delta[2]) < 1e-4:
                break
        else:
            lam *= 8.0
            if lam > 1e4:
                break
    wp = transform_points(pose, points)
    val = field.bilinear(wp)[0]
    sigma2 = max(float(np.mean((1.0 - val) ** 2)), 1e-4)
    try:
        cov = np.asarray(np.linalg.inv(H + 1e-9 * np.eye(3)) * sigma2, dtype=np.float64)
    except np.linalg.LinAlgError:
        cov = np.diag([1.0, 1.0, 1.0])
    return Match(pose=pose, score=float(np.mean(val)), covariance=cov)


def match(
    field: LikelihoodField,
    points: F64,
    guess: F64,
    window: SearchWindow,
    min_score: float = 0.0,
    prior_weight: tuple[float, float] | None = None,
    ang_step: float | None = None,
    refine_prior: Literal["points", "search"] = "points",
) -> Match | None:
    """Correlative search then Gauss–Newton refinement; ``None`` if the search found nothing.

    With ``prior_weight`` (see :func:`correlative`) both stages are pulled towards ``guess``
    (the odometry prediction).  ``refine_prior`` says how hard the refinement is pulled:
    ``"points"`` weighs the prior as n·w, a firm hold that suits tracking on a fixed map,
    where what the prior keeps of odometry's error is gone at the next scan; ``"search"``
    uses :func:`prior_information`, the search's own balance between fit and prior, which
    SLAM needs because what a match keeps goes into the map it is matched against next.
    A refinement that wanders off the searched cell keeps the correlative pose.  The score
    is the unpenalised mean field value.
    """
    if refine_prior not in ("points", "search"):
        raise ValueError(f"refine_prior must be 'points' or 'search', got {refine_prior!r}")
    found = correlative(
        field,
        points,
        guess,
        window,
        ang_step=ang_step,
        min_score=min_score,
        prior_weight=prior_weight,
    )
    if found is None:
        return None
    pose0 = found[0]
    info = None
    if prior_weight is not None:
        if refine_prior == "search":
            info = prior_information(field, points, pose0, prior_weight)
        else:
            info = np.diag([prior_weight[0], prior_weight[0], prior_weight[1]]) * points.shape[0]
    m = refine(field, points, pose0, prior=guess if info is not None else None, prior_info=info)
    moved = np.hypot(*(m.pose[:2] - pose0[:2]))
    if moved > 2.0 * field.resolution:
        wp = transform_points(pose0, points)
        score = float(np.mean(field.bilinear(wp)[0]))
        return Match(pose=pose0, score=score, covariance=m.covariance)
    return m
