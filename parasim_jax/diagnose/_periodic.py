"""Periodicity in residuals: the strongest spectral peak of each channel, with its amplitude.

An unmodelled periodic motion (a canopy coning, a payload swinging, a spiral) leaves a
sinusoid in the residuals that a whiteness test calls "coloured" without saying what it is.
:func:`spectral_peak` finds the period, the amplitude (in the channel's unit) and a p-value:
the generalised Lomb-Scargle periodogram (floating mean; any sample spacing) of one
channel's own samples over periods from ``4 dt`` (or ``min_period``) to half the record
(or ``max_period``; default periods of at least :data:`MIN_PERIOD`), and the p-value of its highest peak against white noise by Monte Carlo
(``n_sim`` white series on the same times: ``p = (1 + #{max_sim >= max_obs}) / (n_sim + 1)``,
exact for that null by construction; ``tests/test_periodic.py`` checks the false-alarm rate).
"""

from __future__ import annotations

import numpy as np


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
