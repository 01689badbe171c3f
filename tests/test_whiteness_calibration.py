"""False-alarm rates of the residual tests of ``analyse_residuals`` at their nominal levels,
by simulation (white Gaussian residuals; issue 18).

The Ljung-Box test with the chi-squared approximation rejected a white series of 121 samples
(L = 20 lags) 1.4x too often at 0.05 and 2.3x at 0.01; its Monte Carlo calibration must hit
the nominal level. The cross-correlation test (Bonferroni over the 2L+1 lags) called a white
residual correlated with a smooth regressor (height) about 10-30x less often than its level;
with the lags standardised exactly and their union computed for correlated lags it must hit
the nominal level too.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import binom

import parasim_jax  # noqa: F401  (float64)
from parasim_jax.diagnose import analyse_residuals

CHANNELS = ("X", "Y", "Z", "Xdot", "Ydot", "Zdot")


def _interval(p: float, trials: int, conf: float = 0.999) -> tuple[float, float]:
    """Two-sided binomial ``conf`` range of the rejection rate for a true rate ``p``."""
    a = (1 - conf) / 2
    return binom.ppf(a, trials, p) / trials, binom.ppf(1 - a, trials, p) / trials


def _white_analyses(n: int, calls: int, seed: int, **kw):
    rng = np.random.default_rng(seed)
    t = np.arange(n, dtype=float)
    zero = np.zeros((n, len(CHANNELS)))
    for _ in range(calls):
        yield analyse_residuals(t, rng.standard_normal((n, len(CHANNELS))), zero, CHANNELS, **kw), rng


def test_ljung_box_rejects_white_noise_at_its_nominal_rate():
    # 6 channels x 800 records of 121 samples = 4800 white series; level 0.06 over 6 channels is
    # 0.01 per channel, so `white` is False at the per-channel level 0.01
    p, white = [], []
    for ra, _ in _white_analyses(121, 800, seed=181, level=0.06):
        p += [s.whiteness_p for s in ra.stats.values()]
        white += [s.white for s in ra.stats.values()]
        assert all(s.max_lag == 20 for s in ra.stats.values())
    p, white = np.array(p), np.array(white)
    for a in (0.05, 0.01):
        lo, hi = _interval(a, p.size)
        assert lo <= np.mean(p < a) <= hi, (a, np.mean(p < a), (lo, hi))
    lo, hi = _interval(0.01, p.size)
    assert lo <= np.mean(~white) <= hi
    assert np.array_equal(~white, p < 0.01)
    # the p-values of white noise are uniform: also in the middle of the range
    lo, hi = _interval(0.5, p.size)
    assert lo <= np.mean(p < 0.5) <= hi


def test_ljung_box_nominal_rate_on_a_longer_record():
    p = np.array([s.whiteness_p for ra, _ in _white_analyses(600, 300, seed=182) for s in ra.stats.values()])
    for a in (0.05, 0.01):
        lo, hi = _interval(a, p.size)
        assert lo <= np.mean(p < a) <= hi, (a, np.mean(p < a), (lo, hi))


def test_cross_correlation_false_alarms_are_at_the_nominal_rate():
    # white residuals against a smooth regressor (the height of a steady descent) and a
    # random-walk wind; level 0.6 over 6 channels x 2 regressors is 0.05 per test
    n, a = 121, 0.05
    t = np.arange(n, dtype=float)
    height = 1000.0 - 8.0 * t
    rng = np.random.default_rng(183)
    hits = {"height": [], "wind_x": []}
    zero = np.zeros((n, len(CHANNELS)))
    for _ in range(100):
        wind = 3.0 + np.cumsum(0.2 * rng.standard_normal(n))
        ra = analyse_residuals(t, rng.standard_normal((n, len(CHANNELS))), zero, CHANNELS,
                               {"height": height, "wind_x": wind}, level=12 * a)
        for u in hits:
            hits[u] += [ra.xcorr[c][u]["correlated"] for c in CHANNELS]
    for u, h in hits.items():
        rate = float(np.mean(h))
        lo, hi = _interval(a, len(h))
        assert lo <= rate <= hi, (u, rate, (lo, hi))
