"""ScanLag finds how late a laser's stamps run against the odometry from match headings alone,
holds against false matches, and leaves lags below one stream period at zero."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.fleet.scanlag import DEADBAND_S, MAX_LAG_S, ScanLag


def _drive(
    lag: ScanLag,
    true_lag_s: float,
    seed: int,
    n: int = 240,
    noise_rad: float = 0.004,
    outliers: float = 0.0,
) -> None:
    """Matches of a robot that alternates straight runs and turns on the spot.  The odometry
    is looked up ``true_lag_s - lag.lag_s`` too late, so its heading is off by the turn rate
    times that; the match sees the true heading (plus noise, plus a slowly drifting map-to-
    odometry offset, and now and then a false match ``outliers`` of the time)."""
    rng = np.random.default_rng(seed)
    heading = 0.0
    drift = float(rng.uniform(-math.pi, math.pi))
    t = 0.0
    for _ in range(n):
        t += float(rng.uniform(0.15, 0.4))
        rate = float(rng.choice([0.0, 0.0, rng.uniform(-1.6, 1.6)]))
        heading += rate * 0.2
        drift += float(rng.normal(0.0, 0.0005))
        e = true_lag_s - lag.lag_s
        odom_theta = heading - drift + rate * e
        matched = heading + float(rng.normal(0.0, noise_rad))
        if rng.random() < outliers:
            matched += float(rng.uniform(-0.5, 0.5))
        lag.observe(t, matched, odom_theta, rate, True)


@settings(max_examples=40, deadline=None)
@given(true_lag=st.floats(-0.3, 0.3), seed=st.integers(0, 2**31 - 1))
def test_the_lag_is_found_within_a_few_milliseconds(true_lag: float, seed: int) -> None:
    lag = ScanLag()
    _drive(lag, true_lag, seed)
    if abs(true_lag) >= DEADBAND_S + 0.005:
        assert lag.lag_s == pytest.approx(true_lag, abs=0.006)
    elif abs(true_lag) < DEADBAND_S - 0.005:
        assert lag.lag_s == 0.0  # below one odometry period: left alone
    assert lag.stats.pairs > 0


@settings(max_examples=20, deadline=None)
@given(true_lag=st.floats(0.05, 0.25), seed=st.integers(0, 2**31 - 1))
def test_false_matches_do_not_move_it(true_lag: float, seed: int) -> None:
    lag = ScanLag()
    _drive(lag, true_lag, seed, outliers=0.15)
    assert lag.lag_s == pytest.approx(true_lag, abs=0.015)


def test_unconfident_matches_make_no_pair_and_nothing_beyond_the_bound_counts() -> None:
    lag = ScanLag(min_pairs=1)
    lag.observe(1.0, 0.0, 0.0, 0.0, True)
    lag.observe(1.2, 0.5, 0.0, 1.0, False)  # a match that did not fit: no pair
    lag.observe(1.4, 0.0, 0.0, 1.0, True)
    assert lag.stats.pairs == 0 and lag.lag_s == 0.0
    lag.observe(1.6, -0.9, 0.0, 0.0, True)  # -(-0.9)/(-1.0) = -0.9 s: beyond MAX_LAG_S
    assert lag.stats.rejected == 1 and lag.lag_s == 0.0
    assert MAX_LAG_S < 0.9


def test_a_new_map_frame_breaks_the_pair_but_keeps_the_votes() -> None:
    lag = ScanLag(min_pairs=1)
    lag.observe(1.0, 0.0, 0.0, 0.0, True)
    lag.observe(1.2, -0.1, 0.0, 1.0, True)  # e = 0.1 s
    assert lag.lag_s == pytest.approx(0.1)
    lag.forget()
    lag.observe(1.4, 2.0, 0.0, 0.0, True)  # a jump of the frame: no pair across it
    assert lag.stats.pairs == 1 and lag.lag_s == pytest.approx(0.1)


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="window"):
        ScanLag(window=1)
    with pytest.raises(ValueError, match="min_pairs"):
        ScanLag(window=5, min_pairs=6)
    with pytest.raises(ValueError, match="min_rate_change"):
        ScanLag(min_rate_change=0.0)
