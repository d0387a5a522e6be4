"""Refine a partition by subtree moves until the largest estimated time stops falling
(step 3 of the default method of :mod:`planner.partition`, whose docstring gives the time model).

A region is kept as a BFS spanning tree rooted at its entry cell, so handing away a *subtree*
keeps both regions connected with no articulation-point test (the rest still hangs from the
root; the subtree is connected and touches its receiver). A tree is its nodes, each node's
subtree weight and preorder interval (the subtree of x is the nodes whose preorder index lies
in [tin[x], tout[x]]), built from the neighbour table in a few vectorised passes; the donor's
tree is updated in place when a subtree leaves (what is left is still the BFS tree of the
smaller region), and only the receiver's is rebuilt, when it is next needed (:class:`_Trees`:
a region that receives several times in a row is rebuilt once). Moves, the heaviest region
first:

* transfer: a boundary subtree to a lighter neighbour, the one that best halves the gap;
* peel: one boundary cell that is not the entry and whose removal keeps the region
  connected (its in-region neighbours meet around it) to the lightest neighbour it touches:
  where every boundary subtree of the BFS tree is too heavy (a neighbour touching the
  region only near its entry, where the subtrees hold everything beyond);
* keep: for a room entered by its door (neighbours touch it only near the root): keep a
  subtree, hand the rest, root included, to a neighbour, and commute to what is kept;
* chain: when no pair can trade, pass load from the heaviest region to one of the lightest
  along a path of adjacent regions, each handing on about what it received but never so
  little that it ends above the old maximum (subtrees are lumpy, so a smaller amount and
  other light regions are tried too);
* relocate: a boxed-in lightest robot gives its region to a neighbour and takes a subtree
  of another region instead, commuting to it.

Every move must lower the largest load it touches, so the sorted load vector falls
lexicographically and the refinement terminates; it also stops at the target the caller gives
(1.001 x the bound) and after a move budget (``_MAX_MOVES_PER_ROBOT``).
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp
from scipy.sparse import csgraph

from planner.grid import Grid

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]

# Refinement moves per robot and region pair before we stop looking (a safety net; the
# potential argument above already guarantees termination).
_MAX_MOVES_PER_ROBOT = 60
# A boxed-in robot may move its region elsewhere this many times (per robot) in one refinement.
_RELOCATIONS_PER_ROBOT = 2
# Load-passing chains tried per robot once pairwise moves stall.
_CHAINS_PER_ROBOT = 4
# Fractions of the load gap a chain tries to pass on, largest first.
_CHAIN_SCALES = (1.0, 0.5, 0.25)
# Light regions a chain may end in, lightest first.
_CHAIN_TARGETS = 4


_IN_NODE_ORDER = [1, 3, 2, 0]
"""The columns of the neighbour table (planner.partition.OFFSETS: down, up, right, left) in
node-number order: up, left, right, down."""


class _Trees(dict[int, "_Tree"]):
    """The regions' trees by label, each built when first asked for: a region that receives
    cells drops its tree, and a region that receives several times before it gives anything
    (or is looked at) is built once. Built from the ownership of that moment, which is the
    ownership it would have been rebuilt from at its last receipt: a region's cells change
    only when it receives (its tree dropped) or gives (its tree read first)."""

    def __init__(self, build: Callable[[int], _Tree]) -> None:
        super().__init__()
        self._build = build

    def __missing__(self, label: int) -> _Tree:
        t = self._build(label)
        self[label] = t
        return t


class _Tree:
    """A region as a BFS spanning tree from its entry cell: the nodes, their parents and
    subtree weights (all vectorised through scipy's csgraph)."""

    __slots__ = ("nodes", "root_local", "sub", "tin", "tout")

    def __init__(
        self, nbr: IntArray, owner: IntArray, label: int, root: int, w: FloatArray
    ) -> None:
        # The region's own graph straight from the neighbour table (no sparse slicing of the
        # whole floor's adjacency: the refinement builds thousands of these).
        nodes = np.flatnonzero(owner == label)
        m = len(nodes)
        pos = np.full(len(owner), -1, dtype=np.int64)
        pos[nodes] = np.arange(m)
        # Each row's neighbours in node order (up, left, right, down), as a sliced adjacency
        # matrix would list them: the BFS breaks its ties the same way. Nodes are numbered in
        # row-major order, so that is a fixed reordering of the table's columns, no sort.
        nb = nbr[nodes][:, _IN_NODE_ORDER]
        loc = np.where(nb >= 0, pos[np.maximum(nb, 0)], -1)
        inside = loc >= 0
        # int32 indices: scipy would otherwise copy int64 ones down to int32 on every build
        indptr = np.zeros(m + 1, dtype=np.int32)
        np.cumsum(inside.sum(axis=1), out=indptr[1:])
        sub_adj = sp.csr_matrix(
            (np.ones(int(indptr[-1])), loc[inside].astype(np.int32), indptr), shape=(m, m)
        )
        root_local = int(pos[root])
        order, pred = csgraph.breadth_first_order(
            sub_adj, root_local, directed=True, return_predecessors=True
        )
        order = np.asarray(order, dtype=np.int64)
        parent = np.asarray(pred, dtype=np.int64)
        children = order[1:]
        parents = parent[children]
        # The BFS tree's child lists as CSR (children grouped by parent), then its preorder.
        by_parent = children[np.argsort(parents, kind="stable")]
        child_ptr = np.zeros(m + 1, dtype=np.int32)
        np.cumsum(np.bincount(parents, minlength=m), out=child_ptr[1:])
        child_graph = sp.csr_matrix(
            (np.ones(len(children)), by_parent.astype(np.int32), child_ptr), shape=(m, m)
        )
        pre = np.asarray(
            csgraph.depth_first_order(
                child_graph, root_local, directed=True, return_predecessors=False
            ),
            dtype=np.int64,
        )
        tin = np.full(m, m, dtype=np.int64)  # unreached cells (never, if connected): empty
        tin[pre] = np.arange(len(pre))
        # The subtree of x is the preorder interval [tin[x], tout[x]]: it ends just before x's
        # next sibling or, for a last child, where its parent's ends. Resolved for all nodes
        # at once by pointer jumping along the last-child links (log2 of the depth steps).
        tout = np.full(m, len(pre) - 1, dtype=np.int64)
        link = np.arange(m)
        sib = children[np.lexsort((tin[children], parents))]
        same = parent[sib[1:]] == parent[sib[:-1]]
        tout[sib[:-1][same]] = tin[sib[1:][same]] - 1
        last = np.ones(len(sib), dtype=bool)
        last[:-1] = ~same
        link[sib[last]] = parent[sib[last]]
        while True:
            nxt = link[link]
            if np.array_equal(nxt, link):
                break
            link = nxt
        tout = np.where(link != np.arange(m), tout[link], tout)
        tout[tin >= len(pre)] = m - 1
        # Subtree weights from prefix sums over the preorder.
        csum = np.concatenate([[0.0], np.cumsum(w[nodes][pre])])
        sub = w[nodes].astype(np.float64).copy()
        reached = tin < len(pre)
        sub[reached] = csum[tout[reached] + 1] - csum[tin[reached]]
        self.nodes = nodes
        self.root_local = root_local
        self.sub = sub
        self.tin = tin
        self.tout = tout

    def inside(self, local: int) -> npt.NDArray[np.bool_]:
        """Mask over ``nodes`` of the subtree hanging from local index ``local``."""
        out: npt.NDArray[np.bool_] = (self.tin >= self.tin[local]) & (self.tin <= self.tout[local])
        return out

    def subtree(self, local: int) -> IntArray:
        """Global node numbers of the subtree hanging from local index ``local``."""
        out: IntArray = self.nodes[self.inside(local)]
        return out

    def without(self, local: int) -> _Tree:
        """The tree once the subtree at ``local`` is handed away, updated in place of a
        rebuild: what is left still hangs from the root by the same (shortest) paths, so it
        is the BFS tree of the smaller region; only the ancestors' weights change, and the
        preorder intervals stay valid with a gap where the subtree was."""
        gone = self.inside(local)
        t = self.tin[local]
        ancestors = (self.tin < t) & (self.tout >= t)
        sub = self.sub - np.where(ancestors, self.sub[local], 0.0)
        keep = ~gone
        out = object.__new__(_Tree)
        out.nodes = self.nodes[keep]
        out.sub = sub[keep]
        out.tin = self.tin[keep]
        out.tout = self.tout[keep]
        out.root_local = int(np.count_nonzero(keep[: self.root_local]))
        return out


def _refine(
    grid: Grid,
    ids: IntArray,
    load: FloatArray,
    owner: IntArray,
    entry_nodes: IntArray,
    w: FloatArray,
    nbr: IntArray,
    target: float,
    dist: FloatArray,
    step_s: float,
    extra: FloatArray,
    *,
    peel: bool = False,
) -> None:
    """Refine in place (module docstring); ``peel`` allows the peel move, for regions whose
    tours do not depend on their shape (whole 2x2 blocks: a Spanning-Tree-Coverage tour of
    N-1 moves on any connected union of them); on cells it makes ragged boundaries the tours
    pay for."""

    def tree(i: int) -> _Tree:
        return _Tree(nbr, owner, i, int(entry_nodes[i]), w)

    trees = _Trees(tree)
    ring = _ring_table(grid) if peel else None
    budget = _MAX_MOVES_PER_ROBOT * len(ids)
    relocations = _RELOCATIONS_PER_ROBOT * len(ids)
    chains = _CHAINS_PER_ROBOT * len(ids)
    # Regions known to have no move; a region's moves depend only on its own tree and its
    # neighbours' loads, so a move un-sticks just the two regions and their neighbours.
    stuck: set[int] = set()

    while budget > 0 and float(load[ids].max()) > target:
        moved = False
        for a in sorted((int(i) for i in ids), key=lambda i: -load[i]):
            if a in stuck:
                continue
            best = _best_transfer(a, trees[a], load, owner, nbr)
            if best is not None:
                b, local = best
                cells = trees[a].subtree(local)
                moved_w = float(trees[a].sub[local])
                owner[cells] = b
                load[a] -= moved_w
                load[b] += moved_w
                kept = trees[a].without(local)
            elif (
                ring is not None
                and (peeled := _best_peel(a, trees[a], load, owner, nbr, ring, w)) is not None
            ):
                b, x = peeled
                owner[x] = b
                load[a] -= float(w[x])
                load[b] += float(w[x])
                kept = None  # the donor's tree changes shape: rebuilt below
            else:
                keep = _best_keep(a, trees[a], load, owner, nbr, dist, step_s, extra)
                if keep is None:
                    stuck.add(a)
                    continue
                b, local, new_load = keep
                t = trees[a]
                inside = (t.tin >= t.tin[local]) & (t.tin <= t.tout[local])
                load[b] += float(t.sub[t.root_local] - t.sub[local])
                owner[t.nodes[~inside]] = b
                entry_nodes[a] = int(t.nodes[local])
                load[a] = new_load
                kept = None  # a new root: rebuilt below
            # A move un-sticks the two regions and every region next to either, before or
            # after it: the two hold the same cells together before and after, so one look
            # at the neighbours of their union (in the new ownership) finds them all. With
            # three regions or fewer that is every region but at most one, which is cheaper
            # to look at again than to look for (a stuck region only ever stays stuck).
            if len(ids) <= 3:
                stuck.clear()
            else:
                union = np.flatnonzero((owner == a) | (owner == b))
                stuck.difference_update(_labels_around(union, owner, nbr))
                stuck.discard(a)
                stuck.discard(b)
            if kept is None:
                del trees[a]
            else:
                trees[a] = kept
            trees.pop(b, None)
            moved = True
            budget -= 1
            break  # loads changed: re-rank before the next move
        if moved:
            continue
        stuck.clear()
        if chains > 0:
            chains -= 1
            if _chain(ids, trees, load, owner, nbr, tree):
                continue
        if relocations <= 0:
            return
        relocations -= 1
        changed = _relocate(ids, trees, load, owner, entry_nodes, nbr, dist, step_s, extra)
        if not changed:
            return
        for i in changed:
            trees.pop(i, None)


def _labels_around(nodes: IntArray, owner: IntArray, nbr: IntArray) -> set[int]:
    """The owners of the cells next to any of the nodes (their own labels included)."""
    nb = nbr[nodes].ravel()
    o = owner[nb[nb >= 0]]
    o = o[o >= 0]
    return {int(v) for v in np.flatnonzero(np.bincount(o))} if len(o) else set()


def _chain(
    ids: IntArray,
    trees: dict[int, _Tree],
    load: FloatArray,
    owner: IntArray,
    nbr: IntArray,
    tree: Callable[[int], _Tree],
) -> bool:
    """Pass load from the heaviest region to a light one along a path of adjacent regions,
    each handing its successor a subtree of about the same weight, so the regions in between
    keep their load: what pairwise moves cannot do when the heaviest region is ringed by
    heavy neighbours. Kept only if every region on the path ends below the old maximum;
    otherwise undone. Returns whether anything changed."""
    hi = max((int(i) for i in ids), key=lambda i: load[i])
    roots = np.array([trees[int(i)].nodes[trees[int(i)].root_local] for i in ids], dtype=np.int64)
    mean = float(load[ids].mean())
    for path in _region_paths(ids, hi, load, owner, nbr, roots):
        if _chain_along(path, trees, load, owner, nbr, tree, mean):
            return True
    return False


def _chain_along(
    path: list[int],
    trees: dict[int, _Tree],
    load: FloatArray,
    owner: IntArray,
    nbr: IntArray,
    tree: Callable[[int], _Tree],
    mean: float,
) -> bool:
    hi = path[0]
    first = min(float(load[hi]) - float(load[path[-1]]), 2 * (float(load[hi]) - mean)) / 2
    saved_owner = {i: trees[i].nodes for i in path}
    saved_load = {i: float(load[i]) for i in path}
    saved_trees = {i: trees[i] for i in path}
    # Subtrees come in lumps: when passing about ``first`` overloads a region on the way,
    # smaller amounts may still get through.
    for scale in _CHAIN_SCALES:
        delta = first * scale
        top = saved_load[hi] - 1e-9
        for a, b in itertools.pairwise(path):
            # a must end below the old maximum, and so must the last region, which keeps it.
            local = _subtree_towards(
                trees[a],
                b,
                delta,
                owner,
                nbr,
                at_least=max(float(load[a]) - top, 0.0),
                at_most=top - float(load[b]) if b == path[-1] else math.inf,
            )
            if local is None:
                break
            moved_w = float(trees[a].sub[local])
            owner[trees[a].subtree(local)] = b
            load[a] -= moved_w
            load[b] += moved_w
            trees[a] = trees[a].without(local)
            trees.pop(b, None)
            delta = moved_w  # the next region passes on what it just received
        if max(float(load[i]) for i in path) < saved_load[hi] - 1e-9:
            return True
        for i in path:  # undo
            owner[saved_owner[i]] = i
            load[i] = saved_load[i]
            trees[i] = saved_trees[i]
    return False


def _region_paths(
    ids: IntArray, hi: int, load: FloatArray, owner: IntArray, nbr: IntArray, roots: IntArray
) -> list[list[int]]:
    """Fewest-hops paths from ``hi`` to the ``_CHAIN_TARGETS`` lightest regions below the mean,
    lightest first, in the graph where a -> b when a cell of a other than its root touches b
    (so a can hand b a subtree)."""
    members = np.flatnonzero(np.isin(owner, ids))
    members = members[~np.isin(members, roots)]
    nb = nbr[members]
    a = np.repeat(owner[members], 4)
    b = np.where(nb >= 0, owner[np.maximum(nb, 0)], -1).ravel()
    keep = (b >= 0) & (a != b)
    adj: dict[int, set[int]] = {}
    for x, y in zip(a[keep].tolist(), b[keep].tolist(), strict=True):
        adj.setdefault(x, set()).add(y)
    prev = {hi: -1}
    queue = deque([hi])
    while queue:
        x = queue.popleft()
        for y in sorted(adj.get(x, ())):
            if y not in prev:
                prev[y] = x
                queue.append(y)
    mean = float(load[ids].mean())
    targets = sorted((i for i in prev if i != hi), key=lambda i: (load[i], i))
    # The lightest always; further targets only while they are below the mean.
    targets = targets[:1] + [i for i in targets[1:_CHAIN_TARGETS] if load[i] < mean]
    paths = []
    for lo in targets:
        path = [lo]
        while path[-1] != hi:
            path.append(prev[path[-1]])
        paths.append(path[::-1])
    return paths


def _subtree_towards(
    t: _Tree,
    b: int,
    delta: float,
    owner: IntArray,
    nbr: IntArray,
    at_least: float = 0.0,
    at_most: float = math.inf,
) -> int | None:
    """Local index of the subtree of ``t`` touching region ``b`` whose weight is nearest
    ``delta`` among those weighing more than ``at_least`` and less than ``at_most`` (the root
    never moves), or None when there is none."""
    local = np.arange(len(t.nodes))
    local = local[local != t.root_local]
    if len(local) == 0:
        return None
    nb = nbr[t.nodes[local]]
    touches = np.any((nb >= 0) & (owner[np.maximum(nb, 0)] == b), axis=1)
    cand = local[touches]
    cand = cand[(t.sub[cand] > at_least) & (t.sub[cand] < at_most)]
    if len(cand) == 0:
        return None
    return int(cand[int(np.argmin(np.abs(t.sub[cand] - delta)))])


def _relocate(
    ids: IntArray,
    trees: dict[int, _Tree],
    load: FloatArray,
    owner: IntArray,
    entry_nodes: IntArray,
    nbr: IntArray,
    dist: FloatArray,
    step_s: float,
    extra: FloatArray,
) -> list[int]:
    """Free the lightest robot from where it is boxed in: its region joins its lightest
    neighbour (the union is connected), and it takes a subtree of another region instead,
    commuting to it — the donor and subtree that most lower the largest load involved. Returns
    the robots whose regions changed (empty: nothing to gain)."""
    lo = min((int(i) for i in ids), key=lambda i: load[i])
    mine = trees[lo].nodes
    nb = nbr[mine].ravel()
    nb = nb[nb >= 0]
    around = {int(o) for o in owner[nb]} - {lo}
    if not around:
        return []
    absorber = min(around, key=lambda i: load[i])
    work_lo = float(load[lo]) - step_s * float(dist[lo, entry_nodes[lo]]) - float(extra[lo])
    best: tuple[float, int, int, float, float] | None = None  # gain, donor, local, s, commute
    for donor in (int(i) for i in ids):
        # Not the absorber: its subtree could hold the cells where lo's old region attaches.
        if donor in (lo, absorber) or load[donor] <= load[lo]:
            continue
        t = trees[donor]
        local = np.arange(len(t.nodes))
        local = local[local != t.root_local]
        if len(local) == 0:
            continue
        s = t.sub[local]
        commute = step_s * dist[lo, t.nodes[local]] + float(extra[lo])
        new_lo = commute + s
        new_donor = float(load[donor]) - s
        new_max = np.maximum(np.maximum(new_lo, new_donor), float(load[absorber]) + work_lo)
        # The largest load involved must fall (lexicographic descent, as in _best_keep).
        gain = float(load[donor]) - new_max
        k = int(np.argmax(gain))
        if gain[k] > 1e-9 and (best is None or gain[k] > best[0]):
            best = (float(gain[k]), donor, int(local[k]), float(s[k]), float(commute[k]))
    if best is None:
        return []
    _, donor, k, s_k, commute_k = best
    cells = trees[donor].subtree(k)
    entry = int(trees[donor].nodes[k])
    owner[mine] = absorber
    load[absorber] += work_lo
    owner[cells] = lo
    load[donor] -= s_k
    entry_nodes[lo] = entry
    load[lo] = commute_k + s_k
    return sorted({lo, donor, absorber})


def _best_keep(
    a: int,
    t: _Tree,
    load: FloatArray,
    owner: IntArray,
    nbr: IntArray,
    dist: FloatArray,
    step_s: float,
    extra: FloatArray,
) -> tuple[int, int, float] | None:
    """The converse move, for a region whose neighbours touch it only near its root (a room
    entered by its door): keep one subtree, hand the rest — root included — to a neighbour
    touching that rest, and commute to the kept part. Returns (receiver, kept subtree's local
    root, a's new load) for the move that most lowers the pair's larger load, or None."""
    m = len(t.nodes)
    if m < 2:
        return None
    nb = nbr[t.nodes]
    nb_owner = np.where(nb >= 0, owner[np.maximum(nb, 0)], -1)
    local = np.arange(m)
    local = local[local != t.root_local]
    total = float(t.sub[t.root_local])
    new_a = step_s * dist[a, t.nodes[local]] + float(extra[a]) + t.sub[local]
    moved = total - t.sub[local]
    best: tuple[float, int, int, float] | None = None
    for b in np.unique(nb_owner[(nb_owner >= 0) & (nb_owner != a)]).tolist():
        touching = np.flatnonzero(np.any(nb_owner == b, axis=1))
        lo_tin, hi_tin = int(t.tin[touching].min()), int(t.tin[touching].max())
        # the rest touches b iff some touching cell lies outside the kept subtree
        ok = (lo_tin < t.tin[local]) | (hi_tin > t.tout[local])
        new_b = float(load[b]) + moved
        # Both must end below a's load: the sorted load vector then falls lexicographically
        # (so the refinement terminates) even though the commute may add total work.
        ok &= np.maximum(new_a, new_b) < float(load[a]) - 1e-9
        if not np.any(ok):
            continue
        score = np.where(ok, np.maximum(new_a, new_b), np.inf)
        k = int(np.argmin(score))
        if best is None or score[k] < best[0]:
            best = (float(score[k]), int(b), int(local[k]), float(new_a[k]))
    if best is None:
        return None
    return best[1], best[2], best[3]


def _best_transfer(
    a: int, tree: _Tree, load: FloatArray, owner: IntArray, nbr: IntArray
) -> tuple[int, int] | None:
    """The (receiver, local subtree root) that best evens ``a`` with a lighter neighbour, or
    None when no move lowers the sum of squared loads."""
    local = np.arange(len(tree.nodes))
    local = local[local != tree.root_local]
    if len(local) == 0:
        return None
    nb = nbr[tree.nodes[local]]
    nb_owner = np.where(nb >= 0, owner[np.maximum(nb, 0)], -1)
    cand_local = np.repeat(local, 4)
    cand_b = nb_owner.ravel()
    keep = (cand_b >= 0) & (cand_b != a)
    cand_local, cand_b = cand_local[keep], cand_b[keep]
    if len(cand_b) == 0:
        return None
    s = tree.sub[cand_local]
    gap = load[a] - load[cand_b]
    # Moving s changes the pair's sum of squares by 2 s (s - gap): it falls iff 0 < s < gap.
    ok = (s > 0) & (s < gap)
    if not np.any(ok):
        return None
    score = np.maximum(load[a] - s, load[cand_b] + s)
    score = np.where(ok, score, np.inf)
    k = int(np.argmin(score))
    return int(cand_b[k]), int(cand_local[k])


# The 8 cells around a cell, clockwise from north: N, NE, E, SE, S, SW, W, NW.
_RING = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))


