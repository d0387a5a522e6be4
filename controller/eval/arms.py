"""The experiment's arms, and the spec that determines one arm of one run (and so its numbers)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from controller.sim.worldfile import DEFAULT_WORLD, dock_count

ARMS: dict[str, str] = {
    "a": "built-in Clean, 1 robot",
    "b": "paper system",
    "c": "cleanfleet",
}
MAX_SEED = 2**31 - 1


@dataclass(frozen=True)
class ArmSpec:
    """Everything that determines one arm of one run (and so its numbers)."""

    arm: str
    seed: int
    robots: int = 3
    world: str = str(DEFAULT_WORLD)
    live_dirt: bool = False
    survey_dir: str | None = None  # where this fleet arm's survey of this run is kept
    explore: bool = False  # the fleet maps the world itself instead of being given the plan
    # The levers of arm (c) (docs/results.md): edge passes, closed-loop Dirt Detect.
    edges: bool = True  # arm (c)'s edge passes (the fleet's default)
    closed_loop: bool = False
    strips_m: float = 0.0  # arm (c)'s strip cells driven again (FleetOptions.strip_again_m)
    wall_follow: bool = False  # arm (c)'s wall stretches on the wall sensors (FleetOptions)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.strips_m) and 0.0 <= self.strips_m <= 1.0):
            raise ValueError(f"strips_m must be in [0, 1] m, got {self.strips_m!r}")
        if self.arm not in ARMS:
            raise ValueError(f"arm must be one of {sorted(ARMS)}, got {self.arm!r}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"seed must be in 0..{MAX_SEED}, got {self.seed!r}")
        if not 1 <= self.robots <= 32:
            raise ValueError(f"robots must be in 1..32, got {self.robots!r}")
        if self.arm != "a":
            _check_docks(self.world, self.robots)


def _check_docks(world: str, robots: int) -> None:
    """A fleet arm needs a dock per robot: one the world starts on free floor would be given
    a dock at the map's origin and sent home there."""
    try:
        docks = dock_count(world)
    except (OSError, ValueError):
        return  # not readable here: loading the world reports it properly
    if robots > docks:
        raise ValueError(
            f"robots must be in 1..{docks} for {Path(world).name} (a dock per robot), got {robots}"
        )
