"""Shortens a coverage walk by local search on its visit order, using 2-opt with neighbour
lists at jumps, then Or-opt (runs of up to three visits moved to where they fit, either way
round), both on geodesic costs over the padded lattice of :mod:`planner.lattice`; and, for
regions small enough to hold their geodesic distance matrix, full 2-opt and Or-opt over every
pair of positions (:func:`_dense_polish`), which repairs what the neighbour-list moves cannot
see: a walk that left a one-cell strip or a ragged edge behind and comes back for it later.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt

from planner.lattice import _expand, _Lattice

IntArray = npt.NDArray[np.int64]

LOCAL_RADIUS = 40
"""2-opt only reconnects cells this close (Manhattan), each try a bounded search: on ragged
floor plans the walk leaves pockets behind and returns to them over long jumps, which only
reconnections this far apart repair (on the IPA plans a radius of 4 left 1-2.5 % more moves)."""


# -- local search on the visit order -------------------------------------------------------
def _two_opt(lat: _Lattice, path: list[int], region: list[bool], start: int) -> list[int]:
    """2-opt over the order of first visits with geodesic costs, moves drawn from neighbour
    lists at jumps only (most steps already cost 1, so only jumps can improve)."""
    order: list[int] = []
    seen: set[int] = set()
    for v in path:
        if v not in seen and (region[v] or v == start):
            seen.add(v)
            order.append(v)
    if len(order) < 4:
        return path
    w = lat.w
    offs = (-w, w, -1, 1)

    def manhattan(a: int, b: int) -> int:
        return abs(a // w - b // w) + abs(a % w - b % w)

    pos = {v: i for i, v in enumerate(order)}
    first_at: dict[int, int] = {}
    for k, v in enumerate(path):
        if v in pos and v not in first_at:
            first_at[v] = k
    # Between successive first visits the walk follows shortest routes, so these are geodesic.
    cost = [first_at[order[i + 1]] - first_at[order[i]] for i in range(len(order) - 1)]

    def jump_positions() -> list[int]:
        # The sweep looks only at jumps (a unit step cannot improve): found in one numpy pass
        # instead of stepping over every unit step in Python.
        out: list[int] = np.flatnonzero(np.asarray(cost, dtype=np.int64) > 1).tolist()
        return out

    improved = True
    passes = 0
    while improved and passes < 20:
        improved = False
        passes += 1
        jumps = jump_positions()
        k = 0
        while k < len(jumps):
            i = jumps[k]
            a, b = order[i], order[i + 1]
            done = False
            for o in offs:
                x = a + o
                p = pos.get(x)
                if p is None or p == i or p == i + 1:
                    continue
                if p > i + 1:
                    # edges (a,b),(x,y) -> (a,x),(b,y); reverse order[i+1..p]
                    if p == len(order) - 1:
                        gain = cost[i] - 1
                        if gain > 0:
                            _reverse(order, cost, pos, i + 1, p)
                            cost[i] = 1
                            done = True
                            break
                        continue
                    y = order[p + 1]
                    budget = cost[i] + cost[p] - 1 - 1
                    gap = manhattan(b, y)
                    if budget < gap or gap > LOCAL_RADIUS:
                        continue
                    d_by = lat.dist(b, y, min(budget, 2 * LOCAL_RADIUS))
                    if d_by is None:
                        continue
                    _reverse(order, cost, pos, i + 1, p)
                    cost[i] = 1
                    cost[p] = d_by
                    done = True
                    break
                else:
                    # p < i: edges (x,x+),(a,b) -> (x,a),(x+,b); reverse order[p+1..i]
                    xp = order[p + 1]
                    budget = cost[p] + cost[i] - 1 - 1
                    gap = manhattan(xp, b)
                    if budget < gap or gap > LOCAL_RADIUS:
                        continue
                    d_xb = lat.dist(xp, b, min(budget, 2 * LOCAL_RADIUS))
                    if d_xb is None:
                        continue
                    _reverse(order, cost, pos, p + 1, i)
                    cost[p] = 1
                    cost[i] = d_xb
                    done = True
                    break
            if done:  # the costs after i moved: on from the jumps after i now
                improved = True
                jumps = jump_positions()
                k = bisect.bisect_right(jumps, i)
            else:
                k += 1
    return _expand(lat, order)


def _first_visits(path: Sequence[int], region: Sequence[bool], start: int) -> list[int]:
    """The start, then each region cell in the order the path first reaches it."""
    order = [start]
    seen = {start}
    for v in path:
        if region[v] and v not in seen:
            seen.add(v)
            order.append(v)
    return order


OR_OPT_SEGMENT = 3
"""Longest run of consecutive visits Or-opt moves elsewhere in the order."""

OR_OPT_PASSES = 8
"""Or-opt sweeps over the order at most (each sweep only looks next to jumps)."""


def _or_opt(lat: _Lattice, order: list[int]) -> list[int]:
    """Or-opt on the visit order with geodesic costs: move a run of up to OR_OPT_SEGMENT visits
    next to a jump to a place where it fits better, either way round. Only runs touching a
    jump can win (a run between unit steps frees at most what re-inserting it costs), and only
    places next to a grid neighbour of the run's ends are tried, so a sweep is cheap. Every
    move shortens the path, so the search ends; ``order[0]`` (the start) never moves."""
    w = lat.w
    offs = (-w, w, -1, 1)
    n = len(order)
    if n < 3:
        return order

    def dist(a: int, b: int, limit: int) -> int | None:
        if a == b:
            return 0
        if abs(a - b) == 1 or abs(a - b) == w:
            return 1 if limit >= 1 else None
        return lat.dist(a, b, limit)

    cost = [dist(order[i], order[i + 1], 1 << 30) or 0 for i in range(n - 1)]

    def near_jumps() -> list[int]:
        # The positions i a run can start at to touch a jump: cost[i - 1] (before it) or one
        # of cost[i .. i + 2] (after a run of 1-3) above 1. The sweep visits only these, in
        # order: everywhere else every run length is skipped (most of a sweep, in Python).
        jumps = np.flatnonzero(np.asarray(cost, dtype=np.int64) > 1)
        near = np.unique(np.concatenate([jumps - 2, jumps - 1, jumps, jumps + 1]))
        out: list[int] = near[(near >= 1) & (near < len(order))].tolist()
        return out

    for _ in range(OR_OPT_PASSES):
        pos = {v: i for i, v in enumerate(order)}
        changed = False
        near = near_jumps()
        k = 0
        while k < len(near):
            i = near[k]
            moved = False
            for length in range(1, OR_OPT_SEGMENT + 1):
                s_, e_ = i, i + length - 1
                if e_ >= len(order):
                    break
                last = e_ == len(order) - 1
                before = cost[s_ - 1]
                after = 0 if last else cost[e_]
                if before <= 1 and after <= 1:
                    continue
                if last:
                    removal = before
                else:
                    d_pn = dist(order[s_ - 1], order[e_ + 1], before + after)
                    removal = before + after - (d_pn if d_pn is not None else before + after)
                inner = sum(cost[s_:e_])
                best = _best_insertion(order, cost, pos, s_, e_, removal, inner, offs, dist)
                if best is None:
                    continue
                j, flip, d_in, d_out = best
                seg = order[s_ : e_ + 1]
                seg_cost = cost[s_:e_]
                # cut the run out
                if last:
                    del order[s_:]
                    del cost[s_ - 1 :]
                else:
                    assert d_pn is not None
                    del order[s_ : e_ + 1]
                    del cost[s_ - 1 : e_]
                    cost[s_ - 1] = d_pn
                if j > e_:
                    j -= length
                if flip:
                    seg, seg_cost = seg[::-1], seg_cost[::-1]
                # insert between order[j] and order[j + 1] (or at the end)
                order[j + 1 : j + 1] = seg
                if j + 1 + length < len(order):  # the run went in before order[j + 1]
                    cost[j : j + 1] = [d_in, *seg_cost, d_out]
                else:
                    cost[j:j] = [d_in, *seg_cost]
                pos = {v: k for k, v in enumerate(order)}
                moved = changed = True
                break
            if moved:  # the same position again, among the positions near jumps now
                near = near_jumps()
                k = bisect.bisect_left(near, i)
            else:
                k += 1
        if not changed:
            break
    return order


def _best_insertion(
    order: list[int],
    cost: list[int],
    pos: dict[int, int],
    s_: int,
    e_: int,
    removal: int,
    inner: int,
    offs: Sequence[int],
    dist: Callable[[int, int, int], int | None],
) -> tuple[int, bool, int, int] | None:
    """Where the run order[s_..e_] re-inserts for the largest saving below ``removal``:
    (j, flipped, cost in, cost out) to go between order[j] and order[j + 1], or None."""
    first, last_c = order[s_], order[e_]
    n = len(order)
    best: tuple[int, int, bool, int, int] | None = None  # saving, j, flip, in, out
    for end, other, flip_after in ((first, last_c, False), (last_c, first, True)):
        for o in offs:
            u = end + o
            j0 = pos.get(u)
            if j0 is None or s_ - 1 <= j0 <= e_:
                continue
            # u then the run entering at ``end`` (after u), or the run leaving at ``end`` then u
            for j, head, tail, flip in (
                (j0, end, other, flip_after),
                (j0 - 1, other, end, not flip_after),
            ):
                if j < 0 or s_ - 1 <= j <= e_:
                    continue
                a = order[j]
                b = order[j + 1] if j + 1 < n else None
                if b is not None and s_ <= pos[b] <= e_:
                    continue
                old = cost[j] if b is not None else 0
                budget = removal + old - inner - 1  # what in + out may cost for a saving
                d_in = dist(a, head, budget)
                if d_in is None:
                    continue
                d_out = 0
                if b is not None:
                    got = dist(tail, b, budget - d_in)
                    if got is None:
                        continue
                    d_out = got
                saving = removal - (d_in + inner + d_out - old)
                if saving > 0 and (best is None or saving > best[0]):
                    best = (saving, j, flip, d_in, d_out)
    if best is None:
        return None
    return best[1], best[2], best[3], best[4]


def _reverse(order: list[int], cost: list[int], pos: dict[int, int], lo: int, hi: int) -> None:
    """Reverse order[lo..hi] in place, keeping the inner edge costs and positions in step."""
    order[lo : hi + 1] = order[lo : hi + 1][::-1]
    cost[lo:hi] = cost[lo:hi][::-1]
    for k in range(lo, hi + 1):
        pos[order[k]] = k


DENSE_PASSES = 12
"""Sweeps of full 2-opt + Or-opt at most (each sweep is O(k^2) in vectorised numpy)."""


def _dense_polish(d: IntArray, order: list[int]) -> list[int]:
    """Full 2-opt then Or-opt (runs of 1..OR_OPT_SEGMENT, either way round) on an open path
    over the matrix ``d`` (geodesic steps between the k points), position 0 pinned (the start),
    the far end free. Every applied move shortens the path, best move per position first, so
    the result is deterministic and the search ends; returns the new order of point indices."""
    o = np.asarray(order, dtype=np.int64)
    k = len(o)
    if k < 4:
        return list(order)
    for _ in range(DENSE_PASSES):
        changed = _two_opt_sweep(d, o)
        changed = _or_opt_sweep(d, o) or changed
        changed = _tail_sweep(d, o) or changed
        if not changed:
            break
    out: list[int] = o.tolist()
    return out


SWEEP_BLOCK = 256
"""Most positions a dense sweep looks at together: one (block x k) numpy pass finds the first
of them with an improving move, and only that one is searched as before. Blocks start at two
positions after each move and double while they find none: a polished walk has long stretches
without a move, a raw order a move nearly everywhere."""

_NONE = 1 << 40  # a gain no move has (masked cells), or a cost no move reaches


def _two_opt_sweep(d: IntArray, o: IntArray) -> bool:
    """One sweep of 2-opt, in place: reverse o[i+1..j] when it shortens the path, position by
    position, the best j at each."""
    k = len(o)
    changed = False
    i = 0
    while i < k - 2:
        i = _next_two_opt(d, o, i)
        if i >= k - 2:
            break
        changed = _two_opt_at(d, o, i) or changed
        i += 1
    return changed


def _two_opt_at(d: IntArray, o: IntArray, i: int) -> bool:
    k = len(o)
    a, b = o[i], o[i + 1]
    js = np.arange(i + 2, k)
    x = o[js]
    y_next = np.append(o[i + 3 :], -1)  # o[j + 1], -1 past the end
    old = d[a, b] + np.where(y_next >= 0, d[x, np.maximum(y_next, 0)], 0)
    new = d[a, x] + np.where(y_next >= 0, d[b, np.maximum(y_next, 0)], 0)
    gain = old - new
    best = int(np.argmax(gain))
    if gain[best] > 0:
        j = int(js[best])
        o[i + 1 : j + 1] = o[i + 1 : j + 1][::-1].copy()
        return True
    return False


def _next_two_opt(d: IntArray, o: IntArray, i: int) -> int:
    """The first position >= i where :func:`_two_opt_at` has a move (k - 2 if none): the
    same gains, a block of positions at once."""
    k = len(o)
    x = o
    y = np.append(o[1:], o[-1])
    has_y = np.arange(k) < k - 1
    d_xy = np.where(has_y, d[x, y], 0)
    block = 2
    while i < k - 2:
        rows = np.arange(i, min(i + block, k - 2))
        a, b = o[rows][:, None], o[rows + 1][:, None]
        gain = d[a, b] + d_xy[None, :] - d[a, x[None, :]] - np.where(has_y, d[b, y[None, :]], 0)
        gain[np.arange(k)[None, :] < rows[:, None] + 2] = -_NONE
        hit = np.flatnonzero(gain.max(axis=1) > 0)
        if len(hit):
            return int(rows[hit[0]])
        i = int(rows[-1]) + 1
        block = min(2 * block, SWEEP_BLOCK)
    return k - 2


def _or_opt_sweep(d: IntArray, o: IntArray) -> bool:
    """One sweep of Or-opt, in place: move a run o[s..s+L-1] (never the start) between two
    other consecutive points, or to the end, either way round, when that shortens the path."""
    changed = False
    s = 1
    while s < len(o):
        s = _next_or_opt(d, o, s)
        if s >= len(o):
            break
        if _or_opt_at(d, o, s):
            changed = True  # and the same position again
        else:
            s += 1
    return changed


def _or_opt_at(d: IntArray, o: IntArray, s: int) -> bool:
    k = len(o)
    for length in range(1, OR_OPT_SEGMENT + 1):
        e = s + length - 1
        if e >= k:
            break
        p, h, t = o[s - 1], o[s], o[e]
        inner = o[s : e + 1]
        rest = np.concatenate([o[:s], o[e + 1 :]])
        if e + 1 < k:
            q = o[e + 1]
            removal = d[p, h] + d[t, q] - d[p, q]
        else:
            removal = d[p, h]
        u, v = rest[:-1], rest[1:]
        base = d[u, v]
        fwd = d[u, h] + d[t, v] - base
        rev = d[u, t] + d[h, v] - base
        cand = np.minimum(fwd, rev)
        end_f = d[rest[-1], h]
        end_r = d[rest[-1], t]
        j = int(np.argmin(cand)) if len(cand) else 0
        best = int(cand[j]) if len(cand) else 1 << 30
        at_end = min(end_f, end_r) < best
        if at_end:
            best = int(min(end_f, end_r))
        if best >= removal:
            continue
        if at_end:
            seg = inner if end_f <= end_r else inner[::-1]
            o[:] = np.concatenate([rest, seg])
        else:
            seg = inner if fwd[j] <= rev[j] else inner[::-1]
            o[:] = np.concatenate([rest[: j + 1], seg, rest[j + 1 :]])
        return True
    return False


def _next_or_opt(d: IntArray, o: IntArray, s: int) -> int:
    """The first position >= s where :func:`_or_opt_at` has a move (len(o) if none). A run
    has one iff some place costs less than its removal frees: the edges of the rest (those
    of the path away from the run, and p-q where it was cut out, the run turned round there)
    or the end, either way round; computed for a block of positions at once."""
    k = len(o)
    m = np.arange(k - 1)
    u, v = o[:-1], o[1:]
    base = d[u, v]
    block = 2
    while s < k:
        rows = np.arange(s, min(s + block, k))
        found = np.zeros(len(rows), dtype=bool)
        for length in range(1, OR_OPT_SEGMENT + 1):
            e = rows + length - 1
            ok = e < k
            e = np.minimum(e, k - 1)
            p, h, t = o[rows - 1], o[rows], o[e]
            has_q = e + 1 < k
            q = o[np.minimum(e + 1, k - 1)]
            removal = d[p, h] + np.where(has_q, d[t, q] - d[p, q], 0)
            hh, tt = h[:, None], t[:, None]
            fwd = d[u[None, :], hh] + d[tt, v[None, :]] - base[None, :]
            rev = d[u[None, :], tt] + d[hh, v[None, :]] - base[None, :]
            cand = np.minimum(fwd, rev)
            away = (m[None, :] < rows[:, None] - 1) | (m[None, :] > e[:, None])
            best = np.where(away, cand, _NONE).min(axis=1) if k > 1 else np.full(len(rows), _NONE)
            in_place = np.where(has_q, d[p, t] + d[h, q] - d[p, q], _NONE)
            last = np.where(e < k - 1, o[-1], p)
            at_end = np.minimum(d[last, h], d[last, t])
            best = np.minimum(np.minimum(best, in_place), at_end)
            found |= ok & (best < removal)
        hit = np.flatnonzero(found)
        if len(hit):
            return int(rows[hit[0]])
        s = int(rows[-1]) + 1
        block = min(2 * block, SWEEP_BLOCK)
    return k


def _tail_sweep(d: IntArray, o: IntArray) -> bool:
    """One sweep, in place: cut the path after the start into A X Y (X = o[s..e] of any
    length, Y the rest, never empty) and rejoin it as A Y X, A Y X', A Y' X or A Y' X' (' :
    reversed) when that shortens it — the 3-opt moves at the open end, which Or-opt's short
    runs cannot make: a walk that went out along a long dead end and back early ends there,
    and the part it then walked back over is turned round."""
    changed = False
    s = 1
    while s < len(o) - 1:
        s = _next_tail(d, o, s)
        if s >= len(o) - 1:
            break
        if _tail_at(d, o, s):
            changed = True  # and the same position again
        else:
            s += 1
    return changed


def _tail_at(d: IntArray, o: IntArray, s: int) -> bool:
    k = len(o)
    p, h = o[s - 1], o[s]
    es = np.arange(s, k - 1)
    t, q = o[es], o[es + 1]
    last = o[-1]
    keep_y = d[p, q] + np.minimum(d[last, h], d[last, t])  # A Y X or A Y X'
    turn_y = d[p, last] + np.minimum(d[q, h], d[q, t])  # A Y' X or A Y' X'
    gain = d[p, h] + d[t, q] - np.minimum(keep_y, turn_y)
    best = int(np.argmax(gain))
    if gain[best] > 0:
        e = int(es[best])
        x, y = o[s : e + 1].copy(), o[e + 1 :].copy()
        tb, qb = int(t[best]), int(q[best])
        if turn_y[best] < keep_y[best]:
            y = y[::-1]
            if d[qb, tb] < d[qb, h]:
                x = x[::-1]
        elif d[last, tb] < d[last, h]:
            x = x[::-1]
        o[:] = np.concatenate([o[:s], y, x])
        return True
    return False


def _next_tail(d: IntArray, o: IntArray, s: int) -> int:
    """The first position >= s where :func:`_tail_at` has a move (len(o) - 1 if none): the
    same gains, a block of positions at once."""
    k = len(o)
    t, q = o[:-1], o[1:]  # by e: o[e], o[e + 1]
    last = o[-1]
    d_tq = d[t, q]
    d_last_t = d[last, t]
    block = 2
    while s < k - 1:
        rows = np.arange(s, min(s + block, k - 1))
        p, h = o[rows - 1][:, None], o[rows][:, None]
        keep_y = d[p, q[None, :]] + np.minimum(d[last, h], d_last_t[None, :])
        turn_y = d[p, last] + np.minimum(d[q[None, :], h], d[q[None, :], t[None, :]])
        gain = d[p, h] + d_tq[None, :] - np.minimum(keep_y, turn_y)
        gain[np.arange(k - 1)[None, :] < rows[:, None]] = -_NONE
        hit = np.flatnonzero(gain.max(axis=1) > 0)
        if len(hit):
            return int(rows[hit[0]])
        s = int(rows[-1]) + 1
        block = min(2 * block, SWEEP_BLOCK)
    return k - 1
