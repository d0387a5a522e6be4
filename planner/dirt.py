"""The cell-wise Poisson dirt model (the paper's eq. 1, after Hess et al. 2013)
with a Gamma–Poisson posterior under an empirical-Bayes prior, vectorised over cells.

Every pass over a cell is a cleaning event: it reads the dirt that arrived since the previous
pass and leaves the cell clean. A cell's first pass therefore only starts its clock (what it
reads arrived over an unknown time). With passes at t_0 < t_1 < … reading k_1, k_2, …:

    λ̂_c = Σ_{i≥1} k_i / Σ_{i≥1} (t_i − t_{i−1}),   expected dirt at t = λ̂_c · (t − t_last).

Times are in any consistent unit (seconds in the controller); rates are per that unit.

Real vacuums leave some dirt behind (the Create 2's head takes ~80 % in one pass), so a cell
driven over twice within minutes reads the leftover on the second pass.  Read as a fresh
cleaning event, that leftover over a gap of seconds looks like a huge rate.  With
``session_gap`` > 0, a pass within ``session_gap`` of the cell's previous pass continues that
cleaning *session*: its reading adds to the session's, and the session counts (or, if it was
the cell's first, only starts the clock) as one event.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy import special

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class GammaPrior:
    """Gamma(shape ``alpha``, rate ``beta``) over a cell's dirt rate λ."""

    alpha: float
    beta: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.alpha) and self.alpha > 0):
            raise ValueError(f"alpha must be in (0, inf), got {self.alpha}")
        if not (math.isfinite(self.beta) and self.beta > 0):
            raise ValueError(f"beta must be in (0, inf), got {self.beta}")


