"""Simulates the world's dirt with a true rate per cell, Poisson deposits and pick-up.

Units.  One *dirt unit* is the amount of dirt whose pick-up makes the Create 2's dirt-detect
sensor (packet 15) count once on average.  World files give rates in units per 0.4 m x 0.4 m
cell (the paper's cell) per cleaning cycle, so a world whose hot spots say ``60`` leaves about
60 counts in a 0.4 m cell between cleanings, the range of the paper's dwell table (0-65+).
Internally the field lives on the world's fine grid (5 cm), each fine cell holding its share.

Dirt arrives as a Poisson process (an integer number of units per cell and interval) and
leaves only through the vacuum, so ``deposited == picked + remaining`` holds at all times.

Pick-up (a Roomba 600 / Create 2 cleaning head), in the robot frame (x forward, y left, origin
at the wheel axle's centre):

* The *main head* -- bristle brush, beater brush and the vacuum slot behind them -- is a
  rectangle ``MAIN_HEAD_WIDTH_M`` (0.30 m) wide and ``MAIN_HEAD_DEPTH_M`` (0.20 m) deep,
  centred on the axle (x in ``MAIN_HEAD_X_M``), under the robot between the drive wheels.
* The *side brush* turns at ``SIDE_BRUSH_HUB_M`` (front right, 0.12 m ahead, 0.12 m right)
  with bristles of ``SIDE_BRUSH_RADIUS_M`` (0.085 m): it flicks debris from its disc into the
  head's path, widening the swath on the right to about 0.36 m.  What it flicks is counted as
  picked at once (the head sweeps it up a moment later), which keeps the ledger exact.
* Every fine cell whose centre lies under the footprint loses ``pickup_fraction(dt, tau,
  eff)`` = ``eff * (1 - exp(-dt / tau))`` of its dirt per step: a first-order pick-up with
  time constant ``tau`` (the world file's ``pickup_tau_s``, a few tenths of a second) and the
  motors' efficiency ``eff``.  A cell passes under the 0.2 m-deep head in 0.8 s at 0.25 m/s,
  so one pass removes ``1 - exp(-0.8 / tau)`` (80 % at tau = 0.5 s, 93 % at 0.3 s); dwelling
  or passing again removes more, but never all of it -- what the paper's dwell table needs.
  Side-brush cells get the head's fraction times the side brush's duty.

:func:`footprint_cells` lists the cells under the footprint for a pose relative to the grid;
the simulated body caches them by quantized sub-cell position and heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatGrid = npt.NDArray[np.float64]

PAPER_CELL_M = 0.4
MAIN_HEAD_WIDTH_M = 0.30
MAIN_HEAD_DEPTH_M = 0.20
MAIN_HEAD_X_M = (-0.5 * MAIN_HEAD_DEPTH_M, 0.5 * MAIN_HEAD_DEPTH_M)
SIDE_BRUSH_HUB_M = (0.12, -0.12)
SIDE_BRUSH_RADIUS_M = 0.085
# Farthest footprint point from the axle: bounds the cells worth testing.
FOOTPRINT_REACH_M = max(
    math.hypot(MAIN_HEAD_X_M[1], 0.5 * MAIN_HEAD_WIDTH_M),
    math.hypot(*SIDE_BRUSH_HUB_M) + SIDE_BRUSH_RADIUS_M,
)


@dataclass
class DirtField:
    """True dirt on the fine grid: ``rate`` (units/s per cell) and ``amount`` (units)."""

    rate: FloatGrid
    amount: FloatGrid = field(init=False)
    deposited: float = 0.0
    picked: float = 0.0

    def __post_init__(self) -> None:
        if self.rate.ndim != 2:
            raise ValueError(f"rate must be a 2-D grid, got shape {self.rate.shape}")
        if not np.all(np.isfinite(self.rate)) or np.any(self.rate < 0):
            raise ValueError("rate must be finite and >= 0 in every cell")
        self.amount = np.zeros_like(self.rate)
        self._flat = self.amount.reshape(-1)  # a view: writes land in amount
        self._index_rate()

    def _index_rate(self) -> None:
        # The cells that can get dirt, for the rate array now bound; rebinding ``rate`` (the
        # experiment freezes deposits so) re-indexes at the next deposit.
        self._rate_seen = self.rate
        self._active = np.flatnonzero(self.rate > 0)

    @property
    def remaining(self) -> float:
        return float(self.amount.sum())

    def deposit(self, dt: float, rng: np.random.Generator) -> float:
        """Let ``dt`` seconds of dirt fall (Poisson per cell); returns the units deposited."""
        if not dt >= 0:
            raise ValueError(f"dt must be >= 0 s, got {dt!r}")
        if self.rate is not self._rate_seen:
            self._index_rate()
        if dt == 0 or self._active.size == 0:
            return 0.0
        n = rng.poisson(self.rate.ravel()[self._active] * dt).astype(np.float64)
        self.amount.ravel()[self._active] += n
        total = float(n.sum())
        self.deposited += total
        return total

    def pick(
        self, rows: npt.NDArray[np.intp], cols: npt.NDArray[np.intp], fraction: float
    ) -> float:
        """Remove ``fraction`` (0..1) of the dirt in the given (distinct) cells; returns units."""
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"fraction must be in 0..1, got {fraction!r}")
        if rows.size == 0 or fraction == 0.0:
            return 0.0
        here = self.amount[rows, cols]
        taken = here * fraction
        self.amount[rows, cols] = here - taken
        total = float(taken.sum())
        self.picked += total
        return total

    def pick_flat(self, cells: list[int], fraction: float) -> float:
        """:meth:`pick` for a few distinct cells given as flat indices (scalar fast path)."""
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"fraction must be in 0..1, got {fraction!r}")
        flat = self._flat
        total = 0.0
        for k in cells:
            here = float(flat[k])
            if here > 0.0:
                taken = here * fraction
                flat[k] = here - taken
                total += taken
        self.picked += total
        return total

    def pick_at(self, cells: npt.NDArray[np.intp], fraction: float) -> float:
        """:meth:`pick_flat` for distinct flat indices as an array: a few numpy calls instead
        of a Python step per cell (the simulated vacuum calls it every tick)."""
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"fraction must be in 0..1, got {fraction!r}")
        flat = self._flat
        here = flat[cells]
        taken = here * fraction
        flat[cells] = here - taken
        total = float(np.add.reduce(taken))
        self.picked += total
        return total


def block_sum(grid: FloatGrid, factor: int) -> FloatGrid:
    """Sums over ``factor x factor`` blocks from the lower-left corner (e.g. 8 for 0.4 m cells on
    a 5 cm grid); partial blocks at the top/right edge are summed as they are."""
    if factor < 1:
        raise ValueError(f"factor must be >= 1, got {factor!r}")
    rows, cols = grid.shape
    R, C = math.ceil(rows / factor), math.ceil(cols / factor)
    padded = np.zeros((R * factor, C * factor))
    padded[:rows, :cols] = grid
    out: FloatGrid = padded.reshape(R, factor, C, factor).sum(axis=(1, 3))
    return out


def pickup_fraction(dt: float, tau_s: float, efficiency: float) -> float:
    """Fraction of the dirt under the inlet removed in ``dt`` seconds.

    First-order pick-up with time constant ``tau_s``: dwelling longer or passing again
    removes more, but never all of it in one pass, which is what the dwell table needs.
    """
    if not dt >= 0:
        raise ValueError(f"dt must be >= 0 s, got {dt!r}")
    if not tau_s > 0:
        raise ValueError(f"tau_s must be > 0 s, got {tau_s!r}")
    if not 0.0 <= efficiency <= 1.0:
        raise ValueError(f"efficiency must be in 0..1, got {efficiency!r}")
    return efficiency * (1.0 - math.exp(-dt / tau_s))


def footprint_cells(
    fx: float, fy: float, theta: float, resolution: float
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Cells under the main head and (not already under it) the side brush's disc.

    ``fx``, ``fy`` (0..1) place the robot's axle centre inside its own fine cell, ``theta`` is
    its heading (rad).  Returns ``(head_rows, head_cols, side_rows, side_cols)`` as offsets from
    the robot's cell; each cell appears once, so :meth:`DirtField.pick` may take them.
    """
    if not (0.0 <= fx <= 1.0 and 0.0 <= fy <= 1.0):
        raise ValueError(f"fx and fy must be in 0..1, got {fx!r}, {fy!r}")
    (dr, dc), head, side = footprint_masks(np.array([fx]), np.array([fy]), theta, resolution)
    return dr[head[0]], dc[head[0]], dr[side[0]], dc[side[0]]


