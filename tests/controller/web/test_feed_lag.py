"""The state message's loop-lag figures, taken by a partial sort, are the lag probe's own."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.runtime.lagprobe import LagProbe
from controller.web.feed import lag_figures


@given(st.lists(st.floats(0.0, 2.0, allow_nan=False), max_size=300))
@settings(max_examples=200, deadline=None)
def test_lag_figures_are_the_probes_stats(samples: list[float]) -> None:
    probe = LagProbe(window=2000)
    probe.samples.extend(samples)
    probe.max_lag = max(samples, default=0.0)
    want, got = probe.stats(), lag_figures(probe)
    assert got.keys() == want.keys() and got["n"] == want["n"]
    for k in ("p50_ms", "p99_ms", "max_ms"):
        assert got[k] == pytest.approx(want[k], rel=1e-12, abs=1e-12)
