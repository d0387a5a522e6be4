"""A makespan lower bound that counts each robot's commute: release times and a flow test.

Time model and notation as in :mod:`planner.plan`: ``step_s`` per move, ``dwell_c`` at the
first visit of each cell ``c`` to clean (by the robot whose region holds it), turns ≥ 0 s.
Write ``w_c = step_s + dwell_c`` and ``d_ic`` for the step distance from robot i's start to
``c`` (∞ across components).

**Claim.** If some plan has makespan ≤ T, then the following transportation problem is
feasible: each cell ``c`` to clean ships ``w_c`` units to the robots; robot i has a time line
``[0, T + step_s]``, and what ``c`` ships to robot i may only use the part ``[step_s * d_ic,
T + step_s]`` of it; the units robot i receives never exceed the length of the time line they
may use (for every ``t``: what cells with ``d_ic ≥ t`` ship to i is at most ``T + step_s -
step_s * t``).

**Proof.** Take the plan; robot i cleans the set ``C_i`` (the sets are disjoint and cover every
cell to clean). Run robot i's clock along its path: each move adds ``step_s``, each first visit
of a cell of ``C_i`` then adds its dwell. For ``c`` in ``C_i`` let ``a_c`` be the clock when
the robot first arrives at ``c``; a walk needs at least ``d_ic`` moves to get there, so ``a_c ≥
step_s * d_ic``. The interval ``J_c = (a_c - step_s, a_c + dwell_c]`` — the move into ``c``,
then its dwell — has length ``w_c``; the start cell, cleaned without a move, has ``a_c = 0``
and ``J_c = (-step_s, dwell_c]``. Different cells of ``C_i`` have disjoint ``J_c`` (each holds
its own move and its own dwell on the robot's clock), and all lie in ``(-step_s, T]`` because
the robot's time, which is at most T, counts every move and dwell (turns only add to it).
Shifting by ``step_s``, robot i's cells occupy disjoint pieces of ``[0, T + step_s]``, piece
``c`` inside ``[step_s * d_ic, T + step_s]``: a feasible shipment (``c`` ships all of ``w_c`` to
its own robot). ∎

So a T for which the problem is infeasible is a lower bound on every plan's makespan.
Feasibility is a maximum flow: source → cell (capacity ``w_c``) → robot i's layer ``d_ic`` →
layer ``d_ic + 1`` → … (uncapacitated: later time serves too) → sink, with layer ``t`` of robot
i holding ``[step_s * t, step_s * (t + 1))`` of its time line (the last layer all that is
left up to ``T + step_s``); the problem is feasible iff the flow saturates every cell.
Capacities are integers in 1/100 s, the cells' rounded down and the time lines' rounded up, so
rounding only makes the test easier to pass and an infeasible verdict stays a proof.
Feasibility only grows with T, so a search from the caller's bound upward keeps the largest T
shown infeasible.

This bound sees what the per-component bounds of :mod:`planner.plan` do not: robots crowded
at one end of a floor must walk before they can take cells nobody nearer takes (the k-th
robot's share lies beyond what the closer robots can clean by the time it gets there). It
does not see that a walk is continuous (a robot done with the cells near its start still has
to walk to the next ones), so where robots start spread over the floor it adds little.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import maximum_flow

from planner.grid import Grid

Cell = tuple[int, int]
# Capacities in units of 1/_SCALE s (scipy's maximum flow takes integers).
_SCALE = 100.0
# The flow network's cell-to-robot arcs at most (robots x reachable cells): above this the
# flow test is skipped and the caller's bound stands (a maximum flow on 260,000 arcs costs
# about half a second, and the plan's CPU budget is about a second).
MAX_ARCS = 150_000
# The search stops when the infeasible and feasible T are this close (relative).
_RELATIVE_GAP = 2e-3
_UNLIMITED = 1 << 30


def release_lower_bound(
    grid: Grid,
    starts: Sequence[Cell],
    must: npt.NDArray[np.bool_],
    dwell: npt.NDArray[np.float64],
    step_s: float,
    at_least: float = 0.0,
    *,
    max_arcs: int = MAX_ARCS,
) -> float:
    """The largest makespan shown infeasible by the flow test of the module docstring, and at
    least ``at_least`` (a bound the caller already holds); ``at_least`` when the network
    would have more than ``max_arcs`` cell-to-robot arcs."""
    if not starts or not must.any():
        return at_least
    start_nodes = np.array([grid.node_of[int(r), int(c)] for r, c in starts], dtype=np.int64)
    dist_all = grid.node_distances(start_nodes)  # (robots, n_free), -1 unreachable
    must_n = must[grid.free]
    reach = (dist_all >= 0) & must_n[None, :]
    cells = np.flatnonzero(reach.any(axis=0))
    if len(cells) == 0 or int(reach[:, cells].sum()) > max_arcs:
        return at_least
    w = step_s + dwell[grid.free][cells]
    cap_w_cells = np.floor(w * _SCALE).astype(np.int64)
    need = int(cap_w_cells.sum())
    # Cells at the same distance from every robot are interchangeable in the network (same
    # arcs, each as wide as the cell's work): one node per distance vector with their summed
    # work has the same maximum flow, on far fewer arcs where robots start close together.
    dist, group = np.unique(dist_all[:, cells].T, axis=0, return_inverse=True)
    dist = np.ascontiguousarray(dist.T)
    cap_w = np.bincount(group.ravel(), weights=cap_w_cells, minlength=dist.shape[1])
    cap_w = np.rint(cap_w).astype(np.int64)
    ok = dist >= 0
    n_cells, n_robots = dist.shape[1], len(starts)
    layers = np.where(ok, dist, 0).max(axis=1) + 1  # per robot: layers 0 .. max distance
    first = 2 + n_cells + np.concatenate([[0], np.cumsum(layers)[:-1]])  # node of layer 0
    # Arcs that do not depend on T: source → cell, cell → layer, layer → next layer.
    rob, cell = np.nonzero(ok)
    chain_from = np.concatenate([first[i] + np.arange(layers[i] - 1) for i in range(n_robots)])
    fixed_rows = np.concatenate([np.zeros(n_cells, np.int64), 2 + cell, chain_from])
    fixed_cols = np.concatenate(
        [2 + np.arange(n_cells), first[rob] + dist[rob, cell], chain_from + 1]
    )
    fixed_caps = np.concatenate(
        [cap_w, cap_w[cell], np.full(len(chain_from), _UNLIMITED, np.int64)]
    )
    layer_nodes = np.concatenate([first[i] + np.arange(layers[i]) for i in range(n_robots)])
    layer_t = np.concatenate([np.arange(layers[i]) for i in range(n_robots)])
    layer_last = np.concatenate([np.arange(layers[i]) == layers[i] - 1 for i in range(n_robots)])
    n_nodes = 2 + n_cells + int(layers.sum())
    rows = np.concatenate([fixed_rows, layer_nodes])
    cols = np.concatenate([fixed_cols, np.ones(len(layer_nodes), np.int64)])

    def feasible(t_s: float) -> bool:
        end = t_s + step_s
        lo = step_s * layer_t
        hi = np.where(layer_last, end, np.minimum(step_s * (layer_t + 1), end))
        caps = np.ceil(np.maximum(hi - lo, 0.0) * _SCALE).astype(np.int64)
        graph = csr_matrix(
            (np.concatenate([fixed_caps, caps]).astype(np.int32), (rows, cols)),
            shape=(n_nodes, n_nodes),
        )
        return int(maximum_flow(graph, 0, 1).flow_value) >= need

    lo = float(at_least)
    if feasible(lo):
        return lo
    # One robot alone can clean everything by the last release plus all the work.
    hi_bound = float(w.sum()) + step_s * float(layers.max())
    hi = max(lo, step_s) * (1 + 4 * _RELATIVE_GAP)
    while hi < hi_bound and not feasible(hi):
        lo, hi = hi, min(hi_bound, lo + 2 * (hi - lo))
    hi = min(hi, hi_bound)
    while hi - lo > _RELATIVE_GAP * hi:
        mid = 0.5 * (lo + hi)
        if feasible(mid):
            hi = mid
        else:
            lo = mid
    return lo
