"""The Freiburg SLAM benchmark metric (Kümmerle et al. 2009).

Each relation (t1, t2, δ*) is the true pose of scan t2 in the frame of scan t1.  With estimated
poses x1, x2 its error is E = (x1⁻¹ ⊕ x2) ⊖ δ*; the benchmark reports mean ± std over all
relations of ‖translation(E)‖ (m) and |rotation(E)| (deg), with unit weights.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from controller.localization.se2 import between

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Relations:
    """Relation time stamps as written in the file (strings) and δ* = (x, y, yaw)."""

    t1: list[str]
    t2: list[str]
    delta: F64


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
        t1.append(f[0])
        t2.append(f[1])
        rows.append((float(f[2]), float(f[3]), float(f[7])))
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
        out[f[0]] = np.array([float(f[1]), float(f[2]), float(f[3])])
    return out


def _key(stamp: str) -> str:
    # Stamps match as numbers (976052905.167303 == 976052905.1673030), not as spellings.
    return f"{float(stamp):.6f}"


def relation_errors(poses: dict[str, F64], rel: Relations) -> tuple[F64, F64]:
    """Per-relation translational (m) and absolute rotational (rad) errors.

    Raises ``KeyError`` naming the first relation time stamp without an estimated pose.
    """
    by_key = {_key(k): v for k, v in poses.items()}
    try:
        x1 = np.array([by_key[_key(t)] for t in rel.t1]).reshape(-1, 3)
        x2 = np.array([by_key[_key(t)] for t in rel.t2]).reshape(-1, 3)
    except KeyError as exc:
        raise KeyError(f"no estimated pose for relation time stamp {exc.args[0]}") from None
    err = between(rel.delta, between(x1, x2))
    return np.hypot(err[:, 0], err[:, 1]), np.abs(err[:, 2])


def evaluate(poses: dict[str, F64], rel: Relations) -> Metric:
    if not rel.t1:
        raise ValueError("relations must not be empty")
    t, r = relation_errors(poses, rel)
    rd = np.degrees(r)
    return Metric(float(t.mean()), float(t.std()), float(rd.mean()), float(rd.std()), int(t.size))
