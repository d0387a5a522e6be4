"""Scores a finished sim run's localization error and map error against the world's ground
truth.

Ground truth from the simulator (poses, laser stamp origins) is read here, after the fact;
the controller never sees it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from scipy import ndimage

if TYPE_CHECKING:
    from controller.fleet.fleet import Fleet
    from controller.sim.world import World

F64 = npt.NDArray[np.float64]


def read_truth(path: str | Path) -> list[dict[str, Any]]:
    """The simulator's JSON-lines side file (a torn last line is skipped)."""
    out = []
    for line in Path(path).read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _truth_tracks(truth: Sequence[Mapping[str, Any]]) -> dict[str, F64]:
    """Per robot an (n, 4) array of t, x, y, theta from the truth lines."""
    rows: dict[str, list[list[float]]] = {}
    for line in truth:
        for r in line.get("robots", []):
            rows.setdefault(r["name"], []).append([float(line["t"]), *map(float, r["pose"])])
    return {k: np.array(v) for k, v in rows.items()}


def localization_errors(trace: F64, track: F64, offset: float) -> F64:
    """Position error (m) of each matched pose against the truth interpolated at t + offset."""
    if len(trace) == 0 or len(track) < 2:
        return np.zeros(0)
    t = trace[:, 0] + offset
    ok = (t >= track[0, 0]) & (t <= track[-1, 0])
    if not ok.any():
        return np.zeros(0)
    tx = np.interp(t[ok], track[:, 0], track[:, 1])
    ty = np.interp(t[ok], track[:, 0], track[:, 2])
    err: F64 = np.hypot(trace[ok, 1] - tx, trace[ok, 2] - ty)
    return err


def align_offset(
    traces: Mapping[str, F64],
    tracks: Mapping[str, F64],
    guess: float,
    span: float = 1.0,
    step: float = 0.01,
) -> float:
    """The clock offset (truth time − controller time) that best explains the matched poses.

    Two processes keep two clocks; the controller learns their offset to within the truth
    file's period at start-up, and this search over ``guess ± span`` pins it down.
    """
    best, best_err = guess, math.inf
    for off in np.arange(guess - span, guess + span + step / 2, step):
        errs = [
            localization_errors(traces[n], tracks[n], float(off)) for n in traces if n in tracks
        ]
        allerr = np.concatenate(errs) if errs else np.zeros(0)
        if allerr.size == 0:
            continue
        rmse = float(np.sqrt(np.mean(allerr**2)))
        if rmse < best_err:
            best, best_err = float(off), rmse
    return best


def laser_origins(
    truth: Sequence[Mapping[str, Any]],
) -> dict[str, list[tuple[float, float, float]]]:
    """Per robot, each laser time-stamp origin the truth lines report (world s), with the
    first and last world time it was reported at: ``(origin, t_first, t_last)``."""
    out: dict[str, list[tuple[float, float, float]]] = {}
    for line in truth:
        t = float(line["t"])
        for r in line.get("robots", []):
            o = r.get("laser_timer_origin_s")
            if o is None:
                continue
            spans = out.setdefault(r["name"], [])
            if spans and spans[-1][0] == float(o):
                spans[-1] = (spans[-1][0], spans[-1][1], t)
            else:
                spans.append((float(o), t, t))
    return out


def world_times(
    trace: F64, origins: Sequence[tuple[float, float, float]], clock_offset: float | None = None
) -> F64:
    """The world time of each matched pose of a trace (t, x, y, theta, laser t), through
    its scan's laser stamp: stamp + the origin in force then (a laser counts from its last
    reset).  NaN where the scan had no stamp, or no origin explains it.

    After a reset the stamps start again from zero, so one stamp may fit two origins; the
    controller's own clock (``t + clock_offset``, right to within the world's lag) picks the
    nearer.  Without it the first origin that fits wins."""
    lt = trace[:, 4]
    world = np.full(lt.shape, np.nan)
    best = np.full(lt.shape, np.inf)
    approx = None if clock_offset is None else trace[:, 0] + clock_offset
    for k, (o, t0, _) in enumerate(origins):
        t_next = origins[k + 1][1] if k + 1 < len(origins) else math.inf
        w = lt + o
        fits = (w >= t0 - _ORIGIN_SLACK_S) & (w < t_next)
        if approx is None:
            take = fits & np.isnan(world)
        else:
            miss = np.abs(w - approx)
            take = fits & (miss < best)
            best[take] = miss[take]
        world[take] = w[take]
    return world


def _laser_trace(
    trace: F64, origins: Sequence[tuple[float, float, float]], clock_offset: float | None
) -> F64:
    """The trace's rows on the world's clock (see :func:`world_times`), unexplained dropped."""
    world = world_times(trace, origins, clock_offset)
    keep = np.isfinite(world)
    out: F64 = np.column_stack((world[keep], trace[keep][:, 1:4]))
    return out


# A laser's reset is seen in the next truth line: this much before its first sighting counts.
_ORIGIN_SLACK_S = 2.0