@dataclass
class DirtModel:
    """Per-cell sufficient statistics of a Poisson dirt process on a grid of ``shape``."""

    shape: tuple[int, int]
    session_gap: float = 0.0
    sum_k: FloatArray = field(init=False, repr=False)
    sum_dt: FloatArray = field(init=False, repr=False)
    last_t: FloatArray = field(init=False, repr=False)
    passes: IntArray = field(init=False, repr=False)
    _history: list[tuple[IntArray, FloatArray, FloatArray]] = field(
        init=False, repr=False, default_factory=list
    )

    def __post_init__(self) -> None:
        if len(self.shape) != 2 or min(self.shape) < 1:
            raise ValueError(f"shape must be (rows >= 1, cols >= 1), got {self.shape}")
        self.shape = (int(self.shape[0]), int(self.shape[1]))
        if not (math.isfinite(self.session_gap) and self.session_gap >= 0):
            raise ValueError(f"session_gap must be in [0, inf), got {self.session_gap!r}")
        # Whether each cell's current session is exposed (its start had a previous pass).
        self._exposed = np.zeros(self.shape, dtype=np.bool_)
        self.sum_k = np.zeros(self.shape)
        self.sum_dt = np.zeros(self.shape)
        self.last_t = np.full(self.shape, np.nan)
        self.passes = np.zeros(self.shape, dtype=np.int64)

    # -- input ----------------------------------------------------------------------------
    def observe(
        self, cells: npt.ArrayLike, t: float | npt.ArrayLike, readings: npt.ArrayLike
    ) -> None:
        """Record one pass per row of ``cells`` ((k, 2) [row, col]) at time(s) ``t`` reading
        ``readings`` dirt counts. A batch may hold several passes of one cell; a pass earlier
        than the cell's last recorded pass is an error (the history is append-only)."""
        rows, cols = self.shape
        c = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        k = c.shape[0]
        times = np.broadcast_to(np.asarray(t, dtype=np.float64), (k,)).copy()
        reads = np.asarray(readings, dtype=np.float64).reshape(-1)
        if reads.shape[0] != k:
            raise ValueError(f"readings must have one value per cell ({k}), got {reads.shape[0]}")
        if k == 0:
            return
        if c[:, 0].min() < 0 or c[:, 0].max() >= rows:
            raise ValueError(f"cells rows must be in [0, {rows - 1}]")
        if c[:, 1].min() < 0 or c[:, 1].max() >= cols:
            raise ValueError(f"cells cols must be in [0, {cols - 1}]")
        if not np.all(np.isfinite(times)):
            raise ValueError("t must be finite")
        if not np.all(np.isfinite(reads)) or reads.min() < 0:
            raise ValueError("readings must be in [0, inf)")
        flat = c[:, 0] * cols + c[:, 1]
        order = np.lexsort((times, flat))  # by cell, then by time: each cell's passes in turn
        f, ts, ks = flat[order], times[order], reads[order]
        last = self.last_t.reshape(-1)
        same_as_prev = np.zeros(k, dtype=np.bool_)
        same_as_prev[1:] = f[1:] == f[:-1]
        prev_t = np.where(same_as_prev, np.roll(ts, 1), last[f])
        if np.any(ts < prev_t):
            bad = int(np.argmax(ts < prev_t))
            r_, c_ = divmod(int(f[bad]), cols)
            raise ValueError(
                f"t {ts[bad]} for cell {(r_, c_)} is before its last pass at {prev_t[bad]}"
            )
        seen = np.isfinite(prev_t)
        if self.session_gap > 0:
            cont = seen & (ts - prev_t <= self.session_gap)
        else:
            cont = np.zeros(k, dtype=np.bool_)
        # A session's first pass is exposed if the cell was passed before (a cell's very first
        # pass only starts the clock); a continuation inherits its session start's status,
        # which is an earlier pass of this batch or, failing that, the stored session.
        exposed = seen & ~cont
        if cont.any():
            idx = np.arange(k)
            start_at = np.maximum.accumulate(np.where(~cont, idx, -1))
            in_batch = (start_at >= 0) & (f[np.maximum(start_at, 0)] == f)
            inherited = np.where(
                in_batch, exposed[np.maximum(start_at, 0)], self._exposed.reshape(-1)[f]
            )
            exposed = np.where(cont, inherited, exposed)
        np.add.at(self.sum_k.reshape(-1), f[exposed], ks[exposed])
        np.add.at(self.sum_dt.reshape(-1), f[exposed], (ts - prev_t)[exposed])
        np.add.at(self.passes.reshape(-1), f, 1)
        last_of_cell = np.ones(k, dtype=np.bool_)
        last_of_cell[:-1] = f[1:] != f[:-1]
        last[f[last_of_cell]] = ts[last_of_cell]
        self._exposed.reshape(-1)[f[last_of_cell]] = exposed[last_of_cell]
        self._history.append((c.copy(), times, reads.copy()))

    @classmethod
    def from_events(
        cls,
        shape: tuple[int, int],
        cells: npt.ArrayLike,
        times: npt.ArrayLike,
        readings: npt.ArrayLike,
        session_gap: float = 0.0,
    ) -> DirtModel:
        """Rebuild a model from a stored history of passes (any order)."""
        model = cls(shape, session_gap=session_gap)
        model.observe(cells, times, readings)
        return model

    def events(self) -> tuple[IntArray, FloatArray, FloatArray]:
        """The history as (cells (k, 2), times (k,), readings (k,)), in observation order."""
        if not self._history:
            return np.zeros((0, 2), dtype=np.int64), np.zeros(0), np.zeros(0)
        cs, ts, ks = zip(*self._history, strict=True)
        return np.vstack(cs), np.concatenate(ts), np.concatenate(ks)

    # -- maximum likelihood (the paper) -----------------------------------------------------
    def rate(self) -> FloatArray:
        """λ̂ per cell: total dirt over total exposure; NaN where there is no exposure yet."""
        out = np.full(self.shape, np.nan)
        ok = self.sum_dt > 0
        out[ok] = self.sum_k[ok] / self.sum_dt[ok]
        return out

    def _elapsed(self, t: float) -> FloatArray:
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t}")
        latest = np.nanmax(self.last_t) if np.any(np.isfinite(self.last_t)) else -math.inf
        if t < latest:
            raise ValueError(f"t must be in [{latest}, inf) (the last recorded pass), got {t}")
        elapsed: FloatArray = t - self.last_t
        return elapsed

    def expected(self, t: float) -> FloatArray:
        """λ̂ × (t − last cleaning): expected dirt per cell at time t; NaN where unknown."""
        return self.rate() * self._elapsed(t)

    # -- Gamma–Poisson posterior -------------------------------------------------------------
    def empirical_prior(self) -> GammaPrior:
        """Method-of-moments Gamma prior across exposed cells.

        With k_c ~ Poisson(λ_c T_c) and λ_c ~ Gamma(α, β): E[k_c/T_c] = m and
        Var(k_c/T_c) = Var(λ) + E[λ] E[1/T_c], so Var(λ) = s² − m · mean(1/T_c). When that is
        not positive (no heterogeneity visible beyond Poisson noise) the prior is made tight:
        Var(λ) = (m / 100)², i.e. α = 10 000.
        """
        ok = self.sum_dt > 0
        n = int(ok.sum())
        if n < 2:
            raise ValueError(
                f"empirical prior needs at least 2 cells with exposure, have {n}; pass prior="
            )
        T = self.sum_dt[ok]
        r = self.sum_k[ok] / T
        m = float(self.sum_k[ok].sum() / T.sum())
        if m <= 0:
            raise ValueError("empirical prior needs some dirt observed; pass prior=")
        s2 = float(np.var(r, ddof=1))
        v = s2 - m * float(np.mean(1.0 / T))
        v = max(v, (m / 100.0) ** 2)
        return GammaPrior(alpha=m * m / v, beta=m / v)

    def posterior(self, prior: GammaPrior | None = None) -> tuple[FloatArray, FloatArray]:
        """Posterior Gamma(alpha, beta) per cell (shape, rate), prior from the data if None."""
        p = prior if prior is not None else self.empirical_prior()
        return p.alpha + self.sum_k, p.beta + self.sum_dt

    def posterior_mean(self, prior: GammaPrior | None = None) -> FloatArray:
        """Posterior mean rate per cell (shrunk toward the fleet-wide rate)."""
        a, b = self.posterior(prior)
        mean: FloatArray = a / b
        return mean

    def posterior_expected(self, t: float, prior: GammaPrior | None = None) -> FloatArray:
        """Posterior mean rate × time since last cleaning; NaN for never-passed cells."""
        return self.posterior_mean(prior) * self._elapsed(t)

    def rate_upper(self, q: float = 0.9, prior: GammaPrior | None = None) -> FloatArray:
        """Upper ``q`` credible bound of each cell's dirt rate λ."""
        if not 0.0 < q < 1.0:
            raise ValueError(f"q must be in (0, 1), got {q}")
        a, b = self.posterior(prior)
        # The gamma quantile (scipy.stats.gamma.ppf is this same function; scipy.stats costs a
        # third of a second to import in every process that plans).
        bound: FloatArray = special.gammaincinv(a, q) / b
        return bound

    def upper(self, t: float, q: float = 0.9, prior: GammaPrior | None = None) -> FloatArray:
        """Upper ``q`` credible bound of expected dirt at t ("dirty with q confidence": the
        cell holds at most this much with probability q). NaN for never-passed cells."""
        return self.rate_upper(q, prior) * self._elapsed(t)
