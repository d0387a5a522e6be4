"""Tests the closed-loop Dirt Detect rule: the online posterior per cell and its verdicts."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.robot.dirtdetect import (
    CellReadings,
    DirtDetectOptions,
    DirtDetectRule,
    Verdict,
    after_pass,
)

AREA = 0.09  # a 0.3 m cell


def _clean_cell(
    rule: DirtDetectRule, dirt: float, prior: float, take: float, battery: float, rng: object
) -> tuple[Verdict, float, int]:
    """Pass one cell until the rule stops: the true take per pass is ``take``, the counts
    are the units picked (their mean when ``rng`` is None, else Poisson draws)."""
    cell = (0, 0)
    while True:
        picked = take * dirt
        dirt -= picked
        counts = picked if rng is None else float(rng.poisson(picked))  # type: ignore[attr-defined]
        rule.observe(cell, counts, prior)
        verdict = rule.verdict(cell, battery)
        if verdict is not Verdict.PASS_AGAIN:
            return verdict, dirt, rule.cells[cell].passes


@given(
    st.floats(0.0, 500.0),  # true dirt in the cell (units)
    st.floats(0.0, 500.0),  # what the map expected: right, or wrong either way
    st.floats(0.0, 1.0),  # where the head's true take lies in [(b + q) / (1 + b), 1]
    st.floats(0.0, 1.0),  # the robot's battery
)
def test_no_cell_is_left_above_the_threshold_while_the_battery_allows(
    dirt: float, prior: float, u: float, battery: float
) -> None:
    opts = DirtDetectOptions(max_passes=20)
    b, q = opts.prior_weight, opts.take_per_pass
    take = (b + q) / (1 + b) + u * (1 - (b + q) / (1 + b))
    rule = DirtDetectRule(opts, AREA)
    verdict, left, passes = _clean_cell(rule, dirt, prior, take, battery, None)
    low = battery < opts.min_battery_frac
    if verdict is Verdict.CLEAN:
        # The belief never fell below the truth: a cell judged clean is clean.
        assert left / AREA <= opts.threshold_per_m2 + 1e-9
    else:
        assert verdict is Verdict.GIVE_UP
        assert low or passes >= opts.max_passes
    if low:
        assert passes == 1  # a robot low on battery passes no cell again


def test_a_wrong_map_costs_passes_not_dirt_and_counts_beat_the_map() -> None:
    opts = DirtDetectOptions(max_passes=10)
    rng = np.random.default_rng(1)
    passes_right, passes_wrong, left_wrong = [], [], []
    for _ in range(200):
        dirt = float(rng.uniform(10, 60))
        v1, _, n1 = _clean_cell(DirtDetectRule(opts, AREA), dirt, dirt, 0.9, 1.0, rng)
        v2, left, n2 = _clean_cell(DirtDetectRule(opts, AREA), dirt, 0.0, 0.9, 1.0, rng)
        assert v1 is Verdict.CLEAN and v2 is Verdict.CLEAN
        passes_right.append(n1)
        passes_wrong.append(n2)
        left_wrong.append(left / AREA)
    # With Poisson counts the belief can be unlucky, but rarely and not by much.
    assert np.mean(np.array(left_wrong) <= opts.threshold_per_m2) > 0.95
    assert np.mean(passes_wrong) <= np.mean(passes_right) + 1.0
    assert min(passes_right) >= 2  # a dirty cell gets its second pass


def test_the_posterior_update_and_bad_options() -> None:
    opts = DirtDetectOptions()
    b, q = opts.prior_weight, opts.take_per_pass
    assert after_pass(10.0, 4.0, opts) == pytest.approx((1 - q) * (b * 10 + 4) / (b + q))
    # A clean cell that reads nothing stays at its prior's share.
    rule = DirtDetectRule(opts, AREA)
    rule.observe((1, 2), 0.0, 0.5)
    assert rule.verdict((1, 2), 1.0) is Verdict.CLEAN
    assert rule.to_pass_again({(1, 2): 1.0}) == {}
    rule.observe((3, 4), 30.0, 0.0)
    assert set(rule.to_pass_again({(3, 4): 1.0})) == {(3, 4)}
    assert rule.verdict((3, 4), 0.1) is Verdict.GIVE_UP
    for bad in (
        {"take_per_pass": 0.0},
        {"prior_weight": -1.0},
        {"threshold_per_m2": float("nan")},
        {"max_passes": 0},
        {"min_battery_frac": 2.0},
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            DirtDetectOptions(**bad)
    with pytest.raises(ValueError, match="counts"):
        rule.observe((1, 2), -1.0, 0.0)
    with pytest.raises(ValueError, match="prior_mean"):
        CellReadings(float("inf"))
    with pytest.raises(ValueError, match="cell_area_m2"):
        DirtDetectRule(opts, 0.0)
