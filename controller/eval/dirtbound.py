"""The least dirt a cleaning with a given amount of head time could leave.

The simulated cleaning head picks up ``1 - exp(-t / tau)`` of the dirt on floor it has spent
``t`` seconds over (controller.sim.dirt).  A fleet's robots spend a known number of
robot-seconds with their motors on, so the floor has received at most
``HEAD_AREA_M2 x robot-seconds`` of head time (m² s), however it was spread.  Spreading it
optimally over 0.4 m cells -- each cell cleaned evenly, which is what a planner that knows
its dirt per cell (the paper's dwell table, cleanfleet's planner) can aim for -- gives the
least dirt any such plan could leave:

    minimise  sum_k D_k exp(-t_k / tau)   subject to   sum_k A_k t_k = H,  t_k >= 0,

with D_k the cell's dirt and A_k its cleanable area.  The optimum is water-filling on the
dirt density: ``t_k = tau * ln(rho_k / level)`` where the density ``rho_k = D_k / A_k`` is
above the level, 0 elsewhere.  No travel, no turns, no overlap are charged, so the bound is
generous: a real run leaves more.  Its inverse, :func:`head_time_for`, says how much head
time a target such as "2 % left" needs at the least.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from controller.sim.dirt import MAIN_HEAD_DEPTH_M, MAIN_HEAD_WIDTH_M, SIDE_BRUSH_RADIUS_M

F64 = npt.NDArray[np.float64]

#: Floor under the main head plus the side brush's disc: the most floor one robot can work on
#: at once (counting the side brush as a full head makes the bound lower, so still a bound).
HEAD_AREA_M2 = MAIN_HEAD_WIDTH_M * MAIN_HEAD_DEPTH_M + math.pi * SIDE_BRUSH_RADIUS_M**2


def _check(dirt: F64, area: F64, tau_s: float) -> tuple[F64, F64, float]:
    d = np.asarray(dirt, dtype=np.float64).ravel()
    a = np.asarray(area, dtype=np.float64).ravel()
    if d.shape != a.shape:
        raise ValueError(f"dirt and area must have one value per cell, got {d.size} and {a.size}")
    if np.any(~np.isfinite(d)) or np.any(d < 0):
        raise ValueError("dirt must be finite and in [0, inf)")
    if np.any(~np.isfinite(a)) or np.any(a < 0):
        raise ValueError("area must be finite and in [0, inf) m²")
    if not (math.isfinite(tau_s) and tau_s > 0):
        raise ValueError(f"tau_s must be in (0, inf) s, got {tau_s!r}")
    return d, a, float(d.sum())


def least_remaining(dirt: F64, area: F64, tau_s: float, head_m2s: float) -> float:
    """The least fraction of the total dirt any even-per-cell spreading of ``head_m2s`` m² s
    of head time could leave (``dirt`` per cell, ``area`` its cleanable floor in m²)."""
    d, a, total = _check(dirt, area, tau_s)
    if not (math.isfinite(head_m2s) and head_m2s >= 0):
        raise ValueError(f"head_m2s must be in [0, inf) m² s, got {head_m2s!r}")
    if total == 0:
        return 0.0
    ok = (a > 0) & (d > 0)
    if not ok.any() or head_m2s == 0:
        return 1.0
    # Only cells with dirt on cleanable floor get time; the rest stays where it is.
    dk, ak = d[ok], a[ok]
    dens = np.log(dk) - np.log(ak)

    def seconds(level: float) -> F64:
        """Head time per cell at a water level (log density)."""
        out: F64 = np.maximum(0.0, tau_s * (dens - level))
        return out

    # The level lies between the top density (no time used) and far below the lowest one.
    hi = float(dens.max())
    lo = float(dens.min()) - head_m2s / (tau_s * float(ak.sum())) - 1.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if float((ak * seconds(mid)).sum()) > head_m2s:
            lo = mid
        else:
            hi = mid
    left = float((dk * np.exp(-seconds(hi) / tau_s)).sum()) + float(d[~ok].sum())
    return left / total


def head_time_for(dirt: F64, area: F64, tau_s: float, fraction: float) -> float:
    """The least head time (m² s) that could leave ``fraction`` of the dirt; inf when dirt on
    floor no head reaches is more than that already."""
    d, a, total = _check(dirt, area, tau_s)
    if not (math.isfinite(fraction) and 0 < fraction <= 1):
        raise ValueError(f"fraction must be in (0, 1], got {fraction!r}")
    if total == 0 or least_remaining(d, a, tau_s, 0.0) <= fraction:
        return 0.0
    unreachable = float(d[a <= 0].sum()) / total
    if unreachable >= fraction:
        return math.inf
    lo, hi = 0.0, 1.0
    while least_remaining(d, a, tau_s, hi) > fraction:
        hi *= 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if least_remaining(d, a, tau_s, mid) > fraction:
            lo = mid
        else:
            hi = mid
    return hi


def single_pass_remaining(
    dirt: F64,
    area: F64,
    tau_s: float,
    dwell_s: F64,
    *,
    cell_m: float,
    speed_m_s: float,
    head_depth_m: float = MAIN_HEAD_DEPTH_M,
) -> float:
    """The fraction of the dirt a dwell plan leaves when driven perfectly: every cleanable
    point of every cell passes once under the head at ``speed_m_s``, the cell's dwell spread
    evenly over its ``cell_m`` (the slow pass the controller drives), so each point spends
    ``head_depth / speed + head_depth * dwell / cell_m`` seconds under the head.

    A model of the plan, not a bound on a run: a real run's gaps and wall margins leave more,
    its overlaps, turns in place and side brush remove more.  It says what a dwell table can
    do at all: the paper's leaves its class-0 cells (no dwell) a single pass's share."""
    d, a, total = _check(dirt, area, tau_s)
    w = np.asarray(dwell_s, dtype=np.float64).ravel()
    if w.shape != d.shape:
        raise ValueError(f"dwell_s must have one value per cell ({d.size}), got {w.size}")
    if np.any(~np.isfinite(w)) or np.any(w < 0):
        raise ValueError("dwell_s must be finite and in [0, inf) s")
    for name, v in (("cell_m", cell_m), ("speed_m_s", speed_m_s), ("head_depth_m", head_depth_m)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be in (0, inf), got {v!r}")
    if total == 0:
        return 0.0
    t = head_depth_m / speed_m_s + head_depth_m * w / cell_m
    ok = a > 0
    left = float((d[ok] * np.exp(-t[ok] / tau_s)).sum()) + float(d[~ok].sum())
    return left / total
