"""Small, documented signal rules shared by the log reader, the dataset checks, the descent fit and
the diagnosis: robust spikes, local derivatives, change points, residual periodicity.

Each works on one sensor's own (possibly irregular) time stamps, in O(n) memory, so a 1e6-row
log never allocates anything of size n x n.
"""

from __future__ import annotations

import numpy as np

#: Consistency constant of the median absolute deviation for Gaussian noise (MAD * 1.4826 = sigma).
MAD_TO_SIGMA = 1.4826
#: :func:`spikes` clips values to +-GROSS: its local fits sum x times powers of time, which a
#: value near the float limit (one 1e308 cell) would overflow to inf/NaN, hiding every spike;
#: clipped, such a value is still a spike (no change for values below it).
GROSS = 1e9


def rolling_median(x: np.ndarray, half: int) -> np.ndarray:
    """Median of ``x[i - half : i + half + 1]`` (windows shrink at the ends)."""
    n = x.shape[0]
    if n == 0 or half < 1:
        return x.copy()
    h = min(half, (n - 1) // 2)
    if h < 1:
        return np.full_like(x, np.median(x))
    w = np.lib.stride_tricks.sliding_window_view(x, 2 * h + 1)
    out = np.empty_like(x)
    out[h:n - h] = np.median(w, axis=1)
    for i in range(h):  # the ends: shrinking windows
        out[i] = np.median(x[: i + h + 1])
        out[n - 1 - i] = np.median(x[n - 1 - i - h:])
    return out


def local_fit(t: np.ndarray, x: np.ndarray, half_width_s: float, weights: np.ndarray | None = None,
              chunk: int = 1024) -> np.ndarray:
    """The value at each sample of the (weighted) least-squares quadratic through the samples
    within ``+- half_width_s`` of it (O(n) by cumulative sums; irregular spacing allowed).

    A quadratic follows a climb, a descent and the curvature of a deceleration, so only
    what changes faster than the window (a spike, or a jump in acceleration) leaves a
    residual. Where a window has fewer than 3 weighted samples, the line (or the sample's
    own value) is used.
    """
    n = t.shape[0]
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=float)
    if n > chunk:  # moments about a chunk's own origin keep the cancellation small
        out = np.empty(n)
        lo = np.searchsorted(t, t - half_width_s, side="left")
        hi = np.searchsorted(t, t + half_width_s, side="right")
        for a in range(0, n, chunk):
            b = min(a + chunk, n)
            ea, eb = int(lo[a]), int(hi[b - 1])
            xm = float(np.mean(x[a:b]))
            out[a:b] = xm + local_fit(t[ea:eb], x[ea:eb] - xm, half_width_s, w[ea:eb], chunk=eb - ea + 1)[a - ea:b - ea]
        return out
    lo = np.searchsorted(t, t - half_width_s, side="left")
    hi = np.searchsorted(t, t + half_width_s, side="right")
    # centre each window's times on its own sample: s = t_j - t_i, so the fit's value at the
    # sample is the constant term; sums of s^k come from sums of t^k by the binomial expansion
    tc = (t - t[0]) / max(half_width_s, 1e-12)
    xw = np.where(w > 0, x, 0.0)
    cs = {k: np.concatenate([[0.0], np.cumsum(w * tc**k)]) for k in range(5)}
    cx = {k: np.concatenate([[0.0], np.cumsum(w * xw * tc**k)]) for k in range(3)}
    S = {k: cs[k][hi] - cs[k][lo] for k in range(5)}
    X = {k: cx[k][hi] - cx[k][lo] for k in range(3)}
    a = tc
    # moments about the sample: M_k = sum w (t - a)^k
    M0 = S[0]
    M1 = S[1] - a * S[0]
    M2 = S[2] - 2 * a * S[1] + a * a * S[0]
    M3 = S[3] - 3 * a * S[2] + 3 * a * a * S[1] - a**3 * S[0]
    M4 = S[4] - 4 * a * S[3] + 6 * a * a * S[2] - 4 * a**3 * S[1] + a**4 * S[0]
    B0 = X[0]
    B1 = X[1] - a * X[0]
    B2 = X[2] - 2 * a * X[1] + a * a * X[0]
    # solve [[M0 M1 M2][M1 M2 M3][M2 M3 M4]] c = [B0 B1 B2] for c0 by Cramer's rule
    det = M0 * (M2 * M4 - M3 * M3) - M1 * (M1 * M4 - M3 * M2) + M2 * (M1 * M3 - M2 * M2)
    num = B0 * (M2 * M4 - M3 * M3) - M1 * (B1 * M4 - M3 * B2) + M2 * (B1 * M3 - M2 * B2)
    with np.errstate(invalid="ignore", divide="ignore"):
        quad = num / det
        den = M0 * M2 - M1 * M1
        line = np.where(np.abs(den) > 1e-12 * np.maximum(M0 * M2, 1e-300), (B0 * M2 - M1 * B1) / den, B0 / M0)
    good = (M0 >= 3) & (np.abs(det) > 1e-9 * np.maximum(np.abs(M0 * M2 * M4), 1e-300))
    return np.where(good, quad, np.where(M0 > 0, line, x))


