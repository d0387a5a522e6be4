"""Localization in a known map — tracking and global relocalization.

The map becomes a likelihood field (Gaussian of the distance to the nearest occupied cell, as
AMCL's likelihood-field model).  ``update`` predicts with the odometry increment, matches the
scan in a small window (correlative, then Gauss–Newton with the prediction as prior) and
rejects matches that disagree with odometry beyond its noise model.  ``relocalize`` searches
every free cell × every heading (branch-and-bound on a coarse field), then refines.

Confidence is the mean field value of the scan's returns at the pose, in [0, 1]: about the
fraction of returns that land within ~σ of a mapped wall.  Above ~0.5 the pose is sound;
below ``lost_threshold`` for ``lost_after`` updates in a row the localizer reports ``lost``
and the caller should call ``relocalize``.  Thread-confined and synchronous.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from controller.lidar.scan import Scan
from controller.localization.field import LikelihoodField, field_from_occupied
from controller.localization.matcher import Match, SearchWindow, correlative_top, match, refine
from controller.localization.occupancy import OccupancyGrid, load_map
from controller.localization.se2 import between, compose, wrap
from controller.localization.slam import OdometryNoise, voxel_filter

F64 = npt.NDArray[np.float64]
I8 = npt.NDArray[np.int8]


@dataclass(frozen=True)
class LocalizerConfig:
    sigma: float = 0.05  # m, likelihood field std
    window: SearchWindow = field(
        default_factory=lambda: SearchWindow(linear=0.25, angular=np.radians(8.0))
    )
    min_score: float = 0.2
    prior: tuple[float, float] = (5.0, 6.5)  # score penalty per m², rad² off odometry
    reject_sigmas: float = 4.0
    lost_threshold: float = 0.3
    lost_after: int = 5
    max_points: int = 300
    coarse_factor: int = 4  # relocalization searches a field this many times coarser first
    hypotheses: int = 8  # coarse relocalization candidates refined on the fine field
    hypothesis_slack: float = 0.05  # coarse score below the best a candidate may be
    odometry: OdometryNoise = field(default_factory=OdometryNoise)
    # Fast path: Gauss-Newton straight from the odometry prediction, kept without the
    # correlative search when it scores at least ``fast_ratio`` of the recent typical score
    # (and ``fast_min_score``) and moves less than ``fast_max_shift`` metres / ``fast_max_turn``
    # radians off the prediction.  Between matches 10 cm apart odometry drifts millimetres, so
    # the search almost never finds anything better; it costs ~4x the refinement.
    # ``fast_ratio = 0`` turns the fast path off (every update searches).
    fast_ratio: float = 0.92
    fast_min_score: float = 0.5
    fast_max_shift: float = 0.05
    fast_max_turn: float = float(np.radians(2.0))
    # The fine field is the distance to the *surface* of what is mapped: occupied cells that
    # touch floor that is not occupied.  A field of every occupied cell is as high inside a wall as on
    # its face, so a robot that sees one wall across its heading (the rest behind it, out of
    # its 240 degrees) could slide the wall's returns into the wall by its thickness: measured
    # 6.4 cm off with a noiseless scan in front of a 10 cm wall, against 2.3 cm on surfaces.
    surface_field: bool = True

    def __post_init__(self) -> None:
        if not 0 < self.sigma <= 1:
            raise ValueError(f"sigma must be in (0, 1] m, got {self.sigma!r}")
        if not 0 <= self.min_score <= 1:
            raise ValueError(f"min_score must be in [0, 1], got {self.min_score!r}")
        if not 0 <= self.lost_threshold <= 1:
            raise ValueError(f"lost_threshold must be in [0, 1], got {self.lost_threshold!r}")
        if not 1 <= self.lost_after <= 10_000:
            raise ValueError(f"lost_after must be in [1, 10000], got {self.lost_after!r}")
        if not 1 <= self.coarse_factor <= 64:
            raise ValueError(f"coarse_factor must be in [1, 64], got {self.coarse_factor!r}")
        if not 0 <= self.fast_ratio <= 1:
            raise ValueError(f"fast_ratio must be in [0, 1], got {self.fast_ratio!r}")
        if not 0 <= self.fast_min_score <= 1:
            raise ValueError(f"fast_min_score must be in [0, 1], got {self.fast_min_score!r}")


class Localizer:
    """Track a robot in a known occupancy map from ``start_pose`` (x, y, theta in the map).

    ``occupancy_map`` is an :class:`OccupancyGrid` or a ROS int8 grid (-1 / 0…100, row 0 at
    the bottom, as ``load_ros_map`` returns it) with its ``resolution`` and ``origin``.
    """

    def __init__(
        self,
        occupancy_map: OccupancyGrid | I8,
        start_pose: npt.ArrayLike,
        *,
        resolution: float | None = None,
        origin: tuple[float, float] | tuple[float, float, float] | None = None,
        config: LocalizerConfig | None = None,
    ) -> None:
        self.config = cfg = config or LocalizerConfig()
        if isinstance(occupancy_map, OccupancyGrid):
            grid = occupancy_map.to_ros()
            res = occupancy_map.resolution
            org = occupancy_map.origin
        else:
            if resolution is None or origin is None:
                raise ValueError("resolution and origin are required with an int8 grid")
            grid = np.asarray(occupancy_map)
            res = float(resolution)
            org = (float(origin[0]), float(origin[1]))
        if grid.ndim != 2:
            raise ValueError(f"occupancy_map must be 2-D, got shape {grid.shape}")
        self.resolution = res
        self.origin = org
        occupied = grid >= 65
        self.free = (grid >= 0) & (grid <= 25)
        open_ = grid < 65  # not occupied: free, undecided or unknown (a map's edge is none)
        seen = surface_cells(occupied, open_) if cfg.surface_field else occupied
        self.field: LikelihoodField = field_from_occupied(seen, org, res, cfg.sigma)
        f = cfg.coarse_factor
        h, w = grid.shape
        hc, wc = -(-h // f), -(-w // f)
        pad_occ = np.zeros((hc * f, wc * f), dtype=bool)
        pad_occ[:h, :w] = occupied
        pad_free = np.zeros((hc * f, wc * f), dtype=bool)
        pad_free[:h, :w] = self.free
        self._coarse_free: npt.NDArray[np.bool_] = np.asarray(
            pad_free.reshape(hc, f, wc, f).any(axis=(1, 3)), dtype=bool
        )
        self._coarse = field_from_occupied(
            np.asarray(pad_occ.reshape(hc, f, wc, f).any(axis=(1, 3)), dtype=bool),
            org,
            res * f,
            max(cfg.sigma, 0.5 * res * f),
        )
        self.pose = np.asarray(start_pose, dtype=np.float64).reshape(3).copy()
        self.covariance = np.diag([0.01, 0.01, np.radians(2.0) ** 2])
        self.confidence = 1.0
        self._odom: F64 | None = None
        self._low = 0
        self._typical = 0.0  # running mean of searched match scores (0: none yet)
        self.fast_updates = 0  # updates the fast path settled (for benchmarks and reports)
        self.searched_updates = 0

    @classmethod
    def from_map_file(
        cls, path_yaml: str | Path, start_pose: npt.ArrayLike, config: LocalizerConfig | None = None
    ) -> Localizer:
        """A localizer on a map_server YAML + image (e.g. one ``cleanfleet slam --map`` wrote)."""
        occ, res, origin = load_map(path_yaml)
        return cls(occ, start_pose, resolution=res, origin=origin, config=config)

    @property
    def lost(self) -> bool:
        """Confidence stayed below ``lost_threshold`` for ``lost_after`` updates in a row."""
        return self._low >= self.config.lost_after

    def _points(self, scan: Scan) -> F64:
        return voxel_filter(scan.points(), self.resolution, self.config.max_points)

    def score(self, scan: Scan, pose: npt.ArrayLike) -> float:
        """Confidence of ``scan`` at ``pose``: mean field value of its returns (0…1)."""
        pts = self._points(scan)
        if pts.shape[0] == 0:
            return 0.0
        p = np.asarray(pose, dtype=np.float64)
        c, s = np.cos(p[2]), np.sin(p[2])
        wp = np.column_stack(
            (p[0] + c * pts[:, 0] - s * pts[:, 1], p[1] + s * pts[:, 0] + c * pts[:, 1])
        )
        return float(np.mean(self.field.bilinear(wp)[0]))

    def update(self, scan: Scan, odom_pose: npt.ArrayLike) -> tuple[F64, float]:
        """Track one step: returns (pose, confidence)."""
        cfg = self.config
        od = np.asarray(odom_pose, dtype=np.float64).reshape(3)
        inc = np.zeros(3) if self._odom is None else between(self._odom, od)
        self._odom = od
        pred = compose(self.pose, inc)
        d = float(np.hypot(inc[0], inc[1]))
        sig_t, sig_r = cfg.odometry.sigmas(d, float(inc[2]))
        pts = self._points(scan)
        pose, conf = pred, 0.0
        if pts.shape[0] >= 5:
            m = self._fast(pts, pred)
            if m is None:
                m = match(self.field, pts, pred, cfg.window, cfg.min_score, prior_weight=cfg.prior)
                self.searched_updates += 1
                if m is not None:
                    t = self._typical
                    self._typical = m.score if t == 0.0 else t + 0.1 * (m.score - t)
            else:
                self.fast_updates += 1
            if m is not None:
                dev = between(pred, m.pose)
                ok = (
                    np.hypot(dev[0], dev[1]) <= cfg.reject_sigmas * sig_t + cfg.window.linear
                    and abs(dev[2]) <= cfg.reject_sigmas * sig_r + cfg.window.angular
                )
                if ok:
                    pose, conf = m.pose, m.score
                    self.covariance = m.covariance
            if conf == 0.0:
                conf = self.score(scan, pred)
                self.covariance = self.covariance + np.diag([sig_t**2, sig_t**2, sig_r**2])
        self.pose = pose
        self.confidence = conf
        self._low = self._low + 1 if conf < cfg.lost_threshold else 0
        return pose.copy(), conf

    def _fast(self, pts: F64, pred: F64) -> Match | None:
        """The refinement alone from the prediction, if it is as good as a search would be."""
        cfg = self.config
        if cfg.fast_ratio <= 0.0 or self._typical <= 0.0:
            return None
        n = pts.shape[0]
        info = np.diag([cfg.prior[0], cfg.prior[0], cfg.prior[1]]) * n
        m = refine(self.field, pts, pred, prior=pred, prior_info=info)
        dev = between(pred, m.pose)
        if (
            m.score >= max(cfg.fast_min_score, cfg.fast_ratio * self._typical)
            and math.hypot(dev[0], dev[1]) <= cfg.fast_max_shift
            and abs(dev[2]) <= cfg.fast_max_turn
        ):
            return m
        return None

    def relocalize(
        self, scan: Scan, near: tuple[float, float, float] | None = None
    ) -> tuple[F64, float]:
        """Global search over every free cell and heading -- or, with ``near`` = (x, y,
        radius), over the free cells within ``radius`` of (x, y) -- returns (pose,
        confidence) and adopts the pose."""
        found = self.relocalize_candidates(scan, near)
        if not found:
            return self.pose.copy(), 0.0
        self._adopt(found[0])
        return self.pose.copy(), self.confidence

    def settle(self, scan: Scan) -> tuple[F64, float]:
        """Refine the current pose on ``scan`` with no odometry prior, and adopt the result if
        it fits at least as well (and stays within two cells): a robot standing still, whose
        odometry says nothing, is where its scan fits best.  Returns (pose, confidence)."""
        pts = self._points(scan)
        if pts.shape[0] < 5:
            return self.pose.copy(), self.confidence
        m = refine(self.field, pts, self.pose)
        moved = float(np.hypot(*(m.pose[:2] - self.pose[:2])))
        if m.score >= self.confidence and moved <= 2.0 * self.resolution:
            self._adopt(m)
        return self.pose.copy(), self.confidence

    def _adopt(self, m: Match) -> None:
        """Take a search's or a refinement's answer as the pose (heading wrapped)."""
        self.pose = m.pose.copy()
        self.pose[2] = float(wrap(self.pose[2]))
        self.covariance = m.covariance
        self.confidence = m.score
        self._low = 0 if m.score >= self.config.lost_threshold else self._low

    def relocalize_candidates(
        self, scan: Scan, near: tuple[float, float, float] | None = None
    ) -> list[Match]:
        """The search of :meth:`relocalize`, every distinct answer it refined, best first (at
        most ``hypotheses``; none when the scan is too sparse).  Adopts nothing: a caller that
        knows where the robot should be picks among places that fit alike."""
        cfg = self.config
        pts = self._points(scan)
        if pts.shape[0] < 5:
            return []
        coarse = self._coarse
        # One point per coarse cell is all the coarse field can tell apart.
        cpts = voxel_filter(pts, coarse.resolution, cfg.max_points)
        hc, wc = self._coarse_free.shape
        cres = coarse.resolution
        # Search window centred on the map, covering every coarse cell.
        half = max(hc, wc) // 2 + 1
        centre = np.array(
            [
                self.origin[0] + (wc / 2.0) * cres - 0.5 * cres,
                self.origin[1] + (hc / 2.0) * cres - 0.5 * cres,
            ]
        )
        # ceil(linear / res) must equal ``half`` so the allowed mask lines up with the window.
        window = SearchWindow(linear=(half - 0.5) * cres, angular=np.pi)
        wl = int(np.ceil(window.linear / cres))
        size = 2 * wl + 1
        allowed = np.zeros((size, size), dtype=bool)
        # Offset (tx, ty) puts the robot at centre + (t - wl)·cres; map that onto coarse cells.
        off = np.arange(size) - wl
        cx = np.floor((centre[0] + off * cres - self.origin[0]) / cres).astype(np.int64)
        cy = np.floor((centre[1] + off * cres - self.origin[1]) / cres).astype(np.int64)
        okx = (cx >= 0) & (cx < wc)
        oky = (cy >= 0) & (cy < hc)
        sub = self._coarse_free[np.clip(cy, 0, hc - 1)][:, np.clip(cx, 0, wc - 1)]
        allowed[:] = sub & oky[:, None] & okx[None, :]
        if near is not None:
            nx, ny, radius = near
            xs = centre[0] + off * cres
            ys = centre[1] + off * cres
            allowed &= np.hypot(xs[None, :] - nx, ys[:, None] - ny) <= radius + cres
        if not allowed.any():
            return []
        guess = np.array([centre[0], centre[1], 0.0])
        step = float(np.radians(2.0))
        # Several coarse hypotheses, each refined on the fine field: a corridor looks alike
        # at 20 cm; the fine field tells which one it is.
        found = correlative_top(
            coarse,
            cpts,
            guess,
            window,
            cfg.hypotheses,
            cfg.hypothesis_slack,
            ang_step=step,
            allowed=allowed,
            max_depth=6,
        )
        if not found:
            return []
        fine_win = SearchWindow(linear=1.5 * cres, angular=1.5 * step)
        out: list[Match] = []
        for pose0, _ in found:
            m = match(self.field, pts, pose0, fine_win, 0.0)
            if m is None:
                m = refine(self.field, pts, pose0)
            m.pose[2] = float(wrap(m.pose[2]))
            # Two coarse hypotheses a cell apart refine to one place: keep it once, its best.
            twin = next((i for i, o in enumerate(out) if same_place(m.pose, o.pose)), None)
            if twin is None:
                out.append(m)
            elif m.score > out[twin].score:
                out[twin] = m
        out.sort(key=lambda m: -m.score)
        return out


def surface_cells(
    occupied: npt.NDArray[np.bool_], open_: npt.NDArray[np.bool_]
) -> npt.NDArray[np.bool_]:
    """The occupied cells that touch an ``open`` cell (8-neighbours; beyond the map's edge is
    not open): what a laser can hit.  A SLAM map's occupied cells are all hits, so all stay;
    a drawn map loses the inside of its walls.  A map with no open cell keeps them all."""
    if not open_.any():
        return occupied
    touches = ndimage.binary_dilation(open_, structure=np.ones((3, 3), dtype=bool))
    return np.asarray(occupied & touches, dtype=bool)


def same_place(a: F64, b: F64) -> bool:
    """Two poses within 5 cm and 3 degrees of each other."""
    turn = abs(float(wrap(a[2] - b[2])))
    return float(np.hypot(a[0] - b[0], a[1] - b[1])) < 0.05 and turn < np.radians(3.0)
