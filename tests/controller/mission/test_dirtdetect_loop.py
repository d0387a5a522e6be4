"""Tests the clean phase's closed loop: which cells a round sends back, from its counts."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller.mission.dirtdetect import CleanLoop
from controller.robot.dirtdetect import DirtDetectOptions


@dataclass
class _Agent:
    cells_done: list[tuple[int, int]] = field(default_factory=list)
    clean_counts: dict[tuple[int, int], float] = field(default_factory=dict)


@dataclass
class _Unit:
    name: str
    agent: _Agent
    battery: float = 0.9

    def battery_frac(self) -> float:
        return self.battery


def test_a_round_sends_back_the_cells_whose_counts_say_dirt_remains() -> None:
    prior = np.zeros((4, 4))
    prior[1, 1] = 40.0
    loop = CleanLoop(DirtDetectOptions(enabled=True), prior, 0.3)
    u = _Unit("r1", _Agent([(0, 0), (1, 1), (2, 2)], {(0, 0): 0.0, (1, 1): 30.0, (2, 2): 25.0}))
    units: list[Any] = [u]
    again = loop.after_round(units, {"r1": 0})
    # The map's dirty cell read dirt, and so did one the map thought clean: both go back.
    assert set(again) == {(1, 1), (2, 2)}
    assert all(v > 0 for v in again.values())
    # The next rounds pass them again; only the new counts are judged, and a pass that reads
    # almost nothing brings the belief down by (1 - q) b / (b + q) = 1/6 (docs: pessimistic).
    for k in (3, 5):
        before = dict(again)
        u.agent.cells_done += [(1, 1), (2, 2)]
        u.agent.clean_counts[(1, 1)] += 0.2
        u.agent.clean_counts[(2, 2)] += 0.1
        again = loop.after_round(units, {"r1": k})
        assert all(again[c] < before[c] for c in again)
    assert again == {}
    assert loop.rule.cells[(1, 1)].passes == 3 and loop.passed_again == 4
    # A robot low on battery passes nothing again.
    low = _Unit("r2", _Agent([(3, 3)], {(3, 3): 50.0}), battery=0.1)
    assert loop.after_round([low], {"r2": 0}) == {}  # type: ignore[list-item]