def _block_sigma(t, r, scale_window_s, keep):
    n = r.shape[0]
    block = np.floor((t - t[0]) / scale_window_s).astype(np.int64)
    starts = np.flatnonzero(np.concatenate([[True], block[1:] != block[:-1]]))
    ends = np.concatenate([starts[1:], [n]])
    sigma = np.empty(n)
    for a, b in zip(starts, ends):
        seg = r[a:b][keep[a:b]]
        sigma[a:b] = MAD_TO_SIGMA * np.median(np.abs(seg - np.median(seg))) if seg.size else 0.0
    return sigma


def spikes(t: np.ndarray, x: np.ndarray, *, half_window_s: float = 0.5, threshold: float = 6.0,
           scale_window_s: float = 10.0, floor: float = 0.0, max_passes: int = 10) -> np.ndarray:
    """Isolated spikes: True where ``|x - fit| > threshold * sigma`` (a Hampel-type rule).

    ``fit`` is the least-squares quadratic through the unflagged samples within
    ``+- half_window_s`` of each one (:func:`local_fit`: it follows a climb, a descent and
    a deceleration, so a trend is never flagged); ``sigma`` is the robust spread (1.4826 x the median absolute
    deviation) of ``x - fit`` over consecutive blocks of ``scale_window_s`` seconds, never
    below ``floor`` (the sensor's resolution). A spike drags the fit towards itself, so each
    pass flags only the samples above the threshold that are also the largest residual
    within ``+- half_window_s``; the fit is repeated without them, until a pass flags
    nothing new (at most ``max_passes``). Windows are in seconds, so a logger that changes
    its rate (100 Hz in boost, 10 Hz in descent) is treated alike.

    Returns:
        boolean ``(n,)``, True for a spike.
    """
    n = x.shape[0]
    flagged = np.zeros(n, bool)
    if n < 5:
        return flagged
    x = np.clip(np.asarray(x, dtype=float), -GROSS, GROSS)
    lo = np.searchsorted(t, t - half_window_s, side="left")
    hi = np.searchsorted(t, t + half_window_s, side="right")
    for _ in range(max(1, max_passes)):
        keep = ~flagged
        r = x - local_fit(t, x, half_window_s, weights=keep.astype(float))
        sigma = np.maximum(_block_sigma(t, r, scale_window_s, keep), floor)
        with np.errstate(invalid="ignore", divide="ignore"):
            score = np.abs(r) / np.where(sigma > 0, sigma, np.inf)
        score[flagged] = 0.0
        cand = np.flatnonzero(score > threshold)
        new = [i for i in cand if score[i] >= score[lo[i]:hi[i]].max()]
        if not new:
            break
        flagged[new] = True
    return flagged


