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
  A fine cell whose centre lies under it spends ``0.20 m / v`` seconds there at speed ``v``.
* The *side brush* turns at ``SIDE_BRUSH_HUB_M`` (front right, 0.12 m ahead, 0.12 m right)
  with bristles of ``SIDE_BRUSH_RADIUS_M`` (0.085 m): it flicks debris from its disc (along a
  wall, the band its disc touches) into the head's path, widening the swath on the right to
  about 0.36 m.  What it flicks is counted as picked at once (the head sweeps it up a moment
  later), which keeps the ledger exact.

Two head models (:class:`HeadKind`), both stepping every cell under the footprint by the
seconds ``dt`` it spent there, scaled by the motors' efficiency ``eff``:

* ``legacy``: one pool, first-order pick-up ``eff * (1 - exp(-dt / tau))`` with the world
  file's ``pickup_tau_s``; the side brush's cells get the head's fraction times its duty.
* ``calibrated`` (the default): two pools per cell, in a share set by the floor type
  (:class:`FloorHead`, ``hard`` or ``carpet``): *loose* dirt the brush takes with a short time
  constant, so one pass takes nearly all of it and the take falls off only gently with speed,
  and *embedded* dirt (crevices, texture, carpet pile) it takes with a long one.  The side
  brush sweeps only the loose pool (its bristles skim the surface).  The parameters and the
  published figures they rest on are in docs/physics.md.

:func:`footprint_cells` lists the cells under the footprint for a pose relative to the grid;
the simulated body caches them by quantized sub-cell position and heading.  Each cell also
counts the head's *passes* over it (:attr:`DirtField.passes`), for reports of where the dirt
is left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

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


class HeadKind(Enum):
    """Which pick-up model the simulated head follows (module docstring)."""

    LEGACY = "legacy"
    CALIBRATED = "calibrated"


class FloorKind(Enum):
    """A floor type of the world file's ``"floor"`` key."""

    HARD = "hard"
    CARPET = "carpet"


