"""Loop-closure verification: a deliberately wrong closure injected into a synthetic loop does
not move the map; closures that agree with each other or with the estimate get in."""

from __future__ import annotations

import numpy as np
import pytest

from controller.localization.closures import Closure, ClosureVerifier, VerifierConfig
from controller.localization.se2 import between, compose
from controller.localization.slam import Slam, SlamConfig
from controller.localization.synthetic import cast, loop_path, loop_world, noisy_odometry

WORLD = loop_world()
TRUTH = loop_path(laps=1.2, step=0.1)
WRONG = np.array([0.8, -0.6, np.radians(12.0)])  # a match one doorway off, and turned


class _Injecting(Slam):
    """Offers one wrong closure (node ``at`` seen ``WRONG`` off in node 0's frame)."""

    at = -1

    def _search_closures(self, node: int) -> None:
        super()._search_closures(node)
        if node == self.at:
            p = self.graph.poses
            z = compose(between(p[0], p[node]), WRONG)
            self.offer_closure(Closure(0, node, z, 0.9))


def _run(cfg: SlamConfig, inject_at: int) -> tuple[np.ndarray, Slam]:
    rng = np.random.default_rng(5)
    odom = noisy_odometry(TRUTH, 0.02, 0.01, rng, rot_bias=0.01)
    slam = _Injecting(cfg)
    slam.at = inject_at
    for k, (p, o) in enumerate(zip(TRUTH, odom, strict=True)):
        slam.add(cast(WORLD, p, noise=0.01, rng=rng, t=0.1 * k), o)
    slam.finish()
    return slam.trajectory(), slam


@pytest.mark.parametrize("verify", [True, False])
def test_a_wrong_closure_does_not_bend_the_map(verify: bool) -> None:
    cfg = SlamConfig(verify_closures=verify)
    clean, _ = _run(cfg, -1)
    # Node 160 is on the second lap, 0.8 m and 12° from where a wrong match puts it.
    bent, slam = _run(cfg, 160)
    moved = np.hypot(*(bent[:, :2] - clean[:, :2]).T)
    if verify:
        assert moved.max() < 0.03
        assert slam.stats.closures > 5  # the true closures still got in
    else:
        # Without verification the same closure drags the map: the test can fail.
        assert moved.max() > 0.1


def test_verifier_pairs_consistent_closures_and_drops_a_lone_outlier() -> None:
    # A straight chain of 60 nodes, 0.1 m apart, whose estimate has drifted 0.5 m along x
    # relative to an old part of the map (nodes 0-9).
    poses = np.zeros((60, 3))
    poses[:, 0] = 0.1 * np.arange(60)
    chain = np.column_stack((np.arange(60) * 0.02**2, np.arange(60) * np.radians(0.5) ** 2))
    v = ClosureVerifier(VerifierConfig(window=10))
    shift = np.array([-0.5, 0.0, 0.0])  # the true correction

    def true_z(node: int, anchor: int) -> np.ndarray:
        world = compose(shift, poses[node])
        return np.array([world[0] - poses[anchor][0], world[1], world[2]])

    assert v.offer(Closure(0, 40, true_z(40, 0), 0.8), poses, chain) == []  # waits
    got = v.offer(Closure(5, 44, true_z(44, 5), 0.8), poses, chain)
    assert {c.node for c in got} == {40, 44}  # the partner vouched for it
    # An outlier: 1 m the other way; no partner within 10 nodes, it expires.
    assert (
        v.offer(Closure(0, 48, true_z(48, 0) + np.array([1.5, 0.0, 0.0]), 0.9), poses, chain) == []
    )
    assert v.offer(Closure(0, 59, true_z(59, 0), 0.9), poses, chain) == []
    assert v.rejected == 1 and v.pending == 1
    # A closure that agrees with the estimate as it stands enters at once.
    assert len(v.offer(Closure(0, 50, poses[50] - poses[0], 0.9), poses, chain)) == 1