def local_slope(t: np.ndarray, x: np.ndarray, half_width_s: float, min_points: int = 3) -> np.ndarray:
    """dx/dt at every sample by a least-squares line through the samples within
    ``+- half_width_s`` (irregular spacing allowed; NaN where fewer than ``min_points``).

    Uses cumulative sums over the window (O(n)): for a symmetric window it is the local
    linear regression estimate of the derivative, whose noise falls as the window widens and
    whose bias is of order ``half_width^2 x'''``.
    """
    n = t.shape[0]
    lo = np.searchsorted(t, t - half_width_s, side="left")
    hi = np.searchsorted(t, t + half_width_s, side="right")
    tc = t - t[0]  # centred for rounding
    c0 = np.concatenate([[0.0], np.cumsum(np.ones(n))])
    c1 = np.concatenate([[0.0], np.cumsum(tc)])
    c2 = np.concatenate([[0.0], np.cumsum(tc * tc)])
    cx = np.concatenate([[0.0], np.cumsum(x)])
    ctx = np.concatenate([[0.0], np.cumsum(tc * x)])
    m = c0[hi] - c0[lo]
    st, stt = c1[hi] - c1[lo], c2[hi] - c2[lo]
    sx, stx = cx[hi] - cx[lo], ctx[hi] - ctx[lo]
    den = m * stt - st * st
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = (m * stx - st * sx) / den
    slope[(m < min_points) | ~(np.abs(den) > 1e-12 * np.maximum(m * stt, 1e-300))] = np.nan
    return slope


def change_point(x: np.ndarray) -> tuple[int, float]:
    """The split ``k`` minimising the squared error of a two-level fit ``x[:k]``, ``x[k:]``
    (each segment at least 2 samples), and the fraction of the variance it explains."""
    n = x.shape[0]
    if n < 4:
        raise ValueError("a change point needs at least 4 samples")
    c1 = np.cumsum(x)
    c2 = np.cumsum(x * x)
    k = np.arange(2, n - 1)
    left = c2[k - 1] - c1[k - 1] ** 2 / k
    right = (c2[-1] - c2[k - 1]) - (c1[-1] - c1[k - 1]) ** 2 / (n - k)
    sse = left + right
    j = int(np.argmin(sse))
    total = float(c2[-1] - c1[-1] ** 2 / n)
    return int(k[j]), (1.0 - float(sse[j]) / total) if total > 0 else 0.0


# --- periodicity in residuals (spectral_peak, p_text; also importable from diagnose._periodic) ---
#
# Periodicity in residuals: the strongest spectral peak of each channel, with its amplitude.
#
# An unmodelled periodic motion (a canopy coning, a payload swinging, a spiral) leaves a
# sinusoid in the residuals that a whiteness test calls "coloured" without saying what it is.
# :func:`spectral_peak` finds the period, the amplitude (in the channel's unit) and a p-value:
# the generalised Lomb-Scargle periodogram (floating mean; any sample spacing) of one
# channel's own samples over periods from ``4 dt`` (or ``min_period``) to half the record
# (or ``max_period``; default periods of at least :data:`MIN_PERIOD`), and the p-value of its highest peak against white noise by Monte Carlo
# (``n_sim`` white series on the same times: ``p = (1 + #{max_sim >= max_obs}) / (n_sim + 1)``,
# exact for that null by construction; ``tests/test_periodic.py`` checks the false-alarm rate).


def _frequencies(t, min_period, max_period, oversample=5):
    T = float(t[-1] - t[0])
    dt = float(np.median(np.diff(t)))
    pmin = max(min_period or 0.0, 4 * dt)
    pmax = min(max_period or np.inf, T / 2)
    if not pmax > pmin:
        return np.empty(0)
    fmin, fmax = 1.0 / pmax, 1.0 / pmin
    n = int(np.ceil(oversample * T * (fmax - fmin))) + 1
    return np.linspace(fmin, fmax, max(n, 8))


