"""Tests sensor time: minimum-delay clock sync and the odometry history scans look poses up in."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.robot.timesync import MinDelaySync, PoseHistory
from oi.odometry import Pose2D


@given(
    st.floats(-1e4, 1e4),
    st.lists(st.floats(0.0, 0.5), min_size=1, max_size=60),
)
def test_least_delayed_reading_pins_the_offset(offset: float, delays: list[float]) -> None:
    # Readings every 0.1 s; the first arrives with no delay, later ones late by up to 0.5 s.
    sync = MinDelaySync(window_s=1e6)
    delays = [0.0, *delays]
    for i, d in enumerate(delays):
        taken = 0.1 * i
        est = sync.observe(taken + offset, taken + d)
        assert est == pytest.approx(taken, abs=1e-6)  # every later scan lands on its moment
        assert est <= taken + d  # never after it arrived


def test_offset_follows_a_restarted_device_and_a_drifting_one() -> None:
    sync = MinDelaySync(window_s=5.0)
    for i in range(50):
        sync.observe(100.0 + 0.1 * i, 0.1 * i + 0.02)
    assert sync.offset == pytest.approx(-100.0 + 0.02)
    sync.observe(0.5, 5.5)  # the device clock went back: it restarted
    assert sync.resets == 1 and sync.offset == pytest.approx(5.0)
    # Its clock now runs 1 % slow: within two windows the estimate has caught up.
    t = 5.5
    for _ in range(200):
        t += 0.1
        dev = 0.5 + (t - 5.5) * 0.99
        sync.observe(dev, t)
    assert abs(sync.observe(dev + 0.099, t + 0.1) - (t + 0.1)) < 0.01 * 10.0


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="window_s"):
        MinDelaySync(window_s=0.0)
    with pytest.raises(ValueError, match="finite"):
        MinDelaySync().observe(math.nan, 1.0)
    with pytest.raises(ValueError, match="span_s"):
        PoseHistory(span_s=-1.0)


@given(
    st.lists(
        st.tuples(st.floats(0.001, 0.05), st.floats(-0.05, 0.05), st.floats(-0.2, 0.2)),
        min_size=2,
        max_size=80,
    ),
    st.floats(0.0, 1.0),
)
def test_history_interpolates_between_samples(
    steps: list[tuple[float, float, float]], u: float
) -> None:
    h = PoseHistory(span_s=1e6)
    t, x, th = 0.0, 0.0, 3.0
    samples = []
    for dt, dx, dth in steps:
        t, x, th = t + dt, x + dx, (th + dth + math.pi) % (2 * math.pi) - math.pi
        samples.append((t, Pose2D(x, -x, th)))
        h.add(t, samples[-1][1])
    for ts, p in samples:
        assert h.at(ts) == p
    (t0, a), (t1, b) = samples[-2], samples[-1]
    mid = h.at(t0 + u * (t1 - t0))
    assert mid is not None
    assert min(a.x, b.x) - 1e-9 <= mid.x <= max(a.x, b.x) + 1e-9
    # Headings interpolate the short way round, even across +-pi.
    turn = abs((b.theta - a.theta + math.pi) % (2 * math.pi) - math.pi)
    gap = abs((mid.theta - a.theta + math.pi) % (2 * math.pi) - math.pi)
    assert gap <= turn + 1e-9
    assert h.at(-1.0) == samples[0][1] and h.at(t + 5.0) == samples[-1][1]


def test_history_keeps_its_span_and_restarts_when_time_goes_back() -> None:
    h = PoseHistory(span_s=1.0)
    assert h.at(0.0) is None
    for i in range(100):
        h.add(0.1 * i, Pose2D(float(i), 0.0, 0.0))
    assert len(h) <= 11
    h.add(0.0, Pose2D(-1.0, 0.0, 0.0))
    assert len(h) == 1 and h.at(5.0) == Pose2D(-1.0, 0.0, 0.0)
