"""Applies closed-loop Dirt Detect to the clean phase: after each round, the cells whose counts
say dirt remains go back into the next round (controller/robot/dirtdetect.py has the rule).

The clean phase drives rounds (controller/mission/clean.py); a cell passed this round is
judged on the dirt-detect counts its robot read there, fused with the dirt map's expectation
from before the clean.  A cell the rule sends back is taken off the done set, so the next
round's plan covers it, with the dwell the posterior dirt asks for.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import numpy.typing as npt

from controller.fleet.unit import RobotUnit
from controller.robot.dirtdetect import Cell, DirtDetectOptions, DirtDetectRule


class CleanLoop:
    """The rule's state over one clean phase: the prior, the counts already judged."""

    def __init__(
        self, opts: DirtDetectOptions, prior: npt.NDArray[np.float64], cell_m: float
    ) -> None:
        self.opts = opts
        self.prior = np.array(prior, dtype=np.float64)  # the map's expectation before the clean
        self.rule = DirtDetectRule(opts, cell_m * cell_m)
        self._seen: dict[tuple[str, Cell], float] = {}  # counts of earlier rounds per robot
        self.passed_again = 0  # cells sent back, over the phase

    def after_round(
        self, units: Sequence[RobotUnit], round_base: Mapping[str, int]
    ) -> dict[Cell, float]:
        """Judge the cells each unit passed this round; returns the cells to pass again with
        their posterior remaining dirt (units)."""
        battery: dict[Cell, float | None] = {}
        for u in units:
            counts = u.agent.clean_counts
            frac = u.battery_frac()
            for cell in dict.fromkeys(u.agent.cells_done[round_base.get(u.name, 0) :]):
                key = (u.name, cell)
                total = counts.get(cell, 0.0)
                new = max(total - self._seen.get(key, 0.0), 0.0)
                self._seen[key] = total
                r, c = cell
                ok = 0 <= r < self.prior.shape[0] and 0 <= c < self.prior.shape[1]
                mu = float(self.prior[r, c]) if ok else 0.0
                self.rule.observe(cell, new, mu if np.isfinite(mu) else 0.0)
                battery[cell] = frac
        again = self.rule.to_pass_again(battery)
        # Only this round's cells: one judged in an earlier round and left out since keeps
        # its verdict of then.
        again = {c: v for c, v in again.items() if c in battery}
        self.passed_again += len(again)
        return again