def footprint_masks(
    fx: npt.NDArray[np.float64], fy: npt.NDArray[np.float64], theta: float, resolution: float
) -> tuple[
    tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]],
    npt.NDArray[np.bool_],
    npt.NDArray[np.bool_],
]:
    """:func:`footprint_cells` for many axle positions at one heading at once: the offset grids
    ``(dr, dc)`` (k x k) and, per position, the head and side-brush masks (n x k x k)."""
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution must be > 0 m, got {resolution!r}")
    if not math.isfinite(theta):
        raise ValueError(f"theta must be a finite angle (rad), got {theta!r}")
    reach = math.ceil(FOOTPRINT_REACH_M / resolution) + 1
    offs = np.arange(-reach, reach + 1)
    dr, dc = np.meshgrid(offs, offs, indexing="ij")
    fxs = np.asarray(fx, dtype=np.float64).reshape(-1, 1, 1)
    fys = np.asarray(fy, dtype=np.float64).reshape(-1, 1, 1)
    # The same operations in the same order for every position, so a batch gives exactly the
    # cells one position at a time would.
    dx = (dc + 0.5 - fxs) * resolution
    dy = (dr + 0.5 - fys) * resolution
    c, s = math.cos(theta), math.sin(theta)
    px = c * dx + s * dy
    py = -s * dx + c * dy
    head = (
        (px >= MAIN_HEAD_X_M[0])
        & (px <= MAIN_HEAD_X_M[1])
        & (np.abs(py) <= 0.5 * MAIN_HEAD_WIDTH_M)
    )
    hx, hy = SIDE_BRUSH_HUB_M
    side = ((px - hx) ** 2 + (py - hy) ** 2 <= SIDE_BRUSH_RADIUS_M**2) & ~head
    return (dr, dc), head, side