def localization_scores(
    traces: Mapping[str, F64],
    tracks: Mapping[str, F64],
    clock_offset: float | None,
    origins: Mapping[str, Sequence[tuple[float, float, float]]] | None = None,
) -> tuple[dict[str, F64], dict[str, F64], float | None]:
    """Per robot the position error of every matched pose against the truth: on the laser's
    clock (when the truth says where its stamps count from), and on the controller's clock
    aligned by :func:`align_offset`.

    A simulated laser counts the world's time from its last reset, which the world reports,
    so the first needs no alignment between the two processes and stays right when the world
    falls behind its schedule for a while; one offset for the whole run cannot follow that,
    and a moving robot could then look off while it is not.  (In this session's runs the two
    agreed within 0.2 cm, bad runs included.)  Returns (laser errors, host errors, offset).
    """
    origins = origins or {}
    laser = {
        n: localization_errors(_laser_trace(traces[n], origins[n], clock_offset), tracks[n], 0.0)
        for n in traces
        if n in tracks and origins.get(n)
    }
    host: dict[str, F64] = {}
    offset = None
    if clock_offset is not None:
        offset = align_offset(traces, tracks, clock_offset)
        host = {n: localization_errors(traces[n], tracks[n], offset) for n in traces if n in tracks}
    return laser, host, offset


def _rmse(err: F64 | None) -> float | None:
    return float(np.sqrt(np.mean(err**2))) if err is not None and err.size else None


def map_error(
    occ: npt.NDArray[np.int8],
    resolution: float,
    origin: Sequence[float],
    world: World,
    pivot: Sequence[float] = (0.0, 0.0),
) -> dict[str, Any]:
    """How far the fleet's map is from the world: for every occupied map pixel (``occ`` row 0
    at the bottom, 100 = occupied), the distance from its centre to the nearest solid cell of
    the world, and the rigid turn and shift that fit it best.  A map off the world shows here
    (the ones seen so far were turned as a whole by 1-2 degrees), and every robot localized
    against it inherits the error, however well it matches its scans."""
    truth_free = ~world.occupied
    dist = ndimage.distance_transform_edt(truth_free) * world.resolution
    rr, cc = np.nonzero(occ == 100)
    x = origin[0] + (cc + 0.5) * resolution
    y = origin[1] + (rr + 0.5) * resolution
    gx, gy = world.origin
    ti = np.floor((y - gy) / world.resolution).astype(np.intp)
    tj = np.floor((x - gx) / world.resolution).astype(np.intp)
    inside = (ti >= 0) & (ti < dist.shape[0]) & (tj >= 0) & (tj < dist.shape[1])
    e = dist[ti[inside], tj[inside]]
    if not e.size:
        return {"occupied_px": 0}
    rot, shift, residual = _rigid_fit(np.column_stack((x, y)), dist, world, pivot)
    return {
        "occupied_px": int(e.size),
        "outside_world_px": int((~inside).sum()),
        "mean_m": float(e.mean()),
        "p90_m": float(np.percentile(e, 90)),
        "over_10cm_frac": float((e > 0.10).mean()),
        # The rotation (about ``pivot``) and shift that lay the map best onto the world, and
        # the mean distance left: a map that is only turned as a whole leaves what a good
        # one does (~2.3 cm here), a bent one more.
        "rigid_fit": {
            "rotation_deg": float(np.degrees(rot)),
            "shift_m": [float(shift[0]), float(shift[1])],
            "mean_after_m": residual,
        },
    }


def _rigid_fit(
    pts: F64, dist: F64, world: World, pivot: Sequence[float]
) -> tuple[float, F64, float]:
    """Least mean (capped) distance of ``pts`` to the world's walls over a rotation about
    ``pivot`` and a shift: Nelder-Mead from a few starting turns.  Returns the turn (rad),
    the shift (m) and the mean distance left (uncapped, to read like ``mean_m``)."""
    from scipy import optimize

    gx, gy = world.origin
    c = np.asarray(pivot[:2], dtype=np.float64)

    def near(p: F64) -> F64:
        th, tx, ty = (float(v) for v in p)
        co, si = math.cos(th), math.sin(th)
        d = pts - c
        qx = c[0] + co * d[:, 0] - si * d[:, 1] + tx
        qy = c[1] + si * d[:, 0] + co * d[:, 1] + ty
        ij = np.vstack(((qy - gy) / world.resolution - 0.5, (qx - gx) / world.resolution - 0.5))
        out: F64 = ndimage.map_coordinates(dist, ij, order=1, mode="nearest")
        return out

    def cost(p: F64) -> float:
        return float(np.mean(np.minimum(near(p), _FIT_CAP_M)))

    best: Any = None
    for start in np.radians([-3.0, -1.5, 0.0, 1.5, 3.0]):
        r = optimize.minimize(
            cost, np.array([start, 0.0, 0.0]), method="Nelder-Mead",
            options={"xatol": 1e-4, "fatol": 1e-6},
        )  # fmt: skip
        if best is None or r.fun < best.fun:
            best = r
    th, tx, ty = (float(v) for v in best.x)
    return th, np.array([tx, ty]), float(np.mean(near(best.x)))


# Walls farther than this from the map's count as this far in the fit (outliers: furniture
# the world has and the map does not, or the reverse).
_FIT_CAP_M = 0.3


def _truth_at(truth: Sequence[Mapping[str, Any]], t: float) -> Mapping[str, Any] | None:
    if not truth:
        return None
    ts = np.array([float(x["t"]) for x in truth])
    return truth[int(np.argmin(np.abs(ts - t)))]


def _traces(fleet: Fleet) -> dict[str, F64]:
    return {
        u.name: np.array(u.tracker.trace, dtype=np.float64).reshape(-1, 5)
        for u in fleet.units.values()
    }
