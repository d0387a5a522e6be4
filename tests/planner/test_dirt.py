"""On simulated data, the Poisson dirt model is unbiased, sharper with exposure, and calibrated."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from planner.dirt import DirtModel, GammaPrior

SHAPE = (40, 50)  # 2000 cells


def simulate(passes: int, seed: int) -> tuple[DirtModel, np.ndarray, float]:
    rng = np.random.default_rng(seed)
    lam = rng.gamma(2.0, 0.5, size=SHAPE)  # heterogeneous rates, mean 1 per time unit
    cells = np.argwhere(np.ones(SHAPE, dtype=bool))
    model = DirtModel(SHAPE)
    model.observe(cells, 0.0, rng.poisson(5.0, size=len(cells)))  # first pass: clock only
    t = np.zeros(len(cells))
    for _ in range(passes):
        dt = rng.uniform(0.5, 2.0, size=len(cells))  # cells cleaned at different times
        t = t + dt
        model.observe(cells, t, rng.poisson(lam.ravel() * dt))
    return model, lam, float(t.max())


def test_first_pass_only_starts_the_clock() -> None:
    m = DirtModel((1, 2))
    m.observe([[0, 0]], 10.0, [99])
    assert np.isnan(m.rate()).all()
    m.observe([[0, 0], [0, 0]], [12.0, 16.0], [4, 2])  # two passes in one batch
    assert m.rate()[0, 0] == pytest.approx(6 / 6)
    assert m.expected(20.0)[0, 0] == pytest.approx(4.0)
    assert np.isnan(m.expected(20.0)[0, 1])


def test_unbiased_over_many_cells() -> None:
    model, lam, _ = simulate(passes=3, seed=1)
    rate = model.rate()
    # per-cell noise averages out: the mean estimate sits within 3 standard errors
    se = np.std(rate - lam) / np.sqrt(lam.size)
    assert abs(float(np.mean(rate - lam))) < 3 * se


def test_error_shrinks_with_exposure() -> None:
    errs = []
    for passes in (1, 4, 16):
        model, lam, _ = simulate(passes, seed=2)
        errs.append(float(np.sqrt(np.mean((model.rate() - lam) ** 2))))
    assert errs[0] > errs[1] > errs[2]
    # and the posterior mean is better than the raw estimate when data are few
    model, lam, _ = simulate(1, seed=2)
    post = float(np.sqrt(np.mean((model.posterior_mean() - lam) ** 2)))
    assert post < errs[0]


@pytest.mark.parametrize("passes", [1, 5])
def test_upper_bound_covers_about_ninety_percent(passes: int) -> None:
    model, lam, t = simulate(passes, seed=3)
    cover = float(np.mean(lam <= model.rate_upper(0.9)))
    assert 0.85 <= cover <= 0.95
    later = t + 3.0
    assert np.all(model.upper(later, 0.9) >= model.posterior_expected(later))


def test_empirical_prior_recovers_population() -> None:
    model, _, _ = simulate(passes=10, seed=4)
    prior = model.empirical_prior()
    assert prior.alpha / prior.beta == pytest.approx(1.0, rel=0.1)  # population mean
    assert prior.alpha / prior.beta**2 == pytest.approx(0.5, rel=0.3)  # population variance


def test_from_events_rebuilds_the_same_model() -> None:
    model, _, t = simulate(passes=3, seed=5)
    cells, times, reads = model.events()
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(times))  # the store may hand them back in any order
    back = DirtModel.from_events(SHAPE, cells[perm], times[perm], reads[perm])
    assert np.allclose(back.rate(), model.rate())
    assert np.array_equal(back.last_t, model.last_t)
    assert np.allclose(
        back.upper(t + 1, prior=GammaPrior(2, 2)), model.upper(t + 1, prior=GammaPrior(2, 2))
    )


def test_bad_input() -> None:
    m = DirtModel((2, 2))
    with pytest.raises(ValueError, match="rows"):
        m.observe([[2, 0]], 0.0, [1])
    with pytest.raises(ValueError, match="readings"):
        m.observe([[0, 0]], 0.0, [-1])
    m.observe([[0, 0]], 5.0, [0])
    with pytest.raises(ValueError, match="before its last pass"):
        m.observe([[0, 0]], 4.0, [0])
    with pytest.raises(ValueError, match="t must be in"):
        m.expected(1.0)
    with pytest.raises(ValueError, match="at least 2 cells"):
        m.posterior()
    with pytest.raises(ValueError, match="q must be"):
        m.rate_upper(1.0, prior=GammaPrior(1, 1))


# --- cleaning sessions: passes minutes apart are one cleaning, not a burst of new dirt --------


def test_leftover_read_on_a_second_pass_is_not_a_rate() -> None:
    # The vacuum takes 80 % on the first pass; the second pass 100 s later reads the rest.
    # Without sessions that leftover (20) over 100 s reads as a rate 36x the truth.
    naive = DirtModel((1, 1))
    merged = DirtModel((1, 1), session_gap=600.0)
    for m in (naive, merged):
        m.observe([[0, 0], [0, 0]], [0.0, 100.0], [80, 20])
    assert naive.rate()[0, 0] == pytest.approx(0.2)
    assert np.isnan(merged.rate()[0, 0])  # one session, and the cell's first: clock only
    # A night later (3600 s) the next session reads the night's 100 units over two passes.
    merged.observe([[0, 0], [0, 0]], [3700.0, 3800.0], [80, 20])
    assert merged.rate()[0, 0] == pytest.approx(100.0 / 3700.0)
    assert merged.expected(7400.0)[0, 0] == pytest.approx(100.0 / 3700.0 * 3600.0)


def test_session_gap_validated() -> None:
    with pytest.raises(ValueError, match="session_gap"):
        DirtModel((1, 1), session_gap=-1.0)


@given(
    st.lists(
        st.tuples(st.integers(0, 2), st.floats(0.0, 5000.0), st.integers(0, 50)),
        min_size=1,
        max_size=40,
    ),
    st.sampled_from([0.0, 50.0, 600.0]),
)
def test_sessions_same_in_one_batch_or_one_by_one(
    passes: list[tuple[int, float, int]], gap: float
) -> None:
    passes = sorted(passes, key=lambda p: p[1])
    cells = [[0, c] for c, _, _ in passes]
    times = [t for _, t, _ in passes]
    reads = [k for _, _, k in passes]
    batch = DirtModel((1, 3), session_gap=gap)
    batch.observe(cells, times, reads)
    single = DirtModel((1, 3), session_gap=gap)
    for c, t, k in zip(cells, times, reads, strict=True):
        single.observe([c], t, [k])
    np.testing.assert_allclose(batch.sum_k, single.sum_k)
    np.testing.assert_allclose(batch.sum_dt, single.sum_dt)
    np.testing.assert_array_equal(batch.passes, single.passes)
    # Pooled totals never exceed what was read, and exposure never exceeds the time span.
    assert batch.sum_k.sum() <= sum(reads) + 1e-9
    assert batch.sum_dt.sum() <= 3 * (max(times) - min(times)) + 1e-9
