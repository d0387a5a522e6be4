"""Synthetic worlds of wall segments and an exact laser ray-caster.

For tests and self-checks of matching, SLAM and localization without any recorded data:
scans are cast against line segments (vectorised ray–segment intersection), odometry is the
true increment with seeded Gaussian noise.
"""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt

from controller.lidar.scan import Scan
from controller.localization.se2 import between, compose

F64 = npt.NDArray[np.float64]


def box(x0: float, y0: float, x1: float, y1: float) -> F64:
    """The four walls of an axis-aligned rectangle as segments (4, 4): x0 y0 x1 y1."""
    return np.array(
        [[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]], dtype=np.float64
    )


def loop_world() -> F64:
    """A 14 × 10 m hall around a 6 × 3 m block, with pillars and niches to break symmetry."""
    segs = [box(0, 0, 14, 10), box(4, 3.5, 10, 6.5)]
    for cx, cy, r in [
        (1.0, 1.0, 0.2),
        (13.0, 9.0, 0.3),
        (7.0, 9.3, 0.25),
        (6.0, 0.6, 0.2),
        (0.7, 5.5, 0.3),
        (13.2, 3.0, 0.2),
        (10.0, 5.0, 0.4),
        (4.0, 4.2, 0.3),
    ]:
        segs.append(box(cx - r, cy - r, cx + r, cy + 1.5 * r))
    return np.concatenate(segs)


def loop_path(laps: float = 1.0, step: float = 0.1) -> F64:
    """True poses every ``step`` metres around :func:`loop_world`'s block, counter-clockwise,
    turning smoothly at the corners."""
    corners = np.array([[2.0, 1.8], [12.0, 1.8], [12.0, 8.2], [2.0, 8.2]])
    return polygon_path(corners, laps, step)


def polygon_path(corners: F64, laps: float = 1.0, step: float = 0.1) -> F64:
    """True poses every ``step`` metres along the closed polygon ``corners`` (k, 2), in their
    order, turning smoothly at the corners."""
    if not 0 < laps <= 20 or not 0.01 <= step <= 1.0:
        raise ValueError(f"laps must be in (0, 20] and step in [0.01, 1] m, got {laps}, {step}")
    corners = np.asarray(corners, dtype=np.float64)
    if corners.ndim != 2 or corners.shape[0] < 3 or corners.shape[1] != 2:
        raise ValueError(f"corners must be (k >= 3, 2), got {corners.shape}")
    pts = []
    for k in range(corners.shape[0]):
        a, b = corners[k], corners[(k + 1) % corners.shape[0]]
        n = int(np.ceil(np.hypot(*(b - a)) / step))
        pts.append(a + (b - a) * np.linspace(0, 1, n, endpoint=False)[:, None])
    xy = np.concatenate(pts)
    total = round(laps * xy.shape[0])
    xy = np.concatenate([xy] * int(np.ceil(laps)) + [xy[:1]])[: total + 1]
    d = np.diff(xy, axis=0, append=xy[-1:] + (xy[-1:] - xy[-2:-1]))
    th = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    # Smooth the heading so the robot turns over ~1 m, like a real one, not on the spot.
    kernel = np.ones(9) / 9
    th = np.convolve(np.pad(th, 4, mode="edge"), kernel, mode="valid")
    return np.column_stack((xy, (th + np.pi) % (2 * np.pi) - np.pi))