def rate_grid(
    shape: tuple[int, int],
    resolution: float,
    origin: tuple[float, float],
    cycle_s: float,
    background: float,
    hotspots: list[dict[str, object]],
    floor: npt.NDArray[np.bool_],
) -> FloatGrid:
    """Per-fine-cell rate (units/s) from world-file figures in units per 0.4 m cell per cycle.

    A hot spot is a ``center`` point or a ``rect`` [xmin, ymin, xmax, ymax] (a machine) with
    a ``peak`` (units per 0.4 m cell per cycle at the spot / the machine's edge) decaying as a
    Gaussian of the distance with ``sigma`` metres.  Only ``floor`` cells get dirt.
    """
    if not cycle_s > 0:
        raise ValueError(f"cycle_s must be > 0 s, got {cycle_s!r}")
    if not background >= 0:
        raise ValueError(f"background must be >= 0 units per cell per cycle, got {background!r}")
    rows, cols = shape
    xs = origin[0] + (np.arange(cols) + 0.5) * resolution
    ys = origin[1] + (np.arange(rows) + 0.5) * resolution
    X, Y = np.meshgrid(xs, ys)
    per_paper_cell = np.full(shape, float(background))
    for i, spot in enumerate(hotspots):
        peak = float(spot["peak"])  # type: ignore[arg-type]
        sigma = float(spot.get("sigma", 0.4))  # type: ignore[arg-type]
        if not peak >= 0:
            raise ValueError(f"hotspots[{i}].peak must be >= 0, got {peak!r}")
        if not sigma > 0:
            raise ValueError(f"hotspots[{i}].sigma must be > 0 m, got {sigma!r}")
        if "rect" in spot:
            x0, y0, x1, y1 = (float(v) for v in spot["rect"])  # type: ignore[attr-defined]
            dx = np.maximum(np.maximum(x0 - X, X - x1), 0.0)
            dy = np.maximum(np.maximum(y0 - Y, Y - y1), 0.0)
            d2 = dx * dx + dy * dy
        elif "center" in spot:
            cx, cy = (float(v) for v in spot["center"])  # type: ignore[attr-defined]
            d2 = (X - cx) ** 2 + (Y - cy) ** 2
        else:
            raise ValueError(f"hotspots[{i}] needs 'center' or 'rect'")
        per_paper_cell += peak * np.exp(-d2 / (2.0 * sigma * sigma))
    share = (resolution / PAPER_CELL_M) ** 2
    rate = per_paper_cell * share / cycle_s
    rate[~floor] = 0.0
    out: npt.NDArray[np.float64] = rate
    return out
