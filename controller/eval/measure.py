"""Measures coverage, dirt, the dirt bound and battery from ground truth over one arm's
timed phase.

Everything here reads the simulated world (or the OI battery packets the robots stream);
the controller under test never sees it.  Dirt during the timed phase: by default no new
dirt falls while an arm cleans (:func:`freeze_deposits`, see :mod:`controller.eval.experiment`);
with live dirt ``remaining_frac`` is relative to what was on the floor at the start plus what
fell during the phase.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.eval.dirtbound import (
    HEAD_AREA_M2,
    head_time_for,
    least_remaining,
    single_pass_remaining,
)
from controller.sim.body import FOOTPRINT
from controller.sim.cleanable import cleanable_floor
from controller.sim.dirt import PAPER_CELL_M, block_sum
from controller.sim.dirtwhere import obstacle_band, where_left
from controller.sim.inprocess import TICK_S, SimWorld
from oi.stream import Frame
from planner.dwell import DEFAULT_SPEED_M_S, PAPER_DWELL


class CoverageTracker:
    """Marks the fine cells under each robot's inlet on every world tick the vacuum runs.

    A tick only notes the pose; the footprints are marked in batches (numpy, not 35 Python
    steps per robot and tick) whenever :attr:`covered` or :attr:`coverage` is read."""

    # Poses noted between two batches: bounds the memory a long phase holds.
    BATCH = 8192

    def __init__(self, sim: SimWorld) -> None:
        self.world = sim.world
        self._bodies = sim.bodies
        self._devices = sim.devices
        self._covered = np.zeros(sim.world.shape, dtype=bool)
        self._flat = self._covered.reshape(-1)  # a view: marks land in ``_covered``
        self.cleanable = cleanable_floor(sim.world, [(b.x, b.y) for b in self._bodies])
        self._poses: list[tuple[float, float, float]] = []
        self.cleaning_ticks = 0  # robot-ticks with the motors on, for the dirt bound
        fp = np.array(FOOTPRINT, dtype=np.float64)
        self._px, self._py = fp[:, 0], fp[:, 1]

    def on_tick(self, sim: SimWorld) -> None:
        poses = self._poses
        for body, device in zip(self._bodies, self._devices, strict=True):
            act = device.actuators
            if act.vacuum <= 0 and act.main_brush == 0:
                continue
            poses.append((body.x, body.y, body.theta))
            self.cleaning_ticks += 1
        if len(poses) >= self.BATCH:
            self._mark()

    def _mark(self) -> None:
        if not self._poses:
            return
        p = np.array(self._poses, dtype=np.float64)
        self._poses = []
        w = self.world
        res, (gx, gy), ncols = w.resolution, w.origin, w.shape[1]
        x, y = p[:, 0:1], p[:, 1:2]
        c, s = np.cos(p[:, 2:3]), np.sin(p[:, 2:3])
        # The same arithmetic, in the same order, as one point at a time; int() truncates
        # toward zero as astype does.
        wx = x + c * self._px - s * self._py
        wy = y + s * self._px + c * self._py
        rows = ((wy - gy) / res).astype(np.intp)
        cols = ((wx - gx) / res).astype(np.intp)
        self._flat[(rows * ncols + cols).ravel()] = True

    @property
    def covered(self) -> npt.NDArray[np.bool_]:
        """Fine cells the inlet has passed over (padded grid, row 0 at the bottom)."""
        self._mark()
        return self._covered

    @property
    def unpassed(self) -> npt.NDArray[np.bool_]:
        """Cleanable fine cells the inlet has not passed over."""
        return self.cleanable & ~self.covered

    @property
    def cleaning_s(self) -> float:
        """Robot-seconds with the vacuum or the main brush running."""
        return self.cleaning_ticks * TICK_S

    @property
    def coverage(self) -> float:
        """Fraction of the cleanable floor the inlet has passed over."""
        n = int(self.cleanable.sum())
        return float((self.covered & self.cleanable).sum()) / n if n else 0.0


def freeze_deposits(sim: SimWorld) -> None:
    """No new dirt falls from now on (the true rates stay readable in the returned world)."""
    # Rebinding, not zeroing in place: nothing else sees a changed rate array.
    sim.world.dirt.rate = np.zeros_like(sim.world.dirt.rate)


@dataclass
class DirtLedger:
    """The world's dirt counters at the start of a phase, to report the phase's own share."""

    remaining0: float
    deposited0: float
    picked0: float
    out_of_reach0: float  # on floor no inlet can pass over (corners, under dock towers)
    cleanable: npt.NDArray[np.bool_] | None = None
    band: npt.NDArray[np.bool_] | None = None  # within 10 cm of an obstacle

    @classmethod
    def start(cls, sim: SimWorld, cleanable: npt.NDArray[np.bool_]) -> DirtLedger:
        """The counters now; the head's passes count afresh from here (the phase's own)."""
        d = sim.world.dirt
        d.restart_passes()
        return cls(
            d.remaining,
            d.deposited,
            d.picked,
            float(d.amount[~cleanable].sum()),
            cleanable,
            obstacle_band(sim.world),
        )

    def report(
        self, sim: SimWorld, unpassed: npt.NDArray[np.bool_] | None = None
    ) -> dict[str, float]:
        """The phase's dirt; with ``unpassed`` (the cleanable fine cells no inlet passed
        over) also how much of what is left lies there, which no dwell could have reached."""
        d = sim.world.dirt
        fell = d.deposited - self.deposited0
        removed = d.picked - self.picked0
        total = self.remaining0 + fell
        out = {
            "initial": self.remaining0,
            "deposited_during": fell,
            "removed": removed,
            "remaining": d.remaining,
            "remaining_frac": d.remaining / total if total > 0 else 0.0,
            "out_of_reach": self.out_of_reach0,
            "removed_frac": removed / total if total > 0 else 0.0,
        }
        if unpassed is not None:
            left = float(d.amount[unpassed].sum())
            out["remaining_unpassed"] = left
            out["remaining_unpassed_frac"] = left / total if total > 0 else 0.0
        if self.cleanable is not None and self.band is not None:
            # Where it is left by the head's own passes (controller.sim.dirtwhere).
            where = where_left(sim.world, self.cleanable, self.band, total)
            out.update({f"where_{k}": v for k, v in where.as_dict().items()})
        return out


@dataclass
class DirtBound:
    """The deposit per 0.4 m cell at the start of a phase (dirt on cleanable floor and that
    floor's area; the last entry holds the dirt no inlet reaches), for controller.eval.dirtbound."""

    dirt: npt.NDArray[np.float64]
    area_m2: npt.NDArray[np.float64]
    tau_s: float

    @classmethod
    def start(cls, sim: SimWorld, cleanable: npt.NDArray[np.bool_], tau_s: float) -> DirtBound:
        w = sim.world
        p, k = w.pad, round(PAPER_CELL_M / w.resolution)
        inner = (slice(p, w.shape[0] - p), slice(p, w.shape[1] - p))
        amount, ok = w.dirt.amount[inner], cleanable[inner]
        dirt = block_sum(np.where(ok, amount, 0.0), k).ravel()
        area = block_sum(ok.astype(np.float64), k).ravel() * w.resolution**2
        unreached = float(w.dirt.amount.sum() - dirt.sum())
        return cls(np.append(dirt, unreached), np.append(area, 0.0), tau_s)

    def report(self, cleaning_s: float, target_frac: float = 0.02) -> dict[str, float]:
        """The least dirt the phase's own cleaning robot-seconds could have left, and the
        cleaning robot-seconds ``target_frac`` left needs at the least."""
        head = HEAD_AREA_M2 * cleaning_s
        need = head_time_for(self.dirt, self.area_m2, self.tau_s, target_frac) / HEAD_AREA_M2
        # The paper's table driven perfectly, each cell's class from its true dirt: what the
        # table can do at all on this world's floor (controller.eval.dirtbound).
        table = single_pass_remaining(
            self.dirt,
            self.area_m2,
            self.tau_s,
            PAPER_DWELL.dwell_seconds(self.dirt),
            cell_m=PAPER_CELL_M,
            speed_m_s=DEFAULT_SPEED_M_S,
        )
        return {
            "cleaning_robot_s": cleaning_s,
            "least_remaining_frac": least_remaining(self.dirt, self.area_m2, self.tau_s, head),
            "target_frac": target_frac,
            "robot_s_for_target": need,
            "paper_table_pass_frac": table,
        }


@dataclass
class BatteryReading:
    """One robot's battery as its own OI packets report it (25 charge, 26 capacity)."""

    start_mah: int | None = None
    end_mah: int | None = None
    capacity_mah: int | None = None

    def observe(self, frame: Frame) -> None:
        if self.start_mah is None:
            self.start_mah = frame[25]
        self.capacity_mah = frame[26]

    def report(self, name: str, docked: bool) -> dict[str, Any]:
        if self.start_mah is None or self.end_mah is None or not self.capacity_mah:
            raise RuntimeError(f"{name}: no battery packets were received")
        used = self.start_mah - self.end_mah
        return {
            "name": name,
            "battery_start_mah": self.start_mah,
            "battery_end_mah": self.end_mah,
            "battery_capacity_mah": self.capacity_mah,
            "battery_used_mah": used,
            "battery_used_pct": 100.0 * used / self.capacity_mah,
            "docked": docked,
        }


def _battery_totals(robots: list[dict[str, Any]]) -> dict[str, float]:
    return {
        "battery_used_mah": float(sum(r["battery_used_mah"] for r in robots)),
        "battery_used_pct": float(sum(r["battery_used_pct"] for r in robots)),
    }


def _truth_arrays(
    sim: SimWorld, dirt0: npt.NDArray[np.float64], tracker: CoverageTracker
) -> dict[str, npt.NDArray[Any]]:
    """Ground-truth maps of a phase for the figures, each with its extent in metres.

    ``dirt_*`` are 0.4 m cells from the map's lower-left corner, ``covered`` / ``cleanable``
    the padded fine grid; row 0 at the bottom for all of them."""
    w = sim.world
    rows, cols = dirt0.shape
    x0, y0 = w.bounds[0], w.bounds[1]
    cell = sim.world.resolution * round(PAPER_CELL_M / sim.world.resolution)
    fy, fx = w.shape
    return {
        "dirt_start": dirt0,
        "dirt_end": sim.dirt_grid(),
        "dirt_extent": np.array([x0, x0 + cols * cell, y0, y0 + rows * cell]),
        "covered": tracker.covered & tracker.cleanable,
        "cleanable": tracker.cleanable,
        # The fine dirt left and the head's passes this phase, for the dirt-left picture.
        "dirt_left_fine": np.where(tracker.cleanable, w.dirt.amount, 0.0),
        "passes": np.minimum(w.dirt.passes, 255).astype(np.uint8),
        "fine_extent": np.array(
            [
                w.origin[0],
                w.origin[0] + fx * w.resolution,
                w.origin[1],
                w.origin[1] + fy * w.resolution,
            ]
        ),
    }
