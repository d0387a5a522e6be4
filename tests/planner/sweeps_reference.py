"""The dense sweeps of planner.localsearch as they were written first: every position searched in
turn. The reference the block-skipping sweeps must match move for move
(tests/planner/test_localsearch.py)."""

from __future__ import annotations

import numpy as np

from planner.localsearch import OR_OPT_SEGMENT, IntArray


def two_opt_sweep(d: IntArray, o: IntArray) -> bool:
    """One sweep of 2-opt, in place: reverse o[i+1..j] when it shortens the path."""
    k = len(o)
    changed = False
    for i in range(k - 2):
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
            changed = True
    return changed


def or_opt_sweep(d: IntArray, o: IntArray) -> bool:
    """One sweep of Or-opt, in place: move a run o[s..s+L-1] (never the start) between two
    other consecutive points, or to the end, either way round, when that shortens the path."""
    changed = False
    s = 1
    while s < len(o):
        k = len(o)
        moved = False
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
            moved = changed = True
            break
        if not moved:
            s += 1
    return changed


def tail_sweep(d: IntArray, o: IntArray) -> bool:
    """One sweep, in place: cut the path after the start into A X Y (X = o[s..e] of any
    length, Y the rest, never empty) and rejoin it as A Y X, A Y X', A Y' X or A Y' X' (' :
    reversed) when that shortens it — the 3-opt moves at the open end, which Or-opt's short
    runs cannot make: a walk that went out along a long dead end and back early ends there,
    and the part it then walked back over is turned round."""
    changed = False
    s = 1
    while s < len(o) - 1:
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
            changed = True
        else:
            s += 1
    return changed
