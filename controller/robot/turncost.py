"""What a turn costs a robot on its tours, learned from the tours it drives.

The planner's time model (planner.plan) is ``moves * step + turns * turn_s + dwell``.  The
moves and the dwell are the plan's own; what a change of direction adds -- braking, turning
in place or round a corner, speeding up again -- depends on the follower's limits, the cell
size, the floor and the robot, so the fleet measures it: every tour driven to its end gives
its elapsed time over what its moves and dwell account for, spread over its turns.  The
survey's passes are such tours, so the clean after them is planned with their figure.  The
figure is kept in the store (per cell size and speed), so the next mission starts from it.

Measured (experiment run 0, arm c, 0.3 m cells at 0.4 m/s): the three robots' tours took
0.82, 1.09 and 0.97 s per turn over the plan, which counted none; the plan said 207-217 s
and the tours took 257-316 s, so the regions it balanced finished 59 s apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: What a turn is taken to cost before the fleet has measured it (FleetOptions.plan_turn_s,
#: ``cleanfleet plan --turn-s``): measured in the simulator on 0.3 m cells at 0.4 m/s, three
#: robots' tours lost 0.8-1.1 s a turn.
DEFAULT_TURN_S = 1.0
#: Tours with fewer turns than this say too little about them (a commute, a sweep of a few
#: cells whose time is mostly braking at its end) and are not counted.
MIN_TURNS = 8
#: The most a turn is believed to cost: beyond it a tour was held up by something else (a
#: robot in the way, a bump), which no plan can count on.
MAX_TURN_S = 5.0
#: Turns remembered: beyond this the older tours weigh less (a robot's wheels wear, a floor
#: changes), so the figure keeps following what the tours show.
MEMORY_TURNS = 5000.0


@dataclass
class TurnCost:
    """Seconds per turn: ``prior_s`` worth ``prior_turns`` turns, then what tours showed."""

    prior_s: float = 0.0
    prior_turns: float = 20.0
    overhead_s: float = 0.0  # elapsed minus moves and dwell, summed over the tours counted
    turns: float = 0.0  # their turns (fewer than counted once MEMORY_TURNS is reached)
    tours: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.prior_s) and 0.0 <= self.prior_s <= MAX_TURN_S):
            raise ValueError(f"prior_s must be in [0, {MAX_TURN_S}] s, got {self.prior_s!r}")
        if not (math.isfinite(self.prior_turns) and self.prior_turns > 0):
            raise ValueError(f"prior_turns must be > 0, got {self.prior_turns!r}")

    def add(self, elapsed_s: float, moves: int, step_s: float, dwell_s: float, turns: int) -> bool:
        """Count one tour driven to its end; False when it says too little to count."""
        if turns < MIN_TURNS or not (math.isfinite(elapsed_s) and elapsed_s > 0):
            return False
        over = elapsed_s - moves * step_s - dwell_s
        self.overhead_s += min(max(over, 0.0), MAX_TURN_S * turns)
        self.turns += turns
        self.tours += 1
        if self.turns > MEMORY_TURNS:
            k = MEMORY_TURNS / self.turns
            self.overhead_s *= k
            self.turns = MEMORY_TURNS
        return True

    @property
    def seconds(self) -> float:
        """The cost per turn to plan with."""
        total = self.prior_s * self.prior_turns + self.overhead_s
        return min(MAX_TURN_S, total / (self.prior_turns + self.turns))

    def to_json(self) -> dict[str, float]:
        return {"overhead_s": self.overhead_s, "turns": self.turns, "tours": self.tours}

    def restore(self, d: object) -> bool:
        """Take up what an earlier mission learned (:meth:`to_json`); False if unusable."""
        if not isinstance(d, dict):
            return False
        try:
            over, turns, tours = float(d["overhead_s"]), float(d["turns"]), int(d["tours"])
        except (KeyError, TypeError, ValueError):
            return False
        ok = math.isfinite(over) and 0.0 <= over <= MAX_TURN_S * turns and tours >= 0
        if not (ok and math.isfinite(turns) and 0.0 <= turns <= MEMORY_TURNS):
            return False
        self.overhead_s, self.turns, self.tours = over, turns, tours
        return True


def store_key(cell_m: float, speed_m_s: float) -> str:
    """The store's meta key of the turn cost on these cells at this speed."""
    return f"turn_cost/{cell_m:.3f}m/{speed_m_s:.3f}m_s"
