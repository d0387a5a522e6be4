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

import zlib
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from controller.lidar.scan import Scan
from controller.localization.closures import Closure, ClosureVerifier, VerifierConfig
from controller.localization.drift import DriftGraph
from controller.localization.field import LikelihoodField
from controller.localization.matcher import match, surface_directions
from controller.localization.occupancy import OccupancyGrid
from controller.localization.place import (
    PlaceCandidate,
    PlaceMatch,
    coarse_field,
    distinct_places,
    search_submaps,
    thin_points,
    unique_best,
)
from controller.localization.posegraph import PoseGraph
from controller.localization.se2 import between, compose, inverse, transform_points, wrap
from controller.localization.slam_config import OdometryNoise, SlamConfig
from controller.localization.submap import Submap

__all__ = [
    "OdometryNoise",
    "Slam",
    "SlamConfig",
    "SlamStats",
    "odometry_trajectory",
    "voxel_filter",
]

F64 = npt.NDArray[np.float64]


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
        # Frozen fields as bytes, deflated (~1 % of cells are walls: ~50× smaller), shape, origin.
        self._frozen_store: dict[int, tuple[bytes, tuple[int, int], tuple[float, float]]] = {}
        self._coarse: dict[int, LikelihoodField] = {}  # frozen submaps, max-pooled
        # Submaps whose coarse field holds its max pyramid, least recently searched first.
        self._pyramids: OrderedDict[int, None] = OrderedDict()
        self._submap_path: dict[int, F64] = {}  # frozen submaps: node positions in their frame
        self._drift = DriftGraph(self.config.closure_sigma[1] ** 2)
        self._anchor_submap: dict[int, int] = {}  # anchor node -> submap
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
        """Global pose of the robot base at every scan added so far, in order, (n, 3).

        A scan that is not a node is carried by odometry from the node before it and, with
        ``SlamConfig.interpolate_scans``, also from the node after it; the two disagree by
        the graph's correction of the odometry between the nodes, which is spread over the
        scans between them in proportion to the odometry path to each (a Brownian bridge)
        instead of landing whole on the next node."""
        if not self._scan_node:
            return np.zeros((0, 3))
        idx = np.asarray(self._scan_node)
        rel = np.asarray(self._scan_rel)
        poses = self.graph.poses
        out = compose(poses[idx], rel)
        if self.config.interpolate_scans:
            out = self._bridge(out, idx, rel, poses)
        return compose(out, self._to_base)

    def _bridge(self, fwd: F64, idx: npt.NDArray[np.int64], rel: F64, poses: F64) -> F64:
        """``fwd`` (laser poses from the node before) blended with the same scans carried
        back from the node after, by the share of the odometry path between the nodes."""
        sel = (idx + 1 < len(self._node_odom)) & np.any(rel != 0.0, axis=1)
        if not sel.any():
            return fwd
        k, r = idx[sel], rel[sel]
        odom = np.asarray(self._node_odom)
        to_next = between(compose(odom[k], r), odom[k + 1])  # from the scan's own odometry
        back = compose(poses[k + 1], inverse(to_next))
        # Path length with turning counted at the node thresholds' exchange rate, so a scan
        # halfway through a turn on the spot is halfway too.
        rate = self.config.node_distance / max(self.config.node_angle, 1e-9)
        a = np.hypot(r[:, 0], r[:, 1]) + rate * np.abs(r[:, 2])
        b = np.hypot(to_next[:, 0], to_next[:, 1]) + rate * np.abs(to_next[:, 2])
        alpha = np.where(a + b > 0, a / np.maximum(a + b, 1e-12), 0.0)
        d = back - fwd[sel]
        d[:, 2] = wrap(d[:, 2])
        out = fwd.copy()
        out[sel] = fwd[sel] + alpha[:, None] * d
        out[sel, 2] = wrap(out[sel, 2])
        return out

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
            self._path_m.append(0.0)
            self._chain_var.append(np.zeros(2))
            self._insert(node, local, pts)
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
            prev = self._submaps[-1].anchor_node if self._submaps else node
            self._anchor_submap[node] = self._drift.add_submap(
                self._path_m[node] - self._path_m[prev],
                float(self._chain_var[node][1] - self._chain_var[prev][1]),
            )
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
        self._frozen_store[k] = (zlib.compress(q.tobytes(), 1), q.shape, sm.field.origin)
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
        raw, shape, origin = self._frozen_store[k]
        q = np.frombuffer(zlib.decompress(raw), dtype=np.uint8).reshape(shape)
        f = LikelihoodField(q.astype(np.float32) / 255.0, origin, self.config.resolution)
        self._frozen_cache[k] = f
        if len(self._frozen_cache) > self.config.cache_submaps:
            self._frozen_cache.popitem(last=False)
        return f

    def _keep_pyramids(self, used: list[int]) -> None:
        """Only the ``cache_pyramids`` most recently searched coarse fields keep their max
        pyramids (one full-size grid per level, the bulk of a frozen submap's memory); the
        others drop them and rebuild them, the same, when searched again."""
        for k in used:
            self._pyramids[k] = None
            self._pyramids.move_to_end(k)
        while len(self._pyramids) > self.config.cache_pyramids:
            k, _ = self._pyramids.popitem(last=False)
            self._coarse[k].invalidate()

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
        window, at the pose the correction predicts, in the (up to three) old submaps nearest
        that pose, and the best match must agree with ``c`` (the verifier's pairwise gate) and
        score ``place_check_ratio`` of ``c``'s score.  A place that aliased (the wrong one of
        two alike corners) puts the nodes before it into walls or another corridor.  A node
        whose predicted pose no old submap covers (the robot came into the mapped area from
        new ground) can neither confirm nor refute; at least ``place_check_min`` must confirm
        and none may refute.  Returns the agreeing closures, or ``None``."""
        cfg = self.config
        poses = self.graph.poses
        chain = np.asarray(self._chain_var)
        correction = compose(compose(poses[c.anchor], c.z), inverse(poses[c.node]))
        path = np.asarray(self._path_m)
        need = cfg.place_check_ratio * c.score
        out = []
        for back in cfg.place_check_m:
            m = int(np.searchsorted(path, path[c.node] - back, side="right")) - 1
            if m < 0 or m >= c.node or self._node_points[m].shape[0] < 20:
                return None
            predicted = compose(correction, poses[m])
            near = self._candidates(predicted[:2], cfg.closure_radius)
            if not near:
                continue
            best: Closure | None = None
            for _, k in near[:3]:
                sm = self._submaps[k]
                guess = between(poses[sm.anchor_node], predicted)
                got = match(
                    self._frozen_field(k),
                    self._node_points[m],
                    guess,
                    cfg.place.refine_window,
                    0.0,
                )
                if got is None or (best is not None and got.score <= best.score):
                    continue
                check = Closure(sm.anchor_node, m, got.pose, got.score)
                if self._verifier.consistent(c, check, poses, chain):
                    best = check
            if best is None or best.score < need:
                return None
            out.append(best)
        return out if len(out) >= cfg.place_check_min else None

    def _search_places(self, node: int) -> None:
        """Whole-submap place search against the old submaps the recency search may no longer
        reach (see ``SlamConfig.place_every``).  How far the estimate may be off a submap is
        what the graph's shortest chain to it allows (:mod:`controller.localization.drift`):
        the drift since the last closure bounds it only near that closure."""
        cfg = self.config
        pts = self._node_points[node]
        if not self._frozen_store or cfg.place_max_candidates == 0 or pts.shape[0] < 20:
            return
        src = self._node_submap[node]
        along, var_r = self._drift.from_submap(
            src,
            self._path_m[node] - self._path_m[self._submaps[src].anchor_node],
            float(self._chain_var[node][1] - self._chain_var[self._submaps[src].anchor_node][1]),
        )
        poses = self.graph.poses
        me = poses[node]
        current = self._live[0] if self._live else len(self._submaps)
        d_nodes = np.hypot(poses[:, 0] - me[0], poses[:, 1] - me[1])
        # (distance, submap, reach, heading window), nearest first
        cands: list[tuple[float, int, float, float]] = []
        for k in self._frozen_store:
            chain = float(along[k])
            if current - k < cfg.closure_min_gap or not np.isfinite(chain):
                continue
            if cfg.closure_drift_per_m * chain <= 0.5 * cfg.closure_window.linear:
                continue  # the recency search's window still reaches it
            reach = min(cfg.closure_radius + cfg.place_drift_per_m * chain, cfg.place_radius_max)
            nodes = self._submaps[k].nodes
            dist = float(d_nodes[nodes[0] : nodes[-1] + 1].min())
            if dist <= reach:
                # The heading may have drifted by what the chain's sequential edges allow (3σ of
                # their summed variance), no more: a corner that matches only turned further
                # (one corridor corner seen as another) is not searched for.
                turn = cfg.closure_window.angular + 3.0 * np.sqrt(max(float(var_r[k]), 0.0))
                cands.append((dist, k, reach, min(np.pi, turn)))
        if not cands:
            return
        cands.sort()
        cands = cands[: cfg.place_max_candidates]
        # One coarse search over every submap within reach at once, then the best distinct
        # places (in the world frame: the same place seen in two overlapping submaps is one)
        # refined on their submaps' full fields.  The best must be unique among all of them.
        found: list[tuple[F64, PlaceMatch]] = []
        meta: list[tuple[int, float]] = []  # per place: its submap's anchor node and reach
        searched: set[int] = set()

        def search(group: list[tuple[float, int, float, float]]) -> None:
            group = [c for c in group if c[1] not in searched]
            if not group:
                return
            self.stats.place_attempts += 1
            hits = search_submaps(
                [
                    PlaceCandidate(
                        self._coarse[k],
                        between(poses[self._submaps[k].anchor_node], me),
                        self._submap_path[k],
                        turn,
                    )
                    for _, k, _, turn in group
                ],
                thin_points(pts, cfg.place.coarse_points),
                cfg.closure_min_score,
                count=16 * cfg.place.hypotheses,
                margin=cfg.place.margin,
            )
            searched.update(c[1] for c in group)
            self._keep_pyramids([c[1] for c in group])
            seeds: list[tuple[F64, int, F64]] = []  # world pose, submap, pose in its frame
            for hit in hits:
                k = group[hit.index][1]
                world = compose(poses[self._submaps[k].anchor_node], hit.pose)
                if all(distinct_places(world, q, cfg.place.min_separation) for q, _, _ in seeds):
                    seeds.append((world, hit.index, hit.pose))
                if len(seeds) >= cfg.place.hypotheses:
                    break
            for _, i, pose in seeds:
                _, k, reach, _ = group[i]
                m = match(self._frozen_field(k), pts, pose, cfg.place.refine_window, 0.0)
                if m is None:
                    continue
                cov = m.covariance[:2, :2]
                std = float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (cov + cov.T)).max(), 0.0)))
                anchor = self._submaps[k].anchor_node
                found.append((compose(poses[anchor], m.pose), PlaceMatch(m.pose, m.score, std)))
                meta.append((anchor, reach))

        search(cands)
        best = unique_best(found, cfg.closure_min_score, cfg.place)
        if best is None:
            return
        # The likeliest alias of a place is the same corridor a few submaps along it: the
        # submaps next to its own in the chain must have been searched too (they may lie
        # beyond the reach), and it must still be the unique best.
        k_best = self._anchor_submap[meta[best][0]]
        _, _, reach, turn = next(c for c in cands if c[1] == k_best)
        search(
            [
                (0.0, k, reach, turn)
                for k in range(k_best - cfg.place_neighbours, k_best + cfg.place_neighbours + 1)
                if k in self._frozen_store and current - k >= cfg.closure_min_gap
            ]
        )
        again = unique_best(found, cfg.closure_min_score, cfg.place)
        if again != best:
            return
        # A place further from the estimate than the chain's drift allows is not this one.
        where, h = found[best]
        if float(np.hypot(*(where[:2] - me[:2]))) > meta[best][1]:
            return
        self.stats.place_candidates += 1
        c = Closure(meta[best][0], node, h.pose, h.score)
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
            a = self._anchor_submap.get(c.anchor, self._node_submap[c.anchor])
            self._drift.close(a, self._node_submap[c.node])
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
