"""A lost robot searches the whole map at most once per interval of scan time."""

from __future__ import annotations

import itertools
from types import SimpleNamespace
from typing import Any

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from controller.fleet.fleet import _LocalizerAdapter


class _LostLocalizer:
    """Always lost; counts global searches."""

    def __init__(self) -> None:
        self.config = SimpleNamespace(lost_threshold=0.3)
        self.lost = True
        self.searches: list[float] = []

    def update(self, scan: Any, odom: Any) -> tuple[np.ndarray, float]:
        return np.zeros(3), 0.0

    def relocalize(self, scan: Any) -> tuple[np.ndarray, float]:
        self.searches.append(scan.t)
        return np.ones(3), 0.1


def _adapter(every: float) -> tuple[_LocalizerAdapter, _LostLocalizer, Any]:
    loc = _LostLocalizer()
    tracker = SimpleNamespace(stats=SimpleNamespace(relocalized=0, low_confidence=0))
    return _LocalizerAdapter(loc, tracker, every), loc, tracker  # type: ignore[arg-type]


@given(
    st.floats(min_value=0.5, max_value=10.0),
    st.lists(st.floats(min_value=0.0, max_value=2.0), min_size=1, max_size=300),
)
def test_global_searches_are_spaced_by_the_interval(every: float, gaps: list[float]) -> None:
    adapter, loc, tracker = _adapter(every)
    t = 100.0
    for g in gaps:
        t += g
        adapter.update(SimpleNamespace(t=t), np.zeros(3))  # type: ignore[arg-type]
    s = loc.searches
    assert s and s[0] == 100.0 + gaps[0]  # the first lost scan searches at once
    assert all(b - a >= every for a, b in itertools.pairwise(s))
    assert tracker.stats.relocalized == len(s)
    # ... and no scan that could have searched was refused one.
    assert t - s[-1] < every


def test_a_found_robot_is_not_searched_for() -> None:
    adapter, loc, _ = _adapter(3.0)
    loc.lost = False
    for k in range(50):
        adapter.update(SimpleNamespace(t=0.1 * k), np.zeros(3))  # type: ignore[arg-type]
    assert loc.searches == []
