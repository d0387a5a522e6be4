"""Verification of loop closures before they enter the pose graph: a closure is believed only
when another one found nearby in time agrees on how the map must move.

A loop-closure match says where node n sits in an old submap, hence where it sits in the
world: P = pose(anchor) ⊕ z.  Against the current estimate pose(n) that is a correction of the
trajectory.  Two true closures found a few nodes apart imply the same correction, up to the
matches' own error and the little drift between the two nodes; a closure that aliased (the
wrong door of a row of doors, the wrong aisle of a warehouse) implies a correction no second
match repeats.  This is the pairwise-consistency idea of RRR (Latif et al. 2013) and of
Olson's single-cluster graph partitioning, kept small: each candidate waits until a partner
within ``window`` nodes agrees within the gate, or it expires unused; one that agrees with the
current estimate within its own match error enters at once (it cannot bend the map further).  The optimiser's Cauchy
kernel stays behind it as the second line for a wrong pair.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from controller.localization.se2 import between, compose

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Closure:
    """A loop-closure match: node ``node`` seen at ``z`` in the frame of node ``anchor``."""

    anchor: int
    node: int
    z: F64
    score: float


@dataclass(frozen=True)
class VerifierConfig:
    """``window``: nodes within which two closures may vouch for each other; the gate is
    ``sigmas`` × the std of the difference of two closures' corrections — two matches'
    errors (``closure_sigma``) plus the drift of the chain between their nodes (the sums of
    its sequential edges' variances, given to :meth:`ClosureVerifier.offer`; a heading error
    also moves the far node by its lever arm)."""

    window: int = 40
    sigmas: float = 3.0
    closure_sigma: tuple[float, float] = (0.05, np.radians(1.0))

    def __post_init__(self) -> None:
        if self.window < 1 or not self.sigmas > 0:
            raise ValueError(
                f"window must be >= 1 and sigmas > 0, got {self.window}, {self.sigmas}"
            )


class ClosureVerifier:
    """Holds candidate closures until a consistent partner arrives; returns the verified ones."""

    def __init__(self, config: VerifierConfig | None = None) -> None:
        self.config = config or VerifierConfig()
        self._pending: list[Closure] = []
        self._accepted: list[Closure] = []  # recent accepted ones, within the window
        self.rejected = 0  # expired without a partner

    def gate(self, a: Closure, b: Closure, chain_var: F64, lever: float) -> tuple[float, float]:
        c = self.config
        va = chain_var[a.node] - chain_var[b.node]
        vt, vr = abs(float(va[0])), abs(float(va[1]))
        st = np.sqrt(2 * c.closure_sigma[0] ** 2 + vt + vr * lever**2)
        sr = np.sqrt(2 * c.closure_sigma[1] ** 2 + vr)
        return c.sigmas * float(st), c.sigmas * float(sr)

    def consistent(self, a: Closure, b: Closure, poses: F64, chain_var: F64) -> bool:
        """Do ``a`` and ``b`` move the map alike?  ``b``'s correction, carried to ``a``'s node
        along the current estimate, is compared with where ``a`` puts that node."""
        pa = compose(poses[a.anchor], a.z)
        pb = compose(poses[b.anchor], b.z)
        rel = between(poses[b.node], poses[a.node])
        via_b = compose(pb, rel)
        d = between(pa, via_b)
        gt, gr = self.gate(a, b, chain_var, float(np.hypot(rel[0], rel[1])))
        return bool(np.hypot(d[0], d[1]) <= gt and abs(d[2]) <= gr)

    def agrees_with_estimate(self, c: Closure, poses: F64) -> bool:
        d = between(poses[c.node], compose(poses[c.anchor], c.z))
        st, sr = self.config.closure_sigma
        s = self.config.sigmas
        return bool(np.hypot(d[0], d[1]) <= s * st and abs(d[2]) <= s * sr)

    def offer(self, c: Closure, poses: F64, chain_var: F64) -> list[Closure]:
        """Add a candidate; returns the closures verified by it (itself and its partners).
        ``chain_var[n]`` is the summed (translational, rotational) variance of the sequential
        edges from node 0 to node n."""
        w = self.config.window
        kept = []
        for p in self._pending:
            if c.node - p.node > w:
                self.rejected += 1
            else:
                kept.append(p)
        self._pending = kept
        self._accepted = [a for a in self._accepted if c.node - a.node <= w]
        # A partner is another node's match: one scan matched into two overlapping submaps
        # sees the same walls twice, and would vouch for its own aliasing.
        # A closure that agrees with the graph as it is (within its own match error) cannot
        # bend the map by more than that: it enters at once.
        if self.agrees_with_estimate(c, poses):
            self._accepted.append(c)
            return [c]
        partners = [
            p for p in self._pending if p.node != c.node and self.consistent(c, p, poses, chain_var)
        ]
        vouched = partners or [
            a
            for a in self._accepted
            if a.node != c.node and self.consistent(c, a, poses, chain_var)
        ]
        if not vouched:
            self._pending.append(c)
            return []
        out = [*partners, c]
        self._pending = [p for p in self._pending if all(p is not q for q in partners)]
        self._accepted += out
        return out

    @property
    def pending(self) -> int:
        return len(self._pending)
