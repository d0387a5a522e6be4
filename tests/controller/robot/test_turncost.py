"""What a turn costs is learned from tours driven to their end (controller.robot.turncost)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.robot.turncost import MAX_TURN_S, MEMORY_TURNS, MIN_TURNS, TurnCost, store_key

tours = st.lists(
    st.tuples(
        st.integers(0, 400),  # moves
        st.integers(0, 200),  # turns
        st.floats(0.0, 60.0),  # dwell seconds
        st.floats(-20.0, 400.0),  # seconds over moves and dwell (may be under: a short cut)
    ),
    max_size=12,
)


@given(st.floats(0.0, MAX_TURN_S), tours)
def test_the_cost_stays_in_range_and_counts_only_tours_with_turns(
    prior: float, drives: list[tuple[int, int, float, float]]
) -> None:
    tc = TurnCost(prior_s=prior)
    counted = 0
    for moves, turns, dwell, over in drives:
        elapsed = moves * 0.75 + dwell + over
        took = tc.add(elapsed, moves, 0.75, dwell, turns)
        assert took == (turns >= MIN_TURNS and elapsed > 0)
        counted += took
        assert 0.0 <= tc.seconds <= MAX_TURN_S
    assert tc.tours == counted
    if counted == 0:
        assert tc.seconds == pytest.approx(prior)


@given(st.floats(0.0, MAX_TURN_S), st.floats(0.0, MAX_TURN_S), st.integers(MIN_TURNS, 200))
def test_tours_that_each_lose_the_same_per_turn_teach_that_figure(
    prior: float, per_turn: float, turns: int
) -> None:
    tc = TurnCost(prior_s=prior)
    for _ in range(200):
        tc.add(300 * 0.75 + 12.0 + per_turn * turns, 300, 0.75, 12.0, turns)
    # The prior is worth 20 turns against 200 tours' worth of them: all it can still pull.
    pull = 20 * abs(prior - per_turn) / (20 + min(200 * turns, MEMORY_TURNS))
    assert tc.seconds == pytest.approx(per_turn, abs=pull + 1e-9)


def test_the_survey_then_the_clean() -> None:
    # Measured shape (experiment run 0, arm c): 60, 90 and 96 turns, 50-100 s over the plan.
    tc = TurnCost(prior_s=1.0)
    assert tc.seconds == 1.0
    assert not tc.add(30.0, 20, 0.75, 0.0, 3)  # a short sweep says nothing about turns
    for moves, turns, over in ((193, 60, 49.0), (191, 90, 98.0), (243, 96, 93.0)):
        assert tc.add(moves * 0.75 + over, moves, 0.75, 0.0, turns)
    assert tc.seconds == pytest.approx((20 * 1.0 + 240.0) / (20 + 246))
    # A tour held up far beyond its turns counts at most MAX_TURN_S a turn.
    tc2 = TurnCost()
    tc2.add(10_000.0, 10, 0.75, 0.0, 10)
    assert tc2.seconds == pytest.approx(MAX_TURN_S * 10 / 30)


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"prior_s": -0.1}, "prior_s"),
        ({"prior_s": float("nan")}, "prior_s"),
        ({"prior_s": MAX_TURN_S + 1}, "prior_s"),
        ({"prior_turns": 0.0}, "prior_turns"),
    ],
)
def test_bad_settings_name_themselves(kwargs: dict[str, float], word: str) -> None:
    with pytest.raises(ValueError, match=word):
        TurnCost(**kwargs)


def test_what_is_kept_is_taken_up_again_and_garbage_is_not() -> None:
    tc = TurnCost(prior_s=1.0)
    for _ in range(3):
        tc.add(200 * 0.75 + 60.0, 200, 0.75, 0.0, 50)
    again = TurnCost(prior_s=1.0)
    assert again.restore(tc.to_json()) and again.seconds == tc.seconds and again.tours == 3
    for bad in (None, [], {"turns": 1}, {"overhead_s": "x", "turns": 1, "tours": 1},
                {"overhead_s": -1.0, "turns": 10, "tours": 1},
                {"overhead_s": 1e9, "turns": 10, "tours": 1},
                {"overhead_s": 1.0, "turns": float("nan"), "tours": 1},
                {"overhead_s": 1.0, "turns": 10 * MEMORY_TURNS, "tours": 1}):  # fmt: skip
        fresh = TurnCost(prior_s=1.0)
        assert not fresh.restore(bad) and fresh.seconds == 1.0, bad
    assert store_key(0.3, 0.4) == "turn_cost/0.300m/0.400m_s"


def test_old_tours_weigh_less_once_memory_is_full() -> None:
    tc = TurnCost(prior_s=0.0)
    for _ in range(200):
        tc.add(100 * 0.75 + 3.0 * 50, 100, 0.75, 0.0, 50)  # 3 s a turn, for 10,000 turns
    assert tc.turns == MEMORY_TURNS and tc.seconds == pytest.approx(3.0, rel=0.01)
    for _ in range(200):
        tc.add(100 * 0.75 + 1.0 * 50, 100, 0.75, 0.0, 50)  # the robot got quicker
    assert tc.seconds < 1.5