def _periodogram(t, X, f):
    """Generalised Lomb-Scargle power (Zechmeister & Kuerster 2009): the fraction of the
    variance of each column of ``X (n, m)`` explained by a least-squares offset + sinusoid
    at each frequency ``f (F,)``; ``(F, m)``. Written with one QR per frequency so that the
    Monte Carlo's many series share it (SciPy's ``lombscargle`` takes one series a call)."""
    X = np.atleast_2d(np.asarray(X, dtype=float).T).T
    w = 2 * np.pi * f[:, None] * (t - t[0])[None, :]
    A = np.stack([np.ones_like(w), np.cos(w), np.sin(w)], axis=-1)  # (F, n, 3)
    Q, _ = np.linalg.qr(A)
    Xc = X - X.mean(axis=0)
    tss = np.sum(Xc * Xc, axis=0)
    proj = np.einsum("fni,nm->fim", Q, Xc)
    return np.sum(proj * proj, axis=1) / np.where(tss > 0, tss, np.inf)


#: The shortest period looked for by default [s]: parachute motions (coning, swinging, circling)
#: take seconds; faster wiggles of a 10 Hz barometer are noise and turbulence.
MIN_PERIOD = 2.0


#: The simulated white-noise peaks per (sample times, frequencies, n_sim, seed, chunk): they do
#: not depend on the series, and a diagnosis asks for the same times many times (every
#: channel of single-rate data, every fit). At most 64 entries.
_NULL_PEAKS: dict = {}


def _null_peaks(t, f, n_sim, seed, chunk):
    import hashlib

    key = (hashlib.sha1(t.tobytes()).hexdigest(), hashlib.sha1(f.tobytes()).hexdigest(), int(n_sim), seed, int(chunk))
    hit = _NULL_PEAKS.get(key) if isinstance(seed, (int, np.integer)) else None
    if hit is None:
        rng = np.random.default_rng(seed)
        hit = np.concatenate([np.max(_periodogram(t, rng.normal(size=(t.size, min(chunk, n_sim - i))), f), axis=0)
                              for i in range(0, n_sim, chunk)])
        hit.setflags(write=False)
        if not isinstance(seed, (int, np.integer)):
            return hit
        if len(_NULL_PEAKS) >= 64:
            _NULL_PEAKS.pop(next(iter(_NULL_PEAKS)))
        _NULL_PEAKS[key] = hit
    return hit


def spectral_peak(t, x, *, min_period: float | None = MIN_PERIOD, max_period: float | None = None, n_sim: int = 999,
                  seed: int = 0, chunk: int = 100) -> dict | None:
    """The strongest periodic component of ``x(t)`` (NaN samples are dropped).

    Returns:
        ``{"period_s", "amplitude", "power", "p_value", "n_sim", "n_samples"}`` (amplitude of the
        least-squares sinusoid at the peak, in the unit of ``x``; power is the fraction of the
        variance it explains), or ``None`` when the record is too short (fewer than 8
        samples or no period range).
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    ok = np.isfinite(x)
    t, x = t[ok], x[ok]
    if t.size < 8:
        return None
    f = _frequencies(t, min_period, max_period)
    if not f.size:
        return None
    P = _periodogram(t, x, f)[:, 0]
    k = int(np.argmax(P))
    w = 2 * np.pi * f[k]
    A = np.stack([np.ones_like(t), np.cos(w * t), np.sin(w * t)], axis=1)
    coef = np.linalg.lstsq(A, x, rcond=None)[0]
    peak_sim = _null_peaks(t, f, n_sim, seed, chunk)
    p = (1 + int(np.sum(peak_sim >= P[k]))) / (n_sim + 1)
    return {"period_s": float(1.0 / f[k]), "amplitude": float(np.hypot(coef[1], coef[2])), "power": float(P[k]),
            "p_value": p, "n_sim": int(n_sim), "n_samples": int(t.size)}


def p_text(peak: dict) -> str:
    """``"p = 0.03"``, or ``"p < 0.01"`` at the Monte Carlo's floor (no simulated peak as high)."""
    floor = 1.0 / (peak["n_sim"] + 1)
    if peak["p_value"] <= floor:
        return f"p < {2 * floor:.2g} (none of {peak['n_sim']} white-noise series had a peak as high)"
    return f"p = {peak['p_value']:.2g}"
