"""Small statistics helpers (NumPy; no SciPy dependency in the library)."""

from __future__ import annotations

import math

import numpy as np
from jax.scipy.special import gammaincc


def chi2_sf(x: float, dof: float) -> float:
    """Upper tail ``P(X > x)`` of a chi-squared variable with ``dof`` degrees of freedom."""
    if not np.isfinite(x):
        return 0.0
    if x <= 0:
        return 1.0
    return float(gammaincc(0.5 * dof, 0.5 * x))


def norm_isf(p: float) -> float:
    """``z`` with ``P(N(0,1) > z) = p`` (Acklam's rational approximation refined by one
    Newton step; absolute error < 1e-9 for ``1e-300 < p < 0.5``)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    q = min(p, 1.0 - p)
    # lower-tail quantile of q (negative), Acklam 2003
    a = (-3.969683028665376e01, 2.209460984245205e02, -2.759285104469687e02, 1.383577518672690e02,
         -3.066479806614716e01, 2.506628277459239e00)
    b = (-5.447609879822406e01, 1.615858368580409e02, -1.556989798598866e02, 6.680131188771972e01,
         -1.328068155288572e01)
    c = (-7.784894002430293e-03, -3.223964580411365e-01, -2.400758277161838e00, -2.549732539343734e00,
         4.374664141464968e00, 2.938163982698783e00)
    d = (7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e00, 3.754408661907416e00)
    if q < 0.02425:
        t = math.sqrt(-2 * math.log(q))
        x = (((((c[0] * t + c[1]) * t + c[2]) * t + c[3]) * t + c[4]) * t + c[5]) / \
            ((((d[0] * t + d[1]) * t + d[2]) * t + d[3]) * t + 1)
    else:
        t = q - 0.5
        r = t * t
        x = (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) * t / \
            (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1)
    e = 0.5 * math.erfc(-x / math.sqrt(2)) - q
    x = x - e * math.sqrt(2 * math.pi) * math.exp(x * x / 2)
    return -x if p < 0.5 else x


def noise_sigma(e: np.ndarray) -> float:
    """Robust white-noise standard deviation of a residual series from its first differences.

    ``1.4826 MAD(diff e) / sqrt 2``: differencing removes slow model errors (drifts, trends),
    which are what a missing effect leaves, so this estimates the measurement noise even
    from a model that does not fit. Exact (in expectation) for white Gaussian noise.
    """
    d = np.diff(np.asarray(e, dtype=float))
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2.0))


def acf(x: np.ndarray, max_lag: int) -> np.ndarray:
    """Sample autocorrelation ``r_0 .. r_max_lag`` (biased estimator, ``r_0 = 1``)."""
    x = np.asarray(x, dtype=float) - np.mean(x)
    n = x.size
    den = float(np.dot(x, x))
    if den == 0:
        return np.zeros(max_lag + 1)
    return np.array([np.dot(x[: n - k], x[k:]) / den for k in range(max_lag + 1)])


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


def ljung_box(r: np.ndarray, n: int) -> tuple[float, int]:
    """Ljung-Box portmanteau statistic of autocorrelations ``r_1 .. r_L`` (``r[0]`` is lag 0)."""
    L = r.size - 1
    k = np.arange(1, L + 1)
    return float(n * (n + 2) * np.sum(r[1:] ** 2 / (n - k))), L