def _ring_table(grid: Grid) -> IntArray:
    """(n_free, 8) node numbers of the cells around each free cell (``_RING``), -1 none."""
    return grid.offset_nodes(_RING)


def _best_peel(
    a: int,
    tree: _Tree,
    load: FloatArray,
    owner: IntArray,
    nbr: IntArray,
    ring: IntArray,
    w: FloatArray,
) -> tuple[int, int] | None:
    """The (receiver, cell) of the peel move (module docstring) that best evens ``a`` with a
    lighter neighbour, or None. Removing a cell keeps its region connected when the region's
    cells among its four neighbours are joined through the ring of eight around it (a path
    through the cell can go round it), which is what is tested: four-neighbours in the region
    minus the corners linking two consecutive ones, one group left."""
    x = tree.nodes[np.arange(len(tree.nodes)) != tree.root_local]
    if len(x) == 0:
        return None
    nb = nbr[x]
    nb_owner = np.where(nb >= 0, owner[np.maximum(nb, 0)], -1)
    nb_load = np.where((nb_owner >= 0) & (nb_owner != a), load[np.maximum(nb_owner, 0)], np.inf)
    k = np.argmin(nb_load, axis=1)
    b = nb_owner[np.arange(len(x)), k]
    lb = nb_load[np.arange(len(x)), k]
    s = w[x]
    ok = (s > 0) & (s < load[a] - lb)
    if not ok.any():
        return None
    x, b, s, lb = x[ok], b[ok], s[ok], lb[ok]
    fg = ring[x] >= 0
    fg &= owner[np.maximum(ring[x], 0)] == a
    edges = fg[:, 0::2]
    corners = fg[:, 1::2]
    links = edges & corners & np.roll(edges, -1, axis=1)
    groups = edges.sum(axis=1) - links.sum(axis=1)
    simple = np.maximum(groups, 1) == 1
    if not simple.any():
        return None
    score = np.where(simple, np.maximum(load[a] - s, lb + s), np.inf)
    j = int(np.argmin(score))
    return int(b[j]), int(x[j])
