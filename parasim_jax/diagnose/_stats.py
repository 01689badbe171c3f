"""Small statistics helpers (NumPy; no SciPy dependency in the library)."""

from __future__ import annotations

import math

import numpy as np
from jax.scipy.special import gammaincc

# the sample cross-correlation, written once in the estimate layer (the study's Fig. 24 uses it too)
from ..estimate._xcorr import ccf as ccf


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


def ljung_box(r: np.ndarray, n: int) -> tuple[float, int]:
    """Ljung-Box portmanteau statistic of autocorrelations ``r_1 .. r_L`` (``r[0]`` is lag 0)."""
    L = r.size - 1
    k = np.arange(1, L + 1)
    return float(n * (n + 2) * np.sum(r[1:] ** 2 / (n - k))), L


# --- Ljung-Box p-value calibrated by Monte Carlo ------------------------------------------------
#
# The chi-squared approximation of the Ljung-Box statistic is poor in the tail for the record
# lengths of a descent (n ~ 100-600 samples with L = 20 lags): measured over 200 000 white
# Gaussian series of n = 121, L = 20, P(Q > chi2_{20}(1 - a)) is 1.4 a at a = 0.05, 2.3 a at
# a = 0.01 and 4.6 a at a = 0.01/6 (n = 600: 1.10 a, 1.31 a, 1.69 a). Q has the right mean but
# a larger variance (51 instead of 40 at n = 121) and a heavier tail (sums of products of
# normals); matching two or three moments with a scaled chi-squared still rejects 1.6-2.3x too
# often at 0.01/6. The null distribution of Q for white Gaussian noise depends only on (n, L)
# (Q is invariant to the noise's mean and scale), so it is simulated once per (n, L) and cached.

#: White Gaussian series simulated per (n, L) for the Ljung-Box null (fewer for long records:
#: ``max(20 000, min(100 000, 2.4e8 / (n L)))``).
LB_N_SIM = 100_000
_LB_NULL: dict = {}