@dataclass(frozen=True)
class FloorHead:
    """The calibrated head on one floor type.

    ``loose_share`` of every deposit is loose, the rest embedded; the head takes each pool
    first-order with its time constant (``tau_loose_s``, ``tau_embedded_s``) over the seconds a
    cell spends under it.  docs/physics.md gives the figures each value rests on."""

    loose_share: float
    tau_loose_s: float
    tau_embedded_s: float

    def __post_init__(self) -> None:
        if not 0.0 <= self.loose_share <= 1.0:
            raise ValueError(f"loose_share must be in 0..1, got {self.loose_share!r}")
        for name in ("tau_loose_s", "tau_embedded_s"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number of seconds > 0, got {v!r}")

    def pass_fraction(self, speed_m_s: float, passes: int = 1) -> float:
        """Fraction of a fresh deposit that ``passes`` straight passes of the head at
        ``speed_m_s`` pick up (the figure the calibration test measures)."""
        if not speed_m_s > 0:
            raise ValueError(f"speed_m_s must be > 0, got {speed_m_s!r}")
        t = passes * MAIN_HEAD_DEPTH_M / speed_m_s
        loose = 1.0 - math.exp(-t / self.tau_loose_s)
        embedded = 1.0 - math.exp(-t / self.tau_embedded_s)
        return self.loose_share * loose + (1.0 - self.loose_share) * embedded


# The calibration (docs/physics.md): on a hard floor one pass at 0.2-0.5 m/s takes 89-91 %
# and five take 93 %, near CNET's 93 % of sand on hardwood over whole runs; on carpet one pass
# takes 46 % and five 51 %, near Which?'s best robot (about half of the embedded carpet dust).
FLOOR_HEADS: dict[FloorKind, FloorHead] = {
    FloorKind.HARD: FloorHead(loose_share=0.90, tau_loose_s=0.10, tau_embedded_s=8.0),
    FloorKind.CARPET: FloorHead(loose_share=0.45, tau_loose_s=0.15, tau_embedded_s=30.0),
}
FLOOR_ORDER = (FloorKind.HARD, FloorKind.CARPET)  # index of a floor kind in a floor grid


@dataclass(frozen=True)
class HeadModel:
    """The head's model: its kind, and for ``calibrated`` the parameters per floor type."""

    kind: HeadKind = HeadKind.CALIBRATED
    floors: tuple[FloorHead, ...] = tuple(FLOOR_HEADS[k] for k in FLOOR_ORDER)

    def __post_init__(self) -> None:
        if len(self.floors) != len(FLOOR_ORDER):
            raise ValueError(f"floors must give one FloorHead per {[k.value for k in FLOOR_ORDER]}")

    def embedded_share(self, floor_index: npt.NDArray[np.int8]) -> FloatGrid:
        """Per cell, the share of a deposit that is embedded (0 everywhere for ``legacy``)."""
        if self.kind is HeadKind.LEGACY:
            return np.zeros(floor_index.shape)
        shares = np.array([1.0 - f.loose_share for f in self.floors])
        out: FloatGrid = shares[floor_index]
        return out


@dataclass
class DirtField:
    """True dirt on the fine grid: ``rate`` (units/s per cell) and ``amount`` (units).

    ``embedded`` is the part of ``amount`` in the embedded pool (never more than ``amount``;
    zero under the legacy head), ``floor`` the floor type per cell as an index into
    :data:`FLOOR_ORDER`, ``passes`` how often the head has passed over each cell since
    :meth:`restart_passes`."""

    rate: FloatGrid
    head: HeadModel = field(default_factory=HeadModel)
    floor: npt.NDArray[np.int8] | None = None
    amount: FloatGrid = field(init=False)
    embedded: FloatGrid = field(init=False)
    passes: npt.NDArray[np.int32] = field(init=False)
    deposited: float = 0.0
    picked: float = 0.0

    def __post_init__(self) -> None:
        if self.rate.ndim != 2:
            raise ValueError(f"rate must be a 2-D grid, got shape {self.rate.shape}")
        if not np.all(np.isfinite(self.rate)) or np.any(self.rate < 0):
            raise ValueError("rate must be finite and >= 0 in every cell")
        if self.floor is None:
            self.floor = np.zeros(self.rate.shape, dtype=np.int8)
        if self.floor.shape != self.rate.shape:
            raise ValueError(f"floor grid {self.floor.shape} must match rate {self.rate.shape}")
        if self.floor.size and not (
            int(self.floor.min()) >= 0 and int(self.floor.max()) < len(FLOOR_ORDER)
        ):
            raise ValueError(f"floor must index {[k.value for k in FLOOR_ORDER]}")
        self.amount = np.zeros_like(self.rate)
        self.embedded = np.zeros_like(self.rate)
        self.passes = np.zeros(self.rate.shape, dtype=np.int32)
        self._flat = self.amount.reshape(-1)  # a view: writes land in amount
        self._emb_flat = self.embedded.reshape(-1)
        self._floor_flat = self.floor.reshape(-1)
        self._passes_flat = self.passes.reshape(-1)
        self._embed_share = self.head.embedded_share(self.floor)
        kinds = np.unique(self.floor)
        # One floor type (the usual world): scalar fractions, no per-cell lookup per tick.
        self._one_floor = int(kinds[0]) if kinds.size == 1 else None
        self._fractions: dict[tuple[float, float], tuple[FloatGrid, FloatGrid]] = {}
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
        self._add_at(self._active, n)
        total = float(n.sum())
        self.deposited += total
        return total

    def add(self, mask: npt.NDArray[np.bool_], units: float) -> float:
        """Lay ``units`` on every cell of ``mask`` (split into the pools by the floor), as a
        deposit: for test strips and hand-made worlds.  Returns the units laid."""
        if not (units >= 0 and math.isfinite(units)):
            raise ValueError(f"units must be finite and >= 0, got {units!r}")
        if mask.shape != self.amount.shape:
            raise ValueError(f"mask {mask.shape} must match the grid {self.amount.shape}")
        cells = np.flatnonzero(mask)
        n = np.full(cells.size, float(units))
        self._add_at(cells, n)
        total = float(n.sum())
        self.deposited += total
        return total

    def _add_at(self, cells: npt.NDArray[np.intp], n: FloatGrid) -> None:
        self._flat[cells] += n
        if self.head.kind is HeadKind.CALIBRATED:
            self._emb_flat[cells] += n * self._embed_share.ravel()[cells]

    def restart_passes(self) -> None:
        """Count the head's passes afresh from now (a new cleaning after a deposit)."""
        self.passes[:] = 0

    def note_passes(self, cells: npt.NDArray[np.intp]) -> None:
        """One more pass over each of these distinct flat cells."""
        self._passes_flat[cells] += 1

    def pick(
        self, rows: npt.NDArray[np.intp], cols: npt.NDArray[np.intp], fraction: float
    ) -> float:
        """Remove ``fraction`` (0..1) of the dirt in the given (distinct) cells, from both
        pools alike; returns units."""
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"fraction must be in 0..1, got {fraction!r}")
        if rows.size == 0 or fraction == 0.0:
            return 0.0
        here = self.amount[rows, cols]
        taken = here * fraction
        self.amount[rows, cols] = here - taken
        self.embedded[rows, cols] = np.minimum(self.embedded[rows, cols], here) * (1 - fraction)
        total = float(taken.sum())
        self.picked += total
        return total

    def pick_flat(self, cells: list[int], fraction: float) -> float:
        """:meth:`pick` for a few distinct cells given as flat indices (scalar fast path)."""
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"fraction must be in 0..1, got {fraction!r}")
        flat, emb = self._flat, self._emb_flat
        total = 0.0
        for k in cells:
            here = float(flat[k])
            if here > 0.0:
                taken = here * fraction
                flat[k] = here - taken
                emb[k] = min(float(emb[k]), here) * (1.0 - fraction)
                total += taken
        self.picked += total
        return total

    def pick_at(self, cells: npt.NDArray[np.intp], fraction: float) -> float:
        """:meth:`pick_flat` for distinct flat indices as an array: a few numpy calls instead
        of a Python step per cell (the legacy head calls it every tick, and leaves the
        embedded pool empty, so only the calibrated field keeps it in step here)."""
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"fraction must be in 0..1, got {fraction!r}")
        flat = self._flat
        here = flat[cells]
        taken = here * fraction
        flat[cells] = here - taken
        if self.head.kind is HeadKind.CALIBRATED:
            emb = self._emb_flat
            emb[cells] = np.minimum(emb[cells], here) * (1.0 - fraction)
        total = float(np.add.reduce(taken))
        self.picked += total
        return total

    def _step_fractions(self, dt: float, eff: float) -> tuple[FloatGrid, FloatGrid]:
        """Per floor type, the loose and embedded fractions one ``dt`` under the head takes."""
        key = (dt, eff)
        got = self._fractions.get(key)
        if got is None:
            fl = self.head.floors
            loose = np.array([eff * -math.expm1(-dt / f.tau_loose_s) for f in fl])
            embedded = np.array([eff * -math.expm1(-dt / f.tau_embedded_s) for f in fl])
            got = (loose, embedded)
            if len(self._fractions) < 64:  # a tick's dt and a few motor settings
                self._fractions[key] = got
        return got

    def pick_two_pool(
        self,
        head: npt.NDArray[np.intp],
        side: npt.NDArray[np.intp],
        dt: float,
        eff: float,
        side_duty: float,
    ) -> float:
        """The calibrated head's take over ``dt`` seconds: both pools of the (distinct) flat
        ``head`` cells, the loose pool of the ``side`` brush's cells at ``side_duty`` (0..1).
        Returns the units picked."""
        if not (dt >= 0 and 0.0 <= eff <= 1.0 and 0.0 <= side_duty <= 1.0):
            raise ValueError(f"need dt >= 0 and eff, side_duty in 0..1, got {dt, eff, side_duty}")
        f_loose, f_emb = self._step_fractions(dt, eff)
        flat, emb_flat = self._flat, self._emb_flat
        one = self._one_floor
        here = flat[head]
        emb = np.minimum(emb_flat[head], here)
        if one is not None:
            fl: float | FloatGrid = float(f_loose[one])
            fe: float | FloatGrid = float(f_emb[one])
        else:
            kinds = self._floor_flat[head]
            fl, fe = f_loose[kinds], f_emb[kinds]
        t_emb = emb * fe
        taken = (here - emb) * fl + t_emb
        flat[head] = here - taken
        emb_flat[head] = emb - t_emb
        total = float(np.add.reduce(taken))
        if side.size and side_duty > 0.0:
            here = flat[side]
            emb = np.minimum(emb_flat[side], here)
            if one is not None:
                fs: float | FloatGrid = float(f_loose[one]) * side_duty
            else:
                fs = f_loose[self._floor_flat[side]] * side_duty
            taken = (here - emb) * fs
            flat[side] = here - taken
            emb_flat[side] = emb
            total += float(np.add.reduce(taken))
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
