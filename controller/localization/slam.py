"""Incremental graph SLAM — submap scan matching, loop closure, pose graph.

Cartographer's split (Hess et al. 2016), kept small: *local* tracking matches each new node
scan against the live submap, with the odometry increment as prior and fallback; *global*
optimisation searches older, frozen submaps near the current estimate for loop closures
(branch-and-bound correlative search, then Gauss–Newton) and, once the estimate may have
drifted beyond that search's window, whole old submaps for the place the robot is at
(:mod:`controller.localization.place`); verified closures go as robust edges into a pose
graph of node poses, which is re-optimised (graduated, when a closure moves it by metres).  Only scans after the robot moved far enough become
nodes; every scan still gets a pose, carried from its node by odometry.

Objects are thread-confined and synchronous: create, feed and read a :class:`Slam` from one
thread (the fleet controller may run it with ``asyncio.to_thread``).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from controller.lidar.scan import Scan
from controller.localization.closures import Closure, ClosureVerifier, VerifierConfig
from controller.localization.field import LikelihoodField
from controller.localization.matcher import SearchWindow, match, surface_directions
from controller.localization.occupancy import OccupancyGrid
from controller.localization.place import (
    PlaceConfig,
    PlaceMatch,
    coarse_field,
    place_hypotheses,
    unique_best,
)
from controller.localization.posegraph import PoseGraph
from controller.localization.se2 import between, compose, inverse, transform_points, wrap
from controller.localization.submap import Submap

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class OdometryNoise:
    """Odometry error model: std of an increment of d metres and |dθ| radians."""

    trans_base: float = 0.02  # m
    trans_per_m: float = 0.10  # m/m
    rot_base: float = np.radians(1.0)  # rad
    rot_per_rad: float = 0.10  # rad/rad
    rot_per_m: float = np.radians(5.0)  # rad/m

    def sigmas(self, d: float, dth: float) -> tuple[float, float]:
        return (
            self.trans_base + self.trans_per_m * d,
            self.rot_base + self.rot_per_rad * abs(dth) + self.rot_per_m * d,
        )


@dataclass(frozen=True)
class SlamConfig:
    """Tuning of :class:`Slam`; the defaults are the benchmark settings."""

    resolution: float = 0.05  # m, field and map cell
    sigma: float = 0.05  # m, std of a return's blob in the field
    node_distance: float = 0.15  # m moved before a scan becomes a node
    node_angle: float = np.radians(7.0)  # rad turned before a scan becomes a node
    submap_nodes: int = 40  # nodes per submap (consecutive submaps overlap by half)
    local_window: SearchWindow = field(
        default_factory=lambda: SearchWindow(linear=0.15, angular=np.radians(5.0))
    )
    local_min_score: float = 0.25
    # A direction along which fewer than this share of the scan's surface normals point (the
    # axis of a corridor: :func:`~controller.localization.matcher.surface_directions`) is one
    # the scan cannot fix: the match's correction along it is kept only in proportion
    # (λ₀ / ``degenerate_share``), the rest of the motion along it is odometry's, and the
    # sequential edge carries odometry's uncertainty along it.  Otherwise the matcher drags
    # the robot back towards the previous node
    # (`tests/controller/localization/test_slam_corridor.py`).
    degenerate_share: float = 0.1
    # Score penalty per m² / rad² away from odometry: 0.05 of score costs 10 cm or 5°.
    local_prior: tuple[float, float] = (5.0, 6.5)
    reject_sigmas: float = 4.0  # a local match further than this from odometry is rejected
    # Below this fraction of the running typical match score, odometry is suspect and a wide
    # search without its prior is tried; its result must beat the odometry pose by the margin.
    recovery_ratio: float = 0.75
    recovery_margin: float = 0.1
    recovery_window: SearchWindow = field(
        default_factory=lambda: SearchWindow(linear=0.5, angular=np.radians(15.0))
    )
    closure_window: SearchWindow = field(
        default_factory=lambda: SearchWindow(linear=1.0, angular=np.radians(15.0))
    )
    closure_every: int = 4  # try loop closure on every n-th node
    closure_radius: float = 5.0  # m between the node and a submap's centre
    # The nearest frozen submaps are mostly the robot's own recent past, which carries the
    # same drift as the node: closing against them confirms the drift instead of removing it.
    # Four candidates at least four submaps back reach the older, straighter ones.  Measured
    # on 26 factory surveys (`cleanfleet experiment --survey-only --explore`): with 2 and 2,
    # 7 maps came out turned by 0.9-2.0°; with 4 and 4, none by more than 0.61° (with the
    # refinement prior of :func:`~controller.localization.matcher.prior_information`; without
    # it one map of 10 still bent, 17 % of its walls > 10 cm off).  The price: about twice the
    # closure searches, so SLAM takes 1.2 x the CPU on the Intel log and the mapping robot of
    # `bench slam --sim` 1.36 x; a whole survey costs about the same.
    closure_max_candidates: int = 4
    # Candidates are found by place: a frozen submap qualifies when the node lies within
    # ``closure_radius`` of the path its scans were taken along, widened by how far the
    # estimate may have drifted since the last verified closure (``closure_drift_per_m`` of
    # the path driven since, the matched trajectory's drift — a fifth of the odometry model's
    # 10 %/m — up to ``closure_radius_max``).  The nearest are tried first.
    closure_drift_per_m: float = 0.02
    closure_radius_max: float = 15.0
    # Every closure is verified (:mod:`controller.localization.closures`) before it enters
    # the graph: a second closure found within ``verify_window`` nodes must agree.
    verify_closures: bool = True
    # Place recognition (:mod:`controller.localization.place`): once the path driven since the
    # last verified closure has drifted the estimate (``closure_drift_per_m`` of it) past half
    # the closure window, the window no longer reaches where the robot really is.  Every
    # ``place_every``-th node is then matched against whole old submaps, over any translation
    # along their path and any rotation the chain's heading uncertainty allows (see
    # ``Slam._search_places``).  Candidates: submaps within ``closure_radius`` + ``place_drift_per_m`` of the path
    # (up to ``place_radius_max``), nearest first, ``place_max_candidates`` per attempt, the
    # next ones at the next attempt.  A drift bound wider than the recency search's: an
    # unmatched return is what this search is for, so it must not assume the estimate is good.
    place_every: int = 16
    place_max_candidates: int = 2
    place_drift_per_m: float = 0.05
    place_radius_max: float = 60.0
    # A unique place match enters the graph only when the nodes this far back along the path
    # (m) match where its correction puts them (``Slam._check_place``).
    place_check_m: tuple[float, ...] = (1.5, 3.5, 6.0)
    place: PlaceConfig = field(default_factory=PlaceConfig)
    verify_window: int = 40
    closure_min_score: float = 0.55
    closure_min_gap: int = 4  # submaps this close in index are never closure candidates
    optimize_every: int = 25  # nodes between optimisations (when closures arrived)
    seq_sigma: tuple[float, float] = (0.02, np.radians(0.5))  # m, rad of a matched increment
    closure_sigma: tuple[float, float] = (0.05, np.radians(1.0))
    max_points: int = 400  # voxel-filtered points per scan
    range_margin: float = 0.5  # m below the sensor's range: such returns are not matched
    odometry: OdometryNoise = field(default_factory=OdometryNoise)
    cache_submaps: int = 12  # decoded frozen submaps (with pyramids) kept in memory
    # The laser's pose in the robot base's frame (x, y, θ): scans are in the laser's frame,
    # odometry in and poses out are the base's.  A laser ahead of the base sweeps a circle
    # when the robot turns on the spot; ignoring that smears every turn into the map.
    sensor_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        checks: list[tuple[str, float, float, float]] = [
            ("resolution", self.resolution, 0.005, 1.0),
            ("sigma", self.sigma, 0.005, 1.0),
            ("node_distance", self.node_distance, 0.0, 10.0),
            ("node_angle", self.node_angle, 0.0, np.pi),
            ("submap_nodes", self.submap_nodes, 2, 100_000),
            ("local_min_score", self.local_min_score, 0.0, 1.0),
            ("degenerate_share", self.degenerate_share, 0.0, 0.5),
            ("reject_sigmas", self.reject_sigmas, 0.0, 1e6),
            ("recovery_ratio", self.recovery_ratio, 0.0, 1.0),
            ("recovery_margin", self.recovery_margin, 0.0, 1.0),
            ("closure_every", self.closure_every, 1, 100_000),
            ("closure_radius", self.closure_radius, 0.0, 1e6),
            ("closure_max_candidates", self.closure_max_candidates, 0, 1000),
            ("closure_drift_per_m", self.closure_drift_per_m, 0.0, 1.0),
            ("closure_radius_max", self.closure_radius_max, 0.0, 1e6),
            ("verify_window", self.verify_window, 1, 100_000),
            ("place_every", self.place_every, 0, 100_000),
            ("place_max_candidates", self.place_max_candidates, 0, 1000),
            ("place_drift_per_m", self.place_drift_per_m, 0.0, 1.0),
            ("place_radius_max", self.place_radius_max, 0.0, 1e6),
            ("closure_min_score", self.closure_min_score, 0.0, 1.0),
            ("optimize_every", self.optimize_every, 1, 100_000),
            ("max_points", self.max_points, 3, 100_000),
            ("range_margin", self.range_margin, 0.0, 100.0),
            ("cache_submaps", self.cache_submaps, 1, 10_000),
        ]
        for name, v, lo, hi in checks:
            if not lo <= v <= hi:
                raise ValueError(f"{name} must be in [{lo}, {hi}], got {v!r}")
        if len(self.sensor_offset) != 3 or not np.all(np.isfinite(self.sensor_offset)):
            raise ValueError(f"sensor_offset must be 3 finite numbers, got {self.sensor_offset!r}")


def _info(sig_t: float, sig_r: float) -> F64:
    return np.diag([1.0 / sig_t**2, 1.0 / sig_t**2, 1.0 / sig_r**2])


def voxel_filter(points: F64, size: float, max_points: int) -> F64:
    """One point per ``size`` cell (the first), then evenly thinned to ``max_points``."""
    if points.shape[0] == 0:
        return points
    key = np.floor(points / size).astype(np.int64)
    _, first = np.unique(key[:, 0] * 1_000_003 + key[:, 1], return_index=True)
    pts = points[np.sort(first)]
    if pts.shape[0] > max_points:
        pts = pts[np.linspace(0, pts.shape[0] - 1, max_points).astype(np.int64)]
    return np.asarray(pts, dtype=np.float64)


@dataclass
class SlamStats:
    nodes: int = 0
    scans: int = 0
    rejected: int = 0
    recovered: int = 0
    closures: int = 0
    closure_attempts: int = 0
    closure_candidates: int = 0  # matches good enough to be offered to the verifier
    closures_unverified: int = 0  # of them, expired without an agreeing partner
    place_attempts: int = 0  # whole-submap place searches
    place_candidates: int = 0  # of them, unique matches
    place_verified: int = 0  # of those, confirmed by the nodes before them
    large_corrections: int = 0  # verified closures that moved the map by > 10 kernel scales
    optimizations: int = 0


class Slam:
    """Offline or online 2-D SLAM: ``add(scan, odom)`` per scan, ``trajectory()`` at the end."""

    def __init__(self, config: SlamConfig | None = None) -> None:
        self.config = config or SlamConfig()
        self.graph = PoseGraph()
        self.stats = SlamStats()
        self._local: list[F64] = []  # per node: pose in the (never corrected) local frame
        self._node_odom: list[F64] = []
        self._node_points: list[F64] = []
        self._node_submap: list[int] = []
        self._submaps: list[Submap] = []
        self._live: list[int] = []
        self._frozen_cache: OrderedDict[int, LikelihoodField] = OrderedDict()
        self._frozen_store: dict[int, tuple[npt.NDArray[np.uint8], tuple[float, float]]] = {}
        self._coarse: dict[int, LikelihoodField] = {}  # frozen submaps, max-pooled
        self._submap_path: dict[int, F64] = {}  # frozen submaps: node positions in their frame
        self._place_cursor = 0
        self._scan_node: list[int] = []
        self._scan_rel: list[F64] = []
        self._closed_since_opt = 0
        self._nodes_since_opt = 0
        self._typical_score = 0.5  # running mean of accepted local match scores
        self._verifier = ClosureVerifier(
            VerifierConfig(
                window=self.config.verify_window,
                closure_sigma=self.config.closure_sigma,
            )
        )
        self._chain_var: list[F64] = []  # per node: summed variance of the sequential edges
        self._path_m: list[float] = []  # per node: path length driven up to it
        self._last_closure_m = 0.0
        self._last_closure_node = 0
        # The graph holds laser poses (the scans' frames); the base is laser ⊕ offset⁻¹.
        self._offset = np.asarray(self.config.sensor_offset, dtype=np.float64)
        self._to_base = inverse(self._offset)

    # ------------------------------------------------------------------ public API
    def add(self, scan: Scan, odom: npt.ArrayLike) -> F64:
        """Feed one scan with the base's odometry pose at its time; returns the base's global
        pose estimate."""
        od = compose(np.asarray(odom, dtype=np.float64).reshape(3), self._offset)
        self.stats.scans += 1
        if self._node_odom:
            last = len(self._node_odom) - 1
            inc = between(self._node_odom[last], od)
            moved = np.hypot(inc[0], inc[1]) >= self.config.node_distance
            turned = abs(inc[2]) >= self.config.node_angle
            if not (moved or turned):
                self._scan_node.append(last)
                self._scan_rel.append(inc)
                return compose(compose(self.graph.poses[last], inc), self._to_base)
        node = self._add_node(scan, od)
        self._scan_node.append(node)
        self._scan_rel.append(np.zeros(3))
        return compose(self.graph.poses[node], self._to_base)

    def finish(self) -> None:
        """Last loop-closure pass is over: optimise the whole graph to convergence."""
        if self.graph.num_edges:
            self.graph.optimize(iterations=30)
            self.stats.optimizations += 1

    def trajectory(self) -> F64:
        """Global pose of the robot base at every scan added so far, in order, (n, 3)."""
        if not self._scan_node:
            return np.zeros((0, 3))
        nodes = self.graph.poses[np.asarray(self._scan_node)]
        return compose(compose(nodes, np.asarray(self._scan_rel)), self._to_base)

    @property
    def node_poses(self) -> F64:
        """The base's global pose at every node, (n, 3)."""
        return compose(self.graph.poses, self._to_base)

    def occupancy(self, resolution: float | None = None) -> OccupancyGrid:
        """The map: every node scan ray-cast into a log-odds grid at the optimised poses."""
        res = resolution or self.config.resolution
        poses = self.graph.poses
        return OccupancyGrid.from_scans(poses, self._node_points, res)

    # ------------------------------------------------------------------ nodes
    def _add_node(self, scan: Scan, od: F64) -> int:
        cfg = self.config
        pts = voxel_filter(scan.points(), cfg.resolution, cfg.max_points)
        if not self._local:
            # The first scan defines both frames: the map starts where the robot stands.
            local = np.zeros(3)
            # The map's frame is the base's first pose; the laser starts at its mounting.
            node = self.graph.add_node(self._offset.copy())
            self._local.append(local)
            self._node_odom.append(od)
            self._node_points.append(pts)
            self._insert(node, local, pts)
            self._path_m.append(0.0)
            self._chain_var.append(np.zeros(2))
            self.stats.nodes = 1
            return node
        prev = len(self._local) - 1
        inc = between(self._node_odom[prev], od)
        pred = compose(self._local[prev], inc)
        # Returns near the range limit are left out of local matching: as the robot drives
        # down a corridor the far end of what it sees moves with it, and matching those
        # against the submap (built from scans further back) would drag the pose backwards.
        near = np.hypot(pts[:, 0], pts[:, 1]) <= scan.max_range - cfg.range_margin
        local, matched, weak = self._track(pred, inc, pts[near])
        rel = between(self._local[prev], local)
        glob = compose(self.graph.poses[prev], rel)
        node = self.graph.add_node(glob)
        d = float(np.hypot(inc[0], inc[1]))
        odo_t, odo_r = cfg.odometry.sigmas(d, float(inc[2]))
        if matched:
            info = _info(*cfg.seq_sigma)
            var_t = cfg.seq_sigma[0] ** 2
            if weak is not None:
                # Along the corridor the edge knows what odometry knows (in the new node's
                # frame, where the graph expresses the edge's error).
                share, axis = weak
                c, s = np.cos(local[2]), np.sin(local[2])
                v = np.array([c * axis[0] + s * axis[1], -s * axis[0] + c * axis[1]])
                along = share / cfg.seq_sigma[0] ** 2 + (1.0 - share) / odo_t**2
                info[:2, :2] -= (info[0, 0] - along) * np.outer(v, v)
                var_t = 1.0 / along
        else:
            info = _info(odo_t, odo_r)
            var_t = odo_t**2
        self.graph.add_edge(prev, node, rel, info)
        self._path_m.append(self._path_m[-1] + float(np.hypot(rel[0], rel[1])))
        self._chain_var.append(self._chain_var[-1] + np.array([var_t, 1.0 / info[2, 2]]))
        self._local.append(local)
        self._node_odom.append(od)
        self._node_points.append(pts)
        self._insert(node, local, pts)
        self.stats.nodes += 1
        self._nodes_since_opt += 1
        if node % cfg.closure_every == 0:
            self._search_closures(node)
        if cfg.place_every and node % cfg.place_every == 0:
            self._search_places(node)
        if self._closed_since_opt and self._nodes_since_opt >= cfg.optimize_every:
            self.graph.optimize(iterations=3)
            self.stats.optimizations += 1
            self._closed_since_opt = 0
            self._nodes_since_opt = 0
        return node

    def _track(self, pred: F64, inc: F64, pts: F64) -> tuple[F64, bool, tuple[float, F64] | None]:
        """Local pose of a new node: matched in the fullest live submap, or odometry.  The
        third value, for a match in a degenerate scene, is the share of the match's
        correction kept along the weak direction and that direction (local frame)."""
        cfg = self.config
        sm = self._submaps[self._live[0]]
        if len(sm.nodes) < 1 or pts.shape[0] < 10:
            return pred, False, None
        guess = between(sm.anchor, pred)
        d = float(np.hypot(inc[0], inc[1]))
        sig_t, sig_r = cfg.odometry.sigmas(d, float(inc[2]))
        m = match(
            sm.field,
            pts,
            guess,
            cfg.local_window,
            cfg.local_min_score,
            prior_weight=cfg.local_prior,
            refine_prior="search",
        )
        ok = m is not None
        if m is not None:
            dev = between(guess, m.pose)
            ok = bool(
                np.hypot(dev[0], dev[1]) <= cfg.reject_sigmas * sig_t
                and abs(dev[2]) <= cfg.reject_sigmas * sig_r
            )
        if ok and m is not None and m.score >= cfg.recovery_ratio * self._typical_score:
            self._typical_score += 0.05 * (m.score - self._typical_score)
            return self._along_odometry(sm.anchor, guess, m.pose, pts)
        # The scan fits poorly where odometry says the robot is: odometry itself may be at
        # fault (wheel slip, a bumped robot, or a log whose odometry lost the sign of reverse
        # driving).  Search a wide window without the odometry prior, and believe it only if
        # the laser is clearly and confidently better there.
        wide = match(sm.field, pts, guess, cfg.recovery_window, cfg.local_min_score)
        base = m.score if (ok and m is not None) else self._score_at(sm.field, pts, guess)
        if wide is not None and wide.score >= max(
            base + cfg.recovery_margin, cfg.recovery_ratio * self._typical_score
        ):
            self.stats.recovered += 1
            return self._along_odometry(sm.anchor, guess, wide.pose, pts)
        if ok and m is not None:
            return self._along_odometry(sm.anchor, guess, m.pose, pts)
        self.stats.rejected += 1
        return pred, False, None

    def _along_odometry(
        self, anchor: F64, guess: F64, pose: F64, pts: F64
    ) -> tuple[F64, bool, tuple[float, F64] | None]:
        """The matched ``pose`` (submap frame) with its correction of ``guess`` (odometry's)
        along the scan's weak direction cut to the share the scene supports (see
        ``SlamConfig.degenerate_share``); the local pose, and the share and the direction."""
        share_cut = self.config.degenerate_share
        lam, vec = surface_directions(pts)
        if share_cut <= 0 or lam[0] >= share_cut:
            return compose(anchor, pose), True, None
        share = float(lam[0]) / share_cut
        c, s = np.cos(pose[2]), np.sin(pose[2])
        axis = np.array([c * vec[0, 0] - s * vec[1, 0], s * vec[0, 0] + c * vec[1, 0]])
        out = pose.copy()
        out[:2] -= (1.0 - share) * float(np.dot(pose[:2] - guess[:2], axis)) * axis
        ca, sa = np.cos(anchor[2]), np.sin(anchor[2])
        local_axis = np.array([ca * axis[0] - sa * axis[1], sa * axis[0] + ca * axis[1]])
        return compose(anchor, out), True, (share, local_axis)

    @staticmethod
    def _score_at(f: LikelihoodField, pts: F64, pose: F64) -> float:
        return float(np.mean(f.bilinear(transform_points(pose, pts))[0]))

    def _insert(self, node: int, local: F64, pts: F64) -> None:
        cfg = self.config
        if not self._live or len(self._submaps[self._live[-1]].nodes) >= cfg.submap_nodes // 2:
            sm = Submap(local, node, cfg.resolution, cfg.sigma)
            self._submaps.append(sm)
            self._live.append(len(self._submaps) - 1)
        for k in self._live:
            sm = self._submaps[k]
            sm.insert(node, between(sm.anchor, local), pts)
        self._node_submap.append(self._live[0])
        if len(self._submaps[self._live[0]].nodes) >= cfg.submap_nodes:
            k = self._live.pop(0)
            self._freeze(k)

    # ------------------------------------------------------------------ loop closure
    def _freeze(self, k: int) -> None:
        sm = self._submaps[k]
        sm.freeze()
        q = np.round(sm.field.values * 255.0).astype(np.uint8)
        self._frozen_store[k] = (q, sm.field.origin)
        self._coarse[k] = coarse_field(sm.field, self.config.place.coarse_factor)
        self._submap_path[k] = np.array(
            [between(sm.anchor, self._local[n])[:2] for n in sm.nodes], dtype=np.float64
        ).reshape(-1, 2)
        # The live field's memory is released; the quantised copy decodes on demand.
        sm.field = LikelihoodField(np.zeros((3, 3), dtype=np.float32), (0.0, 0.0), sm.resolution)

    def _frozen_field(self, k: int) -> LikelihoodField:
        f = self._frozen_cache.get(k)
        if f is not None:
            self._frozen_cache.move_to_end(k)
            return f
        q, origin = self._frozen_store[k]
        f = LikelihoodField(q.astype(np.float32) / 255.0, origin, self.config.resolution)
        self._frozen_cache[k] = f
        if len(self._frozen_cache) > self.config.cache_submaps:
            self._frozen_cache.popitem(last=False)
        return f

    def _search_closures(self, node: int) -> None:
        cfg = self.config
        if not self._frozen_store or cfg.closure_max_candidates == 0:
            return
        poses = self.graph.poses
        me = poses[node]
        drift = cfg.closure_drift_per_m * (self._path_m[node] - self._last_closure_m)
        radius = min(cfg.closure_radius + drift, max(cfg.closure_radius_max, cfg.closure_radius))
        cands = self._candidates(me[:2], radius)
        pts = self._node_points[node]
        if pts.shape[0] < 20:
            return
        for _, k in cands[: cfg.closure_max_candidates]:
            sm = self._submaps[k]
            guess = between(poses[sm.anchor_node], me)
            self.stats.closure_attempts += 1
            m = match(self._frozen_field(k), pts, guess, cfg.closure_window, cfg.closure_min_score)
            if m is None or m.score < cfg.closure_min_score:
                continue
            self.offer_closure(Closure(sm.anchor_node, node, m.pose, m.score))

    def _candidates(self, xy: F64, radius: float) -> list[tuple[float, int]]:
        """Frozen submaps (old enough) whose nodes come within ``radius`` of ``xy``, as
        (distance, submap), nearest first."""
        cfg = self.config
        poses = self.graph.poses
        current = self._live[0] if self._live else len(self._submaps)
        d_nodes = np.hypot(poses[:, 0] - xy[0], poses[:, 1] - xy[1])
        cands: list[tuple[float, int]] = []
        for k in self._frozen_store:
            if current - k < cfg.closure_min_gap:
                continue
            nodes = self._submaps[k].nodes
            dist = float(d_nodes[nodes[0] : nodes[-1] + 1].min())
            if dist <= radius:
                cands.append((dist, k))
        cands.sort()
        return cands

    def _check_place(self, c: Closure) -> list[Closure] | None:
        """Geometric verification of a place match: the correction it implies must also hold
        for the nodes ``place_check_m`` metres of path before it.  Each is matched, in a small
        window, at the pose the correction predicts, in the old submap nearest that pose; each
        match must agree with ``c`` (the verifier's pairwise gate).  A place that aliased (the
        wrong one of two alike corners) puts the nodes before it into walls or another
        corridor.  Returns the agreeing closures, or ``None``."""
        cfg = self.config
        poses = self.graph.poses
        chain = np.asarray(self._chain_var)
        correction = compose(compose(poses[c.anchor], c.z), inverse(poses[c.node]))
        path = np.asarray(self._path_m)
        out = []
        for back in cfg.place_check_m:
            m = int(np.searchsorted(path, path[c.node] - back, side="right")) - 1
            if m < 0 or m >= c.node or self._node_points[m].shape[0] < 20:
                return None
            predicted = compose(correction, poses[m])
            near = self._candidates(predicted[:2], cfg.closure_radius)
            if not near:
                return None
            k = near[0][1]
            sm = self._submaps[k]
            guess = between(poses[sm.anchor_node], predicted)
            got = match(
                self._frozen_field(k),
                self._node_points[m],
                guess,
                cfg.place.refine_window,
                cfg.closure_min_score,
            )
            if got is None or got.score < cfg.closure_min_score:
                return None
            check = Closure(sm.anchor_node, m, got.pose, got.score)
            if not self._verifier.consistent(c, check, poses, chain):
                return None
            out.append(check)
        return out

    def _search_places(self, node: int) -> None:
        """Whole-submap place search, when the estimate may have drifted past the recency
        search's window (see ``SlamConfig.place_every``)."""
        cfg = self.config
        since = self._path_m[node] - self._last_closure_m
        if cfg.closure_drift_per_m * since <= 0.5 * cfg.closure_window.linear:
            return
        pts = self._node_points[node]
        if not self._frozen_store or cfg.place_max_candidates == 0 or pts.shape[0] < 20:
            return
        poses = self.graph.poses
        me = poses[node]
        radius = min(cfg.closure_radius + cfg.place_drift_per_m * since, cfg.place_radius_max)
        cands = self._candidates(me[:2], radius)
        if not cands:
            return
        take = min(cfg.place_max_candidates, len(cands))
        start = self._place_cursor % len(cands)
        self._place_cursor += take
        # The heading may have drifted by what the chain's own sequential edges allow since
        # the last closure (3σ of their summed variance), no more: a place that matches only
        # turned further (one corridor corner seen as another) is not searched for.
        var_r = float(self._chain_var[node][1] - self._chain_var[self._last_closure_node][1])
        angular = min(np.pi, cfg.closure_window.angular + 3.0 * np.sqrt(max(var_r, 0.0)))
        # Every distinct place in every candidate, in the world frame: the best must be
        # unique among all of them, not only within its own submap.
        found: list[tuple[F64, PlaceMatch]] = []
        anchors: list[int] = []
        for j in range(take):
            k = cands[(start + j) % len(cands)][1]
            sm = self._submaps[k]
            guess = between(poses[sm.anchor_node], me)
            self.stats.place_attempts += 1
            for h in place_hypotheses(
                self._frozen_field(k),
                self._coarse[k],
                pts,
                guess,
                self._submap_path[k],
                angular,
                cfg.closure_min_score,
                cfg.place,
            ):
                found.append((compose(poses[sm.anchor_node], h.pose), h))
                anchors.append(sm.anchor_node)
        best = unique_best(found, cfg.closure_min_score, cfg.place)
        if best is None:
            return
        self.stats.place_candidates += 1
        h = found[best][1]
        c = Closure(anchors[best], node, h.pose, h.score)
        checks = self._check_place(c)
        if checks is not None:
            self.stats.place_verified += 1
            self._admit([*checks, c])

    def offer_closure(self, closure: Closure) -> int:
        """A loop-closure candidate (a match of ``closure.node`` in the frame of node
        ``closure.anchor``): verified first when ``verify_closures``, then added to the graph
        as a robust edge.  Returns how many closures entered the graph."""
        cfg = self.config
        self.stats.closure_candidates += 1
        if cfg.verify_closures:
            verified = self._verifier.offer(closure, self.graph.poses, np.asarray(self._chain_var))
            self.stats.closures_unverified = self._verifier.rejected
        else:
            verified = [closure]
        return self._admit(verified)

    def _admit(self, verified: list[Closure]) -> int:
        """Verified closures into the graph as robust edges."""
        cfg = self.config
        poses = self.graph.poses
        big = 0.0  # largest correction among them, in closure stds
        for c in verified:
            d = between(poses[c.node], compose(poses[c.anchor], c.z))
            big = max(
                big,
                float(np.hypot(d[0], d[1])) / cfg.closure_sigma[0],
                abs(float(d[2])) / cfg.closure_sigma[1],
            )
            self.graph.add_edge(c.anchor, c.node, c.z, _info(*cfg.closure_sigma), robust=True)
            self.stats.closures += 1
            self._closed_since_opt += 1
        if verified:
            self._last_closure_node = max(c.node for c in verified)
            self._last_closure_m = self._path_m[self._last_closure_node]
        # A verified closure far outside the kernel's scale (the estimate had drifted metres):
        # optimise now and graduated, so the map moves before the next search looks from it.
        if big > 10.0 * self.graph.robust_scale:
            self.graph.optimize_graduated(2.0 * big)
            self.stats.optimizations += 1
            self.stats.large_corrections += 1
            self._closed_since_opt = 0
            self._nodes_since_opt = 0
        return len(verified)


def odometry_trajectory(odom: F64) -> F64:
    """The do-nothing baseline: odometry poses as they are, angles wrapped."""
    out = np.asarray(odom, dtype=np.float64).copy()
    out[:, 2] = wrap(out[:, 2])
    return out
