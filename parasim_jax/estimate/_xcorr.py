"""The normalised cross-correlation of a residual with an input (Ljung's residual test), written once.

:func:`ccf` is the estimate itself; :func:`cross_correlation` checks its inputs and adds the
lags in seconds and the white-noise bound ``z / sqrt(N)`` (the study's Fig. 24). The
diagnosis (``parasim_jax.diagnose``) uses :func:`ccf` too, and judges its largest lag by a
different statistic, the p-value of the maximum over the correlated lags
(``diagnose._stats.ccf_max_p``), not by this per-lag bound.
"""

from __future__ import annotations

import dataclasses
import math
import statistics

import numpy as np


def ccf(e: np.ndarray, u: np.ndarray, max_lag: int) -> np.ndarray:
    """Sample cross-correlation ``r_eu(k) = sum_t e(t + k) u(t) / (N s_e s_u)`` for
    ``k = -max_lag .. max_lag`` (positive k: the residual follows the regressor)."""
    e = np.asarray(e, dtype=float) - np.mean(e)
    u = np.asarray(u, dtype=float) - np.mean(u)
    n = e.size
    den = math.sqrt(float(np.dot(e, e)) * float(np.dot(u, u)))
    out = np.zeros(2 * max_lag + 1)
    if den == 0:
        return out
    for i, k in enumerate(range(-max_lag, max_lag + 1)):
        out[i] = np.dot(e[k:], u[: n - k]) / den if k >= 0 else np.dot(e[: n + k], u[-k:]) / den
    return out


@dataclasses.dataclass(frozen=True)
class CrossCorrelation:
    """A normalised cross-correlation estimate with its white-noise confidence bound.

    Attributes:
        lags_s: lags ``tau`` [s], ``(2 L + 1,)``, symmetric about 0. Positive ``tau``: the
            second signal (the error) *follows* the first (the input).
        r: ``r_ue(tau)``, ``(2 L + 1,)``, in ``[-1, 1]``.
        bound: the confidence bound ``z / sqrt(N)`` (``2.58 / sqrt(N)`` at 99 %).
        n: N, the number of samples.
        dt: the sample interval [s].
        confidence: the two-sided confidence level of ``bound``.
    """

    lags_s: np.ndarray
    r: np.ndarray
    bound: float
    n: int
    dt: float
    confidence: float

    @property
    def fraction_outside(self) -> float:
        """Share of the lags where ``|r| > bound``."""
        return float(np.mean(np.abs(self.r) > self.bound))

    @property
    def peak_lag_s(self) -> float:
        """The lag of the largest ``|r|`` [s]."""
        return float(self.lags_s[int(np.argmax(np.abs(self.r)))])


def cross_correlation(u, e, dt: float = 1.0, max_lag: int | None = None, confidence: float = 0.99) -> CrossCorrelation:
    """Normalised cross-correlation of an input ``u`` and an error ``e`` (residual test).

    ``r_ue(tau) = sum_k u~(k) e~(k + tau) / (N s_u s_e)``, where ``u~ = u - mean(u)``,
    ``e~ = e - mean(e)``, ``s`` are the (1/N) standard deviations and the sum runs over the
    ``N - |tau|`` overlapping samples (the biased estimate, so ``|r| <= 1``). If ``u`` and
    ``e`` are independent and at least one is white, each ``r(tau)`` is approximately
    normal with standard deviation ``1 / sqrt(N)``, so ``|r| <= z / sqrt(N)`` (``z = 2.58``
    for 99 %) at most lags; a model that has captured the input's effect leaves its error
    uncorrelated with the input (Ljung, *System Identification*, Sec. 16.6).
    The estimate is :func:`ccf` ``(e, u, max_lag)``.

    Args:
        u, e: equally long 1-D series on a uniform time grid.
        dt: sample interval [s].
        max_lag: largest lag in samples (default ``N // 2``, capped at ``N - 1``).
        confidence: two-sided confidence level of the bound (0.99).

    Raises:
        ValueError: different lengths, fewer than 3 samples, non-finite values, a constant
            series, a bad ``dt``, ``max_lag`` or ``confidence``.
    """
    u, e = np.asarray(u, dtype=float).ravel(), np.asarray(e, dtype=float).ravel()
    if u.shape != e.shape:
        raise ValueError(f"cross_correlation: u has {u.size} samples, e has {e.size}")
    n = u.size
    if n < 3:
        raise ValueError(f"cross_correlation: needs at least 3 samples, got {n}")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(e))):
        raise ValueError("cross_correlation: u and e must be finite")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"cross_correlation: dt must be a positive number of seconds, got {dt}")
    if not 0 < confidence < 1:
        raise ValueError(f"cross_correlation: confidence must be in (0, 1), got {confidence}")
    max_lag = n // 2 if max_lag is None else int(max_lag)
    if max_lag < 0:
        raise ValueError(f"cross_correlation: max_lag must be >= 0, got {max_lag}")
    max_lag = min(max_lag, n - 1)
    ut, et = u - u.mean(), e - e.mean()
    su, se = float(np.sqrt(np.mean(ut**2))), float(np.sqrt(np.mean(et**2)))
    if su == 0 or se == 0:
        raise ValueError("cross_correlation: a constant series has no correlation (zero variance)")
    lags = np.arange(-max_lag, max_lag + 1)
    r = ccf(e, u, max_lag)
    z = statistics.NormalDist().inv_cdf(0.5 + confidence / 2)
    return CrossCorrelation(lags_s=lags * float(dt), r=r, bound=float(z / math.sqrt(n)), n=n, dt=float(dt),
                            confidence=float(confidence))
