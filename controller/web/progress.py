"""Measures the running mission's progress in its own phase: what the phase has done of what it
must do, and when it should end, for the dashboard and ``cleanfleet sim``'s terminal view.

The mission itself counts only the clean's cells (``MissionContext.progress``); the other
phases have their own work: the mapping run reaches frontiers within its time box, the dirt
survey drives each robot's share ``survey_passes`` times, the dock phase brings robots home.
A :class:`PhaseMeter` watches from outside (it reads the fleet; it never changes it), so it
notes each robot's cell count when it first sees a phase begin: polled often (the terminal
twice a second, the dashboard four times), it misses at most a poll's worth of cells.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from controller.fleet.fleet import Fleet
from controller.mission.context import Phase
from controller.robot.state import State


@dataclass(frozen=True)
class PhaseProgress:
    """One phase's progress: ``done`` of ``total`` ``unit`` (total None: not known ahead, as a
    frontier search's), the fraction (None when unknown), the seconds the phase should still
    take (None: no estimate) and whether that is an upper bound (a time box), not a forecast."""

    mission: str | None
    phase: str
    done: int
    total: int | None
    unit: str
    fraction: float | None
    eta_s: float | None
    eta_is_bound: bool = False

    def as_dict(self) -> dict[str, Any]:
        # By hand: dataclasses.asdict deep-copies field by field, and took half of a state
        # message's build time (four a second).
        return {
            "mission": self.mission,
            "phase": self.phase,
            "done": self.done,
            "total": self.total,
            "unit": self.unit,
            "fraction": self.fraction,
            "eta_s": self.eta_s,
            "eta_is_bound": self.eta_is_bound,
        }

    def text(self) -> str:
        """``12/340 cells``, ``3 frontiers``, with the ETA: for a person."""
        if not self.unit:
            return ""
        amount = (
            f"{self.done}/{self.total} {self.unit}" if self.total else f"{self.done} {self.unit}"
        )
        if self.eta_s is None:
            return amount
        return (
            amount
            + (" (at most " if self.eta_is_bound else ", ~")
            + _fmt_s(self.eta_s)
            + (" left)" if self.eta_is_bound else " to go")
        )


def _fmt_s(s: float) -> str:
    m, sec = divmod(round(s), 60)
    return f"{m} min {sec} s" if m else f"{sec} s"


class PhaseMeter:
    """Progress of the fleet's mission in its current phase (:meth:`measure`)."""

    def __init__(self, fleet: Fleet) -> None:
        self.fleet = fleet
        self._key: tuple[str, str] | None = None  # (mission, phase) the bases belong to
        self._base: dict[str, int] = {}

    def _bases(self, mission: str, phase: str) -> dict[str, int]:
        if self._key != (mission, phase):
            self._key = (mission, phase)
            self._base = {n: len(u.agent.cells_done) for n, u in self.fleet.units.items()}
        return self._base

    def measure(self) -> PhaseProgress:
        f = self.fleet
        m = f.mission
        if m is None:
            return PhaseProgress(None, "no mission", 0, None, "cells", None, None)
        phase = str(m.phase)
        now = f.clock.now()
        times = m.stats.phases.get(m.phase)
        start = now if times is None else times.start
        base = self._bases(m.name, phase)
        if m.phase is Phase.CLEAN or m.phase is Phase.FINISHED:
            prog = m.progress()
            total = int(prog["cells_total"])
            return PhaseProgress(
                m.name,
                phase,
                int(prog["cells_done"]),
                total,
                "cells",
                float(prog["fraction"]) if total else None,
                prog.get("eta_s"),
            )
        if m.phase is Phase.EXPLORE:
            # Frontiers are found as the map grows: no total, only the time box's end.
            bound = max(0.0, start + f.options.explore_max_s - now)
            return PhaseProgress(
                m.name, phase, m.stats.explore_targets, None, "frontiers", None, bound, True
            )
        if m.phase is Phase.SURVEY_DIRT and m.survey_plan is not None:
            passes = f.options.survey_passes
            shares = {r.name: len(r.path) for r in m.survey_plan.robots}
            total = passes * sum(shares.values())
            done = sum(
                min(len(u.agent.cells_done) - base.get(n, 0), passes * shares.get(n, 0))
                for n, u in f.units.items()
            )
            frac = done / total if total else None
            # The plan's own time for a pass, times the passes; a robot that is late or lost
            # moves the forecast by the rate seen so far once it means something.
            planned = start + passes * float(m.survey_plan.makespan_s) - now
            eta = max(0.0, planned)
            if frac is not None and 0.1 <= frac < 1.0:
                eta = (now - start) * (1.0 - frac) / frac
            return PhaseProgress(m.name, phase, done, total, "cells", frac, eta)
        if m.phase is Phase.DOCK:
            units = [u for u in f.units.values() if u.failed is None]
            home = sum(u.state is State.CHARGING for u in units)
            n = len(units)
            return PhaseProgress(
                m.name, phase, home, n, "robots home", home / n if n else None, None
            )
        # Connecting, planning, a night: short, or waiting on a clock that is not the fleet's.
        return PhaseProgress(m.name, phase, 0, None, "", None, None)