def polyline_path(points: npt.ArrayLike, step: float = 0.1) -> F64:
    """True poses every ``step`` metres along the open polyline ``points`` (k, 2), turning
    smoothly at its vertices (a U-turn is two close vertices a metre apart)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] < 2 or pts.shape[1] != 2:
        raise ValueError(f"points must be (k >= 2, 2), got {pts.shape}")
    if not 0.01 <= step <= 1.0:
        raise ValueError(f"step must be in [0.01, 1] m, got {step}")
    legs = []
    for a, b in itertools.pairwise(pts):
        n = max(1, int(np.ceil(np.hypot(*(b - a)) / step)))
        legs.append(a + (b - a) * np.linspace(0, 1, n, endpoint=False)[:, None])
    xy = np.concatenate([*legs, pts[-1:]])
    d = np.diff(xy, axis=0, append=xy[-1:] + (xy[-1:] - xy[-2:-1]))
    th = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    kernel = np.ones(9) / 9
    th = np.convolve(np.pad(th, 4, mode="edge"), kernel, mode="valid")
    return np.column_stack((xy, (th + np.pi) % (2 * np.pi) - np.pi))


def ring_world(
    width: float = 30.0,
    height: float = 20.0,
    corridor: float = 3.0,
    seed: int = 0,
    pillar_sides: tuple[int, ...] = (0, 1, 2, 3),
) -> tuple[F64, F64]:
    """A corridor ring (a building's loop of hallways): a ``width`` × ``height`` outer wall, an
    inner block ``corridor`` metres in, and seeded niches and pillars along both walls so
    that places differ — on the sides (0 bottom, 1 right, 2 top, 3 left) in
    ``pillar_sides``; the others are featureless along their length, as long hospital
    corridors are to a short-range laser.  Returns the segments and the corridor's centre line (4 corners) for
    :func:`polygon_path`."""
    if not (4 * corridor <= min(width, height) <= 500.0 and corridor >= 1.0):
        raise ValueError(
            f"need 1 m <= corridor and 4 corridor <= width, height <= 500 m, got "
            f"{width}, {height}, {corridor}"
        )
    rng = np.random.default_rng(seed)
    segs = [box(0, 0, width, height), box(corridor, corridor, width - corridor, height - corridor)]
    c = corridor / 2
    centre = np.array([[c, c], [width - c, c], [width - c, height - c], [c, height - c]])
    # Along each side, pillars against the walls at irregular spacing (0.3-0.6 m square).
    for k in pillar_sides:
        if k not in range(4):
            raise ValueError(f"pillar sides must be in 0..3, got {pillar_sides}")
        a, b = centre[k], centre[(k + 1) % 4]
        length = float(np.hypot(*(b - a)))
        u = (b - a) / length
        nrm = np.array([-u[1], u[0]])
        t = 1.5
        while t < length - 1.5:
            t += float(rng.uniform(1.5, 5.0))
            if t >= length - 1.5:
                break
            side = 1.0 if rng.random() < 0.5 else -1.0
            r = float(rng.uniform(0.15, 0.3))
            p = a + u * t + nrm * side * (c - r - 0.05)
            segs.append(box(p[0] - r, p[1] - r, p[0] + r, p[1] + r))
    return np.concatenate(segs), centre


def corridor_world(
    length: float = 100.0,
    width: float = 2.4,
    angle: float = 0.0,
    niches: int = 0,
    seed: int = 0,
) -> tuple[F64, F64]:
    """A straight corridor ``length`` × ``width`` m turned by ``angle`` about the origin, with
    ``niches`` seeded door recesses (0.9 m wide, 0.3 m deep) along its walls — a hospital
    corridor to a scan matcher: without niches nothing along the walls says how far along
    the robot is.  Returns the segments and the unit vector of the corridor's axis."""
    if not (4.0 <= length <= 1000.0 and 0.8 <= width <= 20.0 and 0 <= niches <= length / 2):
        raise ValueError(
            f"need length in [4, 1000] m, width in [0.8, 20] m, 0 <= niches <= length / 2; got "
            f"{length}, {width}, {niches}"
        )
    rng = np.random.default_rng(seed)
    segs: list[list[float]] = []
    for y, depth in ((0.0, -0.3), (width, 0.3)):
        doors = np.sort(rng.uniform(2.0, length - 2.0, size=niches // 2 + (y == 0) * (niches % 2)))
        x = 0.0
        for d in doors:
            if d - 0.45 <= x:
                continue
            segs.append([x, y, d - 0.45, y])
            segs += [[d - 0.45, y, d - 0.45, y + depth], [d - 0.45, y + depth, d + 0.45, y + depth]]
            segs.append([d + 0.45, y + depth, d + 0.45, y])
            x = d + 0.45
        segs.append([x, y, length, y])
    segs += [[0.0, 0.0, 0.0, width], [length, 0.0, length, width]]
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    arr = np.asarray(segs, dtype=np.float64)
    out = np.hstack((arr[:, :2] @ rot.T, arr[:, 2:] @ rot.T))
    return out, np.array([c, s])


def office(width: float = 12.0, height: float = 8.0) -> F64:
    """A room with an inner block, a partition wall and a few pillars: no symmetry to fool a
    matcher, corners everywhere."""
    if not (4.0 <= width <= 200.0 and 4.0 <= height <= 200.0):
        raise ValueError(f"width and height must be in [4, 200] m, got {width}, {height}")
    segs = [box(0, 0, width, height)]
    segs.append(box(0.45 * width, 0.35 * height, 0.6 * width, 0.55 * height))
    segs.append(np.array([[0.25 * width, height, 0.25 * width, 0.6 * height]]))
    segs.append(np.array([[0.8 * width, 0.0, 0.8 * width, 0.3 * height]]))
    for px, py in [(0.15, 0.2), (0.75, 0.75), (0.9, 0.55), (0.35, 0.8)]:
        c = np.array([px * width, py * height])
        segs.append(box(c[0] - 0.15, c[1] - 0.15, c[0] + 0.15, c[1] + 0.25))
    return np.concatenate(segs)


def cast(
    segments: F64,
    pose: npt.ArrayLike,
    n_beams: int = 180,
    fov: float = np.pi,
    max_range: float = 5.6,
    noise: float = 0.0,
    rng: np.random.Generator | None = None,
    t: float = 0.0,
) -> Scan:
    """A scan from ``pose``: beams CCW from −fov/2, nan where nothing is hit within range."""
    if not 1 <= n_beams <= 10_000:
        raise ValueError(f"n_beams must be in [1, 10000], got {n_beams}")
    if not 0 < fov <= 2 * np.pi:
        raise ValueError(f"fov must be in (0, 2pi] rad, got {fov}")
    p = np.asarray(pose, dtype=np.float64)
    step = fov / n_beams if fov >= 2 * np.pi - 1e-9 else fov / (n_beams - 1 if n_beams > 1 else 1)
    angles = np.asarray(-fov / 2 + step * np.arange(n_beams), dtype=np.float64)
    a = p[2] + angles
    d = np.column_stack((np.cos(a), np.sin(a)))
    s0 = segments[:, :2]
    e = segments[:, 2:] - s0
    # Solve o + r d = s0 + u e for every (beam, segment) pair.
    w = s0[None, :, :] - p[None, None, :2]
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / den
        u = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / den
    hit = (np.abs(den) > 1e-12) & (r > 1e-9) & (u >= 0) & (u <= 1)
    r = np.where(hit, r, np.inf).min(axis=1)
    if noise > 0:
        gen = rng if rng is not None else np.random.default_rng(0)
        r = r + gen.normal(0.0, noise, r.shape)
    r[~np.isfinite(r) | (r > max_range)] = np.nan
    return Scan(t=t, angles=angles, ranges=r, max_range=max_range, min_range=0.02)


def noisy_odometry(
    truth: F64,
    trans_noise: float,
    rot_noise: float,
    rng: np.random.Generator,
    rot_bias: float = 0.0,
) -> F64:
    """Odometry poses from true poses: each increment perturbed with std ∝ its length and
    turn, and a systematic heading drift of ``rot_bias`` rad per metre (uneven wheels)."""
    out = np.empty_like(truth)
    out[0] = truth[0]
    for k in range(1, truth.shape[0]):
        inc = between(truth[k - 1], truth[k])
        d = float(np.hypot(inc[0], inc[1]))
        noisy = inc + np.array(
            [
                rng.normal(0.0, trans_noise * d + 1e-4),
                rng.normal(0.0, trans_noise * d + 1e-4),
                rng.normal(0.0, rot_noise * (d + abs(inc[2])) + 1e-5) + rot_bias * d,
            ]
        )
        out[k] = compose(out[k - 1], noisy)
    return out
