"""How far the estimate may have drifted between the robot and each old submap: path length and
heading variance along the shortest chain of the pose graph between them, where a verified
loop closure is a shortcut.

The drift that a loop-closure search must allow for is not the drift since the *last* closure:
a closure against a submap a few minutes back ties the robot to that submap, not to the start
of a long loop.  On returning to the start after a kilometre of corridors with a few small
loops closed on the way, the estimate can be tens of metres and degrees off the start's
submaps even though a closure was verified a minute ago.  What bounds the error between the
robot and submap *k* is the chain of sequential edges that links them in the graph, taking
closures as links of (nearly) zero length — the graph's shortest path, found here by Dijkstra
over submaps (a few hundred vertices: the search runs every few nodes).
"""

from __future__ import annotations

import heapq

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


class DriftGraph:
    """Submaps as vertices; consecutive submaps linked by the path driven between their
    anchors (m) and the summed heading variance of the sequential edges there (rad²), closed
    loops by links of ``closure_var`` heading variance and no length."""

    def __init__(self, closure_var: float) -> None:
        if not closure_var >= 0:
            raise ValueError(f"closure_var must be >= 0 rad², got {closure_var!r}")
        self._closure_var = float(closure_var)
        self._adj: list[dict[int, tuple[float, float]]] = []

    @property
    def size(self) -> int:
        return len(self._adj)

    def add_submap(self, length: float, var: float) -> int:
        """A new submap, linked to the previous one by ``length`` m of path and ``var`` rad²
        of heading variance (ignored for the first).  Returns its index."""
        k = len(self._adj)
        self._adj.append({})
        if k > 0:
            self._link(k - 1, k, float(length), float(var))
        return k

    def close(self, a: int, b: int) -> None:
        """A verified closure between submaps ``a`` and ``b``."""
        if not (0 <= a < self.size and 0 <= b < self.size):
            raise ValueError(f"submaps {a}, {b} out of range 0..{self.size - 1}")
        if a != b:
            self._link(a, b, 0.0, self._closure_var)

    def _link(self, a: int, b: int, length: float, var: float) -> None:
        old = self._adj[a].get(b)
        if old is None or (length, var) < old:
            self._adj[a][b] = (length, var)
            self._adj[b][a] = (length, var)

    def from_submap(self, source: int, length: float = 0.0, var: float = 0.0) -> tuple[F64, F64]:
        """Per submap, the path length (m) and heading variance (rad²) along the shortest chain
        from ``source`` — plus ``length`` and ``var`` for the way from the robot to that
        submap's anchor; inf where no chain links them."""
        n = self.size
        dist = np.full(n, np.inf)
        hv = np.full(n, np.inf)
        if not 0 <= source < n:
            raise ValueError(f"source {source} out of range 0..{n - 1}")
        dist[source], hv[source] = length, var
        heap: list[tuple[float, float, int]] = [(length, var, source)]
        while heap:
            d, v, k = heapq.heappop(heap)
            if (d, v) > (dist[k], hv[k]):
                continue
            for j, (dl, dv) in self._adj[k].items():
                cand = (d + dl, v + dv)
                if cand < (dist[j], hv[j]):
                    dist[j], hv[j] = cand
                    heapq.heappush(heap, (cand[0], cand[1], j))
        return dist, hv
