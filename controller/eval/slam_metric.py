"""The Freiburg SLAM benchmark metric (Kümmerle et al. 2009), with tolerant time-stamp matching
and a breakdown of the error by where in the log and over what time gap it arises.

Each relation (t1, t2, δ*) is the true pose of scan t2 in the frame of scan t1.  With estimated
poses x1, x2 its error is E = (x1⁻¹ ⊕ x2) ⊖ δ*; the benchmark reports mean ± std over all
relations of ‖translation(E)‖ (m) and |rotation(E)| (deg), with unit weights.

Relation files and logs do not always spell a stamp alike (one log's relations give 5
decimals where its scans give 6), so each relation stamp is matched to the estimated pose
nearest in time, and only within a tolerance (1 ms by default: scanners run at 5–75 Hz, so
neighbouring scans are 13 ms or more apart and a 1 ms window never picks the wrong one).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.localization.se2 import between, compose

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

DEFAULT_TOLERANCE_S = 1e-3
# Time gaps between a relation's two scans (s): roughly logarithmic, so short hops (local
# tracking), minutes (a corridor and back) and loops across the whole log are apart.
GAP_EDGES_S = (0.0, 1.0, 10.0, 30.0, 100.0, 300.0, 1000.0, float("inf"))


@dataclass(frozen=True)
class Relations:
    """Relation time stamps as written in the file (strings) and δ* = (x, y, yaw)."""

    t1: list[str]
    t2: list[str]
    delta: F64

    def subset(self, keep: list[int]) -> Relations:
        return Relations([self.t1[i] for i in keep], [self.t2[i] for i in keep], self.delta[keep])


@dataclass(frozen=True)
class Metric:
    trans_mean: float
    trans_std: float
    rot_mean_deg: float
    rot_std_deg: float
    count: int

    def as_dict(self) -> dict[str, float | int]:
        return {
            "trans_mean_m": round(self.trans_mean, 4),
            "trans_std_m": round(self.trans_std, 4),
            "rot_mean_deg": round(self.rot_mean_deg, 3),
            "rot_std_deg": round(self.rot_std_deg, 3),
            "relations": self.count,
        }


@dataclass(frozen=True)
class Bin:
    """Relations in one interval [lo, hi) of start time or time gap (s) and their mean errors."""

    lo: float
    hi: float
    count: int
    trans_mean: float
    rot_mean_deg: float

    def as_dict(self) -> dict[str, Any]:
        return {
            "from_s": self.lo,
            "to_s": self.hi if np.isfinite(self.hi) else None,
            "relations": self.count,
            "trans_mean_m": round(self.trans_mean, 4),
            "rot_mean_deg": round(self.rot_mean_deg, 3),
        }


@dataclass(frozen=True)
class Analysis:
    """The metric, the per-relation errors and poses, and the error by minute and by gap."""

    metric: Metric
    trans: F64  # m, per relation
    rot: F64  # rad, per relation
    x1: F64  # matched estimated poses (m, 3)
    x2: F64
    expected2: F64  # where x2 should be by the relation: x1 ⊕ δ*
    start_s: F64  # relation's first stamp minus the first estimated pose's stamp
    gap_s: F64  # |t2 - t1|
    by_minute: list[Bin]
    by_gap: list[Bin]
    tolerance_s: float

    def worst(self, n: int) -> I64:
        """Indices of the ``n`` relations with the largest translational error, worst first."""
        return np.asarray(np.argsort(-self.trans, kind="stable")[: max(n, 0)], dtype=np.int64)

    def as_dict(self, rel: Relations, worst: int = 10) -> dict[str, Any]:
        return {
            **self.metric.as_dict(),
            "tolerance_s": self.tolerance_s,
            "trans_median_m": round(float(np.median(self.trans)), 4),
            "trans_p90_m": round(float(np.percentile(self.trans, 90)), 4),
            "by_minute": [{"minute": int(b.lo // 60), **b.as_dict()} for b in self.by_minute],
            "by_gap": [b.as_dict() for b in self.by_gap],
            "worst": [
                {
                    "t1": rel.t1[i],
                    "t2": rel.t2[i],
                    "trans_m": round(float(self.trans[i]), 4),
                    "rot_deg": round(float(np.degrees(self.rot[i])), 3),
                    "gap_s": round(float(self.gap_s[i]), 3),
                }
                for i in self.worst(worst)
            ],
        }


def read_relations(path: str | Path) -> Relations:
    t1: list[str] = []
    t2: list[str] = []
    rows: list[tuple[float, float, float]] = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        f = line.split()
        if not f or f[0].startswith("#"):
            continue
        if len(f) != 8:
            raise ValueError(f"{path}:{n}: expected 8 fields, got {len(f)}")
        try:
            float(f[0]), float(f[1])
            rows.append((float(f[2]), float(f[3]), float(f[7])))
        except ValueError:
            raise ValueError(f"{path}:{n}: fields must be numbers: {line.strip()!r}") from None
        t1.append(f[0])
        t2.append(f[1])
    return Relations(t1, t2, np.array(rows, dtype=np.float64).reshape(-1, 3))


def read_poses(path: str | Path) -> dict[str, F64]:
    """A ``timestamp x y theta`` file → {timestamp string: pose}."""
    out: dict[str, F64] = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        f = line.split()
        if not f or f[0].startswith("#"):
            continue
        if len(f) != 4:
            raise ValueError(f"{path}:{n}: expected 4 fields, got {len(f)}")
        try:
            float(f[0])
            out[f[0]] = np.array([float(f[1]), float(f[2]), float(f[3])])
        except ValueError:
            raise ValueError(f"{path}:{n}: fields must be numbers: {line.strip()!r}") from None
    return out


class StampIndex:
    """Estimated poses sorted by time, looked up by the nearest stamp within a tolerance."""

    def __init__(self, poses: dict[str, F64], tolerance_s: float = DEFAULT_TOLERANCE_S) -> None:
        if not tolerance_s >= 0:
            raise ValueError(f"tolerance must be >= 0 s, got {tolerance_s!r}")
        if not poses:
            raise ValueError("no estimated poses")
        stamps = np.array([float(k) for k in poses], dtype=np.float64)
        order = np.argsort(stamps, kind="stable")
        self.stamps = stamps[order]
        self.poses = np.array(list(poses.values()), dtype=np.float64).reshape(-1, 3)[order]
        self.tolerance_s = float(tolerance_s)

    def lookup(self, stamps: list[str]) -> I64:
        """Index of the nearest pose for each stamp; ``KeyError`` names the first stamp with
        no pose within the tolerance."""
        q = np.array([float(s) for s in stamps], dtype=np.float64)
        hi = np.clip(np.searchsorted(self.stamps, q), 0, self.stamps.size - 1)
        lo = np.clip(hi - 1, 0, self.stamps.size - 1)
        take_lo = np.abs(self.stamps[lo] - q) <= np.abs(self.stamps[hi] - q)
        idx = np.where(take_lo, lo, hi)
        off = np.abs(self.stamps[idx] - q)
        # A relative slack of a few float64 ulps: 1134864648.67354 and .673540 are equal.
        bad = np.flatnonzero(off > self.tolerance_s + 4e-16 * np.abs(q))
        if bad.size:
            k = int(bad[0])
            raise KeyError(
                f"no estimated pose for relation time stamp {stamps[k]} within "
                f"{self.tolerance_s:g} s (nearest {off[k]:.6f} s away)"
            )
        return np.asarray(idx, dtype=np.int64)


def _bins(values: F64, trans: F64, rot: F64, edges: list[float]) -> list[Bin]:
    out = []
    for lo, hi in itertools.pairwise(edges):
        m = (values >= lo) & (values < hi)
        if m.any():
            out.append(
                Bin(lo, hi, int(m.sum()), float(trans[m].mean()), float(np.degrees(rot[m]).mean()))
            )
    return out


def analyse(
    poses: dict[str, F64], rel: Relations, tolerance_s: float = DEFAULT_TOLERANCE_S
) -> Analysis:
    """Every relation's error, the metric, and the breakdown by minute of start and by gap.

    Raises ``ValueError`` for no relations, ``KeyError`` naming the first relation time stamp
    without an estimated pose within ``tolerance_s``.
    """
    if not rel.t1:
        raise ValueError("relations must not be empty")
    index = StampIndex(poses, tolerance_s)
    x1 = index.poses[index.lookup(rel.t1)]
    x2 = index.poses[index.lookup(rel.t2)]
    err = between(rel.delta, between(x1, x2))
    trans = np.hypot(err[:, 0], err[:, 1])
    rot = np.abs(err[:, 2])
    t1 = np.array([float(s) for s in rel.t1])
    t2 = np.array([float(s) for s in rel.t2])
    start = np.minimum(t1, t2) - index.stamps[0]
    gap = np.abs(t2 - t1)
    rd = np.degrees(rot)
    metric = Metric(
        float(trans.mean()), float(trans.std()), float(rd.mean()), float(rd.std()), int(trans.size)
    )
    minutes = [60.0 * k for k in range(int(max(start.max(), 0.0) // 60) + 2)]
    return Analysis(
        metric=metric,
        trans=trans,
        rot=rot,
        x1=x1,
        x2=x2,
        expected2=compose(x1, rel.delta),
        start_s=start,
        gap_s=gap,
        by_minute=_bins(start, trans, rot, minutes),
        by_gap=_bins(gap, trans, rot, list(GAP_EDGES_S)),
        tolerance_s=index.tolerance_s,
    )


def relation_errors(
    poses: dict[str, F64], rel: Relations, tolerance_s: float = DEFAULT_TOLERANCE_S
) -> tuple[F64, F64]:
    """Per-relation translational (m) and absolute rotational (rad) errors."""
    a = analyse(poses, rel, tolerance_s)
    return a.trans, a.rot


def evaluate(
    poses: dict[str, F64], rel: Relations, tolerance_s: float = DEFAULT_TOLERANCE_S
) -> Metric:
    return analyse(poses, rel, tolerance_s).metric


def relations_within(rel: Relations, stamps: list[str], tolerance_s: float) -> Relations:
    """The relations whose both stamps have a scan among ``stamps`` (a log cut short, or with
    scans dropped)."""
    if not stamps:
        return rel.subset([])
    s = np.sort(np.array([float(x) for x in stamps]))

    def near(q: list[str]) -> npt.NDArray[np.bool_]:
        v = np.array([float(x) for x in q])
        hi = np.clip(np.searchsorted(s, v), 0, s.size - 1)
        lo = np.clip(hi - 1, 0, s.size - 1)
        d = np.minimum(np.abs(s[hi] - v), np.abs(s[lo] - v))
        return np.asarray(d <= tolerance_s + 4e-16 * np.abs(v))

    if not rel.t1:
        return rel
    ok = near(rel.t1) & near(rel.t2)
    return rel.subset([int(i) for i in np.flatnonzero(ok)])
