"""Tuning of :class:`~controller.localization.slam.Slam`: the odometry error model and every
constant of local tracking, loop closure and place search, with why each is what it is."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controller.localization.matcher import SearchWindow
from controller.localization.place import PlaceConfig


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
    # ``Slam._search_places``).  Candidates: submaps within ``closure_radius`` +
    # ``place_drift_per_m`` × the graph's chain to them (:mod:`controller.localization.drift`;
    # up to ``place_radius_max``), all of them searched in one coarse branch and bound
    # (:func:`~controller.localization.place.search_submaps`; the nearest
    # ``place_max_candidates`` when there are more).  A drift bound wider than the recency
    # search's: an unmatched return is what this search is for, so it must not assume the
    # estimate is good.  8 %: on the long synthetic loop of
    # `tests/controller/localization/test_slam_longloop.py` the return is 21-27 m off after
    # 260-280 m of chain (seeds 1-3); 5 % missed two of the three.
    place_every: int = 16
    place_max_candidates: int = 400
    place_drift_per_m: float = 0.08
    place_radius_max: float = 60.0
    # A unique place match enters the graph only when the nodes this far back along the path
    # (m) match where its correction puts them (``Slam._check_place``).
    place_check_m: tuple[float, ...] = (1.5, 3.5, 6.0)
    # Each of them confirms when its best match there agrees and scores this share of the
    # place's own score (scans of a place seen again weeks later, or through people and
    # opened doors, fit an old map less than the live one; a wrong place puts them in walls
    # or free space, where a small-window match scores like no match at all), and at least
    # ``place_check_min`` must confirm (a node whose predicted pose no old submap covers
    # neither confirms nor refutes).
    place_check_ratio: float = 0.6
    place_check_min: int = 2
    # A unique place is believed only if it stays unique when the submaps this many before and
    # after its own in the chain (the rest of the corridor it is in) are searched too.
    place_neighbours: int = 4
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
    # Coarse place-search fields that keep their max pyramids (the most recently searched);
    # more than one search's worth of candidates, so a search rarely rebuilds one.
    cache_pyramids: int = 128
    # The laser's pose in the robot base's frame (x, y, θ): scans are in the laser's frame,
    # odometry in and poses out are the base's.  A laser ahead of the base sweeps a circle
    # when the robot turns on the spot; ignoring that smears every turn into the map.
    sensor_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # A scan that is not a node gets the graph's correction of the odometry between the nodes
    # before and after it in proportion to how far along it is (``Slam.trajectory``), not all
    # of the correction of the node before.
    interpolate_scans: bool = True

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
            ("place_neighbours", self.place_neighbours, 0, 1000),
            ("place_check_ratio", self.place_check_ratio, 0.0, 1.0),
            ("place_check_min", self.place_check_min, 0, 100),
            ("closure_min_score", self.closure_min_score, 0.0, 1.0),
            ("optimize_every", self.optimize_every, 1, 100_000),
            ("max_points", self.max_points, 3, 100_000),
            ("range_margin", self.range_margin, 0.0, 100.0),
            ("cache_submaps", self.cache_submaps, 1, 10_000),
            ("cache_pyramids", self.cache_pyramids, 1, 100_000),
        ]
        for name, v, lo, hi in checks:
            if not lo <= v <= hi:
                raise ValueError(f"{name} must be in [{lo}, {hi}], got {v!r}")
        if len(self.sensor_offset) != 3 or not np.all(np.isfinite(self.sensor_offset)):
            raise ValueError(f"sensor_offset must be 3 finite numbers, got {self.sensor_offset!r}")