def _lb_null(n: int, L: int):
    key = (int(n), int(L))
    if key not in _LB_NULL:
        n_sim = int(max(20_000, min(LB_N_SIM, 2.4e8 // (n * L))))
        rng = np.random.default_rng([20261216, n, L])
        k = np.arange(1, L + 1)
        w = (n * (n + 2) / (n - k)).astype(np.float64)
        chunk = max(1, 2_000_000 // n)
        out = []
        for i in range(0, n_sim, chunk):
            X = rng.standard_normal((min(chunk, n_sim - i), n), dtype=np.float32)
            X -= X.mean(axis=1, keepdims=True)
            den = np.einsum("ij,ij->i", X, X)
            q = np.zeros(X.shape[0])
            for j, kk in enumerate(k):
                r = np.einsum("ij,ij->i", X[:, : n - kk], X[:, kk:]) / den
                q += w[j] * r.astype(np.float64) ** 2
            out.append(q)
        q = np.sort(np.concatenate(out))
        K = max(50, n_sim // 100)  # exponential tail fitted to the top 1 %
        u = float(q[n_sim - K])
        beta = float(np.mean(q[n_sim - K:] - u))
        _LB_NULL[key] = (q, K, u, beta)
    return _LB_NULL[key]


def ljung_box_p(Q: float, n: int, L: int) -> float:
    """p-value ``P(Q_white >= Q)`` of a Ljung-Box statistic over ``L`` lags of ``n`` samples,
    for white Gaussian noise, by Monte Carlo (cached per ``(n, L)``; the first call for a new
    ``(n, L)`` takes about a second).

    ``p = (1 + #{Q_sim >= Q}) / (N + 1)`` while at least 1 % of the ``N`` simulated series
    (``N`` = 100 000 at n = 121, L = 20) reach ``Q``; beyond, an exponential tail fitted to the
    top 1 % (peaks over threshold), so that very small p-values stay finite and ordered (they
    are approximate; decisions at the usual levels, >= 1e-3, use the empirical part or the first
    e-fold of the tail). Replaces the chi-squared approximation, which rejects a white series of
    121 samples 4.6 times too often at 0.01/6 (see the comment above).
    """
    if not np.isfinite(Q):
        return 0.0
    q, K, u, beta = _lb_null(n, L)
    N = q.size
    cnt = N - int(np.searchsorted(q, Q, side="left"))
    if cnt >= K:
        return (1 + cnt) / (N + 1)
    return K / (N + 1) * math.exp(-(Q - u) / beta) if beta > 0 else 1.0 / (N + 1)


# --- cross-correlation: the largest of 2L + 1 correlated lags ----------------------------------
#
# Bonferroni over the 2L + 1 lags is very conservative for the regressors of a descent: height,
# time and a random-walk wind are smooth, so the correlations at neighbouring lags are almost
# the same number. Measured (white residual, n = 121, L = 20, 1000 series each, level 0.05):
# Bonferroni rejects 0.08 a (height ramp), 0.14 a (random-walk wind), 0.5 a (white regressor),
# 0.1 a (a periodic heading). Here each lag is standardised exactly (for a white Gaussian
# residual and a fixed regressor, the correlation with the lag's centred regressor vector is
# the cosine of a uniformly random direction: ``P(|c| > c0) = I_{1-c0^2}((n-2)/2, 1/2)``), and
# the probability that any of the lags exceeds is computed for Gaussian lags with the lags'
# correlation matrix R at the marginal's equivalent normal quantile z, by importance sampling
# from the union (Naiman & Priebe 2001; "ALOE", Owen, Maximov & Chertkov 2019): draw a lag k
# uniformly, Z_k beyond +-z, the other lags from their conditional normal given Z_k; then
# ``P(U A_k) = sum_k P(A_k) * E[1 / #{j: |Z_j| > z}]``, unbiased, with a relative error below
# ``sqrt(m / n_draws)`` however correlated the lags are (1000 draws, fixed seed: reproducible).

#: Importance-sampling draws of :func:`ccf_max_p`.
CCF_DRAWS = 1000


def _jitted(name):
    """The jax special functions this module needs, compiled once (op-by-op dispatch of
    ``betainc`` costs milliseconds a call)."""
    if name not in _JIT:
        import jax
        from jax.scipy.special import betainc, ndtri

        _JIT.update(betainc=jax.jit(betainc), ndtri=jax.jit(ndtri))
    return _JIT[name]


_JIT: dict = {}


def _union_draws(R: np.ndarray, draws: int, seed: int):
    """The random parts of :func:`union_p` that do not depend on ``z``: the lag of each draw,
    the uniforms of its tail value and sign, and ``Z0 ~ N(0, R)``."""
    m = R.shape[0]
    try:  # R of a smooth regressor is near singular: a 1e-9 jitter (a relative change of 1e-9)
        Lf = np.linalg.cholesky(R + 1e-9 * np.eye(m))
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(0.5 * (R + R.T))
        Lf = V * np.sqrt(np.clip(w, 0.0, None))
    rng = np.random.default_rng(seed)
    k = rng.integers(0, m, draws)
    u = rng.random(draws)
    sign = np.where(rng.random(draws) < 0.5, 1.0, -1.0)
    Z0 = rng.standard_normal((draws, m)) @ Lf.T
    return k, u, sign, Z0, R[k], Z0[np.arange(draws), k]


def union_p(R: np.ndarray, z: float, draws: int = CCF_DRAWS, seed: int = 0, _draws=None) -> float:
    """``P(max_k |Z_k| > z)`` for ``Z ~ N(0, R)``, ``R`` a correlation matrix (m, m), by
    importance sampling from the union (see the comment above); relative error below
    ``sqrt(m / draws)``. ``_draws``: the cached :func:`_union_draws` of ``R``."""
    m = R.shape[0]
    p1 = math.erfc(z / math.sqrt(2))  # P(|Z_k| > z)
    if m == 1 or p1 == 0.0:
        return min(1.0, m * p1)
    k, u, sign, Z0, Rk, Z0k = _union_draws(R, draws, seed) if _draws is None else _draws
    # |Z_k| beyond z: the normal tail by inverse CDF
    zk = sign * -np.asarray(_jitted("ndtri")(u * 0.5 * p1))
    Z = Z0 + Rk * (zk - Z0k)[:, None]
    hits = np.sum(np.abs(Z) > z, axis=1)
    hits[hits == 0] = 1  # Z_k = +-x > z exceeds by construction (guard against rounding)
    return float(min(1.0, m * p1 * np.mean(1.0 / hits)))


#: Per regressor (its centred samples' bytes and the lags): the lag vectors and the draws of
#: the union, which do not depend on the residual (a diagnosis tests each regressor against
#: 6 channels and several fits). At most 512 entries.
_CCF_CACHE: dict = {}


def _ccf_lags(uc: np.ndarray, max_lag: int):
    import hashlib

    key = (hashlib.sha1(uc.tobytes()).hexdigest(), uc.size, int(max_lag))
    hit = _CCF_CACHE.get(key)
    if hit is not None:
        return hit
    n = uc.size
    lags = np.arange(-max_lag, max_lag + 1)
    M = np.zeros((lags.size, n))
    for i, k in enumerate(lags):
        if k >= 0:
            M[i, k:] = uc[: n - k]
        else:
            M[i, : n + k] = uc[-k:]
    M -= M.mean(axis=1, keepdims=True)
    nrm = np.linalg.norm(M, axis=1)
    ok = nrm > 1e-12 * float(np.max(nrm))
    Mh = M[ok] / nrm[ok][:, None]
    R = Mh @ Mh.T
    out = (Mh, lags[ok], R, _union_draws(R, CCF_DRAWS, 0) if int(np.sum(ok)) > 1 else None)
    if len(_CCF_CACHE) >= 512:
        _CCF_CACHE.pop(next(iter(_CCF_CACHE)))
    _CCF_CACHE[key] = out
    return out


def ccf_max_p(e: np.ndarray, u: np.ndarray, max_lag: int) -> tuple[float, int]:
    """p-value of the largest standardised cross-correlation of a residual ``e`` with a
    regressor ``u`` over lags ``-max_lag .. max_lag``, for a white Gaussian residual
    independent of ``u`` (``u`` fixed), and the lag of that largest correlation.

    Exact per lag; the union over the correlated lags for Gaussian lags with their correlation
    matrix (:func:`union_p`; see the comment above). Returns ``(1.0, 0)`` for a constant ``e``
    or ``u``.

    A different statistic from the per-lag white-noise bound ``z / sqrt(N)`` of
    :func:`parasim_jax.estimate._xcorr.cross_correlation` (the study's Fig. 24): that bound
    holds for each lag on its own; this p-value is of the largest of the ``2 L + 1`` lags.
    Both judge the same correlations (:func:`ccf`).
    """
    e = np.asarray(e, dtype=float)
    u = np.asarray(u, dtype=float)
    n = e.size
    ec = e - e.mean()
    uc = u - u.mean()
    ne = float(np.linalg.norm(ec))
    if ne == 0 or float(np.linalg.norm(uc)) == 0:
        return 1.0, 0
    Mh, lags, R, draws = _ccf_lags(uc, max_lag)
    c = Mh @ ec / ne  # cosines: the exact standardised correlations
    i = int(np.argmax(np.abs(c)))
    c0 = min(float(abs(c[i])), 1.0)
    P = float(_jitted("betainc")((n - 2) / 2.0, 0.5, max(1.0 - c0 * c0, 0.0)))
    if P <= 0.0:
        return 0.0, int(lags[i])
    if lags.size == 1 or P >= 1.0:
        return min(1.0, P), int(lags[i])
    z = -float(_jitted("ndtri")(P / 2))
    return union_p(R, z, _draws=draws), int(lags[i])
