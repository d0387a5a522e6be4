"""Decides from the live dirt-detect counts, fused with the dirt map's prior, whether a cell
is clean or needs another pass (closed-loop Dirt Detect).

The belief about a cell is updated online, pass by pass.  Before its first pass the cell's
dirt ``D`` has the dirt map's expectation ``mu`` as a Gamma prior worth ``prior_weight``
passes of readings (``Gamma(b mu, b)``: small, so the map is a hint and the counts decide).
A cleaning pass picks a share ``take_per_pass`` (``q``, the controller's figure for its head)
of what is there, and the dirt detector (packet 15) counts about once per unit picked, so a
pass reading ``k`` counts gives the posterior ``Gamma(b m + k, b + q)`` for the dirt before
it (``m`` the belief's mean then) and the mean ``(1 - q) (b m + k) / (b + q)`` for what it
left, the next pass's prior.  The prior forgets at every pass: the count rate of the latest
passes decides, which stays right when the head takes more at the first pass than later
(loose dirt first, then embedded, docs/physics.md).

A cell whose remaining dirt per square metre is above ``threshold_per_m2`` is passed again,
while the robot's battery is above ``min_battery_frac`` and the cell has had fewer than
``max_passes`` passes.  If the head's true take per pass is at least ``(b + q) / (1 + b)``
(0.6 with the defaults) the belief never falls below what is really left, whatever the map
said: a cell judged clean is clean, and a wrong map costs passes (time), not dirt
(``tests/controller/robot/test_dirtdetect.py`` checks it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum

Cell = tuple[int, int]


@dataclass(frozen=True)
class DirtDetectOptions:
    """The closed-loop rule's parameters (``FleetOptions.dirt_detect``)."""

    #: Off by default: on the factory it took (c) from 14.9 % to 9.8 % of the dirt left at
    #: 2.1 x the time and 2.2 x the battery (docs/experiment.md).
    enabled: bool = False
    #: The share of a cell's dirt one cleaning pass is believed to pick up.  Deliberately
    #: below both heads' figures at 0.4 m/s (about 0.9 calibrated on a hard floor, 0.63
    #: legacy, docs/physics.md): believing the head weaker costs a pass, stronger leaves dirt.
    take_per_pass: float = 0.5
    #: How many passes' worth of readings the map's prior counts for.
    prior_weight: float = 0.25
    #: Dirt units per square metre left in a cell that justify another pass (one unit is one
    #: expected count; the factory's background deposit is about 12 units/m² a cycle).
    threshold_per_m2: float = 15.0
    #: Passes of a cell in all (the first included) before the rule gives it up.
    max_passes: int = 3
    #: No extra pass for a robot whose battery is below this fraction (it docks instead).
    min_battery_frac: float = 0.3

    def __post_init__(self) -> None:
        if not 0.0 < self.take_per_pass <= 1.0:
            raise ValueError(f"take_per_pass must be in (0, 1], got {self.take_per_pass!r}")
        if not (self.prior_weight > 0 and math.isfinite(self.prior_weight)):
            raise ValueError(f"prior_weight must be > 0, got {self.prior_weight!r}")
        if not (self.threshold_per_m2 >= 0 and math.isfinite(self.threshold_per_m2)):
            raise ValueError(f"threshold_per_m2 must be >= 0, got {self.threshold_per_m2!r}")
        if not 1 <= self.max_passes <= 20:
            raise ValueError(f"max_passes must be in 1..20, got {self.max_passes!r}")
        if not 0.0 <= self.min_battery_frac <= 1.0:
            raise ValueError(f"min_battery_frac must be in 0..1, got {self.min_battery_frac!r}")


DEFAULT_DIRT_DETECT = DirtDetectOptions()


class Verdict(Enum):
    """What the rule says about a cell after its passes so far."""

    CLEAN = "clean"  # the posterior says it is below the threshold
    PASS_AGAIN = "pass_again"
    GIVE_UP = "give_up"  # still dirty, but out of passes or battery


@dataclass
class CellReadings:
    """One cell's cleaning passes this mission, the counts they read, and the belief's mean
    of the dirt left in it (units)."""

    prior_mean: float  # the dirt map's expected count before the clean
    passes: int = 0
    counts: float = 0.0
    remaining: float = field(init=False)

    def __post_init__(self) -> None:
        if not (self.prior_mean >= 0 and math.isfinite(self.prior_mean)):
            raise ValueError(f"prior_mean must be finite and >= 0, got {self.prior_mean!r}")
        self.remaining = self.prior_mean


def after_pass(before: float, counts: float, opts: DirtDetectOptions) -> float:
    """The belief's mean of the dirt a pass left, from its mean before the pass and the
    counts the pass read (module docstring)."""
    if not (before >= 0 and math.isfinite(before)):
        raise ValueError(f"before must be finite and >= 0, got {before!r}")
    if not (counts >= 0 and math.isfinite(counts)):
        raise ValueError(f"counts must be finite and >= 0, got {counts!r}")
    b, q = opts.prior_weight, opts.take_per_pass
    return (1.0 - q) * (b * before + counts) / (b + q)


@dataclass
class DirtDetectRule:
    """Per cell, the passes and counts of the clean so far, and the verdict they give."""

    opts: DirtDetectOptions
    cell_area_m2: float
    cells: dict[Cell, CellReadings] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (self.cell_area_m2 > 0 and math.isfinite(self.cell_area_m2)):
            raise ValueError(f"cell_area_m2 must be > 0, got {self.cell_area_m2!r}")

    def observe(self, cell: Cell, counts: float, prior_mean: float) -> None:
        """One cleaning pass over ``cell`` read ``counts`` (its prior is set by the first)."""
        r = self.cells.get(cell)
        if r is None:
            r = self.cells[cell] = CellReadings(max(float(prior_mean), 0.0))
        r.passes += 1
        r.counts += counts
        r.remaining = after_pass(r.remaining, counts, self.opts)

    def remaining(self, cell: Cell) -> float:
        """The belief's mean of the dirt (units) still in an observed cell."""
        return self.cells[cell].remaining

    def verdict(self, cell: Cell, battery_frac: float | None) -> Verdict:
        """CLEAN below the threshold; else PASS_AGAIN while passes and battery allow."""
        r = self.cells[cell]
        if self.remaining(cell) / self.cell_area_m2 <= self.opts.threshold_per_m2:
            return Verdict.CLEAN
        low = battery_frac is not None and battery_frac < self.opts.min_battery_frac
        if r.passes >= self.opts.max_passes or low:
            return Verdict.GIVE_UP
        return Verdict.PASS_AGAIN

    def to_pass_again(self, battery: Mapping[Cell, float | None]) -> dict[Cell, float]:
        """Cells observed whose verdict is PASS_AGAIN, with their posterior remaining dirt;
        ``battery`` gives, per cell, the battery fraction of the robot that cleaned it."""
        out = {}
        for cell in self.cells:
            if self.verdict(cell, battery.get(cell)) is Verdict.PASS_AGAIN:
                out[cell] = self.remaining(cell)
        return out
