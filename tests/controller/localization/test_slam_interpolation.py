"""Scans that are not nodes share the graph's correction between the nodes around them (a
Brownian bridge), and dropping the coarse fields' pyramids leaves the place search unchanged."""

from __future__ import annotations

import dataclasses

import numpy as np

from controller.localization.matcher import SearchWindow
from controller.localization.se2 import between, compose
from controller.localization.slam import Slam, SlamConfig
from controller.localization.synthetic import cast, noisy_odometry, office, polyline_path

WORLD = office(12.0, 8.0)


def _straight_run(cfg: SlamConfig) -> tuple[Slam, np.ndarray]:
    # 5 cm steps: two scans in three are not nodes (a node every 15 cm).
    truth = polyline_path([(2.0, 2.0), (9.0, 2.0)], 0.05)
    rng = np.random.default_rng(0)
    odom = noisy_odometry(truth, 0.02, 0.01, rng)
    slam = Slam(cfg)
    for k, (p, o) in enumerate(zip(truth, odom, strict=True)):
        slam.add(cast(WORLD, p, noise=0.01, rng=rng, t=0.05 * k, max_range=5.6), o)
    return slam, truth


def test_a_scan_between_two_nodes_gets_its_share_of_their_correction() -> None:
    slam, _ = _straight_run(SlamConfig(place_every=0, closure_max_candidates=0))
    nodes = np.asarray(slam._scan_node)
    assert slam.stats.nodes < nodes.size / 2
    slam.config = dataclasses.replace(slam.config, interpolate_scans=False)
    before_flat = slam.trajectory()
    slam.config = dataclasses.replace(slam.config, interpolate_scans=True)
    before = slam.trajectory()
    # Move every node after node k by 10 cm sideways (in the map frame): scans between k and
    # k + 1 must move by the share of the odometry path they are along it, those after
    # k + 1 by the whole 10 cm, those before k not at all.
    k = int(nodes[nodes.size // 2])
    poses = slam.graph.poses.copy()
    poses[k + 1 :, 1] += 0.10
    slam.graph.set_poses(poses)
    moved = slam.trajectory()[:, 1] - before[:, 1]
    idx = np.flatnonzero(nodes == k)
    assert idx.size >= 2  # the node itself and at least one scan after it
    share = moved[idx[1:]] / 0.10
    assert np.all((share > 0.05) & (share < 0.95)), share
    assert np.all(np.diff(share) > 0)  # further along, more of it
    assert np.allclose(moved[: idx[0] + 1], 0.0, atol=1e-9)
    assert np.allclose(moved[idx[-1] + 1 :], 0.10, atol=1e-9)
    # Without the bridge the scans between k and k + 1 keep node k's pose: they do not move.
    slam.config = dataclasses.replace(slam.config, interpolate_scans=False)
    flat = slam.trajectory()[:, 1] - before_flat[:, 1]
    assert np.allclose(flat[idx[1:]], 0.0, atol=1e-9)


def test_the_bridge_follows_the_truth_better_than_the_node_before() -> None:
    slam, truth = _straight_run(SlamConfig(place_every=0, closure_max_candidates=0))
    nodes = np.asarray(slam._scan_node)
    between_nodes = np.r_[False, nodes[1:] == nodes[:-1]]
    err = {}
    for flag in (False, True):
        slam.config = dataclasses.replace(slam.config, interpolate_scans=flag)
        est = compose(truth[0], slam.trajectory())
        e = between(est, truth)
        err[flag] = float(np.hypot(e[between_nodes, 0], e[between_nodes, 1]).mean())
    assert err[True] < err[False], err


def test_dropped_pyramids_rebuild_the_same_place_search() -> None:
    # Along the office with place search on every 4th node (a recency window so small that
    # the place search starts after 5 m of chain), once with pyramids kept for one coarse
    # field only: the same searches and the same graph come out.
    truth = polyline_path([(2.0, 2.0), (10.0, 2.0), (10.0, 5.0)], 0.15)
    rng = np.random.default_rng(1)
    odom = noisy_odometry(truth, 0.03, 0.02, rng)
    scans = [cast(WORLD, p, noise=0.01, rng=rng, t=0.15 * k) for k, p in enumerate(truth)]
    out = []
    kept = 0
    for cache in (10_000, 1):
        window = SearchWindow(linear=0.2, angular=np.radians(15.0))
        cfg = SlamConfig(submap_nodes=10, place_every=4, closure_window=window)
        slam = Slam(dataclasses.replace(cfg, cache_pyramids=cache))
        for s, o in zip(scans, odom, strict=True):
            slam.add(s, o)
        slam.finish()
        out.append((slam.trajectory(), slam.stats))
        assert len(slam._pyramids) <= cache
        kept = len(slam._pyramids) if cache > 1 else kept
    assert kept >= 2  # more than one coarse field was searched: with a cache of one, dropped
    assert out[0][1].place_attempts > 3, out[0][1]
    assert out[0][1] == out[1][1]
    assert np.array_equal(out[0][0], out[1][0])
