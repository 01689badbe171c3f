"""A data-driven hint that does not depend on the effect library: the equation-error force.

The specific force the model is missing is estimated sample by sample: the measured NED
acceleration (a local quadratic, Savitzky-Golay, derivative of the measured velocities)
minus the model's acceleration evaluated at the *measured* position and velocity (with the
fitted model's attitude and rates, which are not measured). A missing wind, a glide force
or a drag error shows up directly in that difference, whereas the simulated trajectory
would have absorbed part of it. The residual force is regressed, per NED axis, on a library
of candidate features by sequentially thresholded least squares (SINDy's STLSQ, with the
threshold on each coefficient's t-statistic), and the surviving features are reported.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

AXES = ("north", "east", "down")

#: What a surviving feature suggests, in plain words.
FEATURE_MEANING = {
    "const": "a steady force (a wind bias, a glide force, or a drag error in the vertical)",
    "height": "a force that changes with height (wind shear; vertically: density or drag changing with height)",
    "wind_x": "a force proportional to the recorded north wind (a wind scale error)",
    "wind_y": "a force proportional to the recorded east wind (a wind scale error)",
    "air_x": "a force proportional to the model's north air-relative velocity (horizontal drag error)",
    "air_y": "a force proportional to the east air-relative velocity (horizontal drag error)",
    "air_z": "a force proportional to the descent airspeed (drag or density error)",
    "sin_t": "a slow periodic force (sine over the record)",
    "cos_t": "a slow periodic force (cosine over the record)",
}


def savgol_derivative(y: np.ndarray, t: np.ndarray, half_window: int = 3, smooth: bool = False) -> np.ndarray:
    """Local quadratic least-squares fit over ``2 half_window + 1`` samples: its value
    (``smooth``) or its first derivative at each sample (one-sided windows at the ends)."""
    y = np.asarray(y, dtype=float)
    t = np.asarray(t, dtype=float)
    n = y.shape[0]
    out = np.empty_like(y)
    for i in range(n):
        lo = max(0, min(i - half_window, n - 2 * half_window - 1))
        hi = min(n, lo + 2 * half_window + 1)
        dt = t[lo:hi] - t[i]
        A = np.stack([np.ones_like(dt), dt, dt * dt], axis=1)
        coef = np.linalg.lstsq(A, y[lo:hi], rcond=None)[0]
        out[i] = coef[0] if smooth else coef[1]
    return out


@dataclasses.dataclass
class ForceHint:
    """The sparse regression of the equation-error specific force [m/s^2].

    Attributes:
        t: sample times; ``residual_force``: ``(n, 3)`` NED; ``features``: ``{name: (n,)}``.
        terms: per axis, ``{feature: {"coef", "t_stat"}}`` of the surviving features
            (coefficients per unit of the standardised feature [m/s^2]).
        r2: per axis, the share of the residual force's variance the terms explain.
        rms: per axis, the residual force's RMS; ``noise``: its estimated noise RMS.
        significant: per axis, whether any feature survived.
        equivalent_wind: the horizontal wind error [m/s] (north, east) that would cause the
            mean horizontal residual force, through the model's own sensitivity of its
            acceleration to the air-relative velocity (central differences).
    """

    t: np.ndarray
    residual_force: np.ndarray
    features: dict
    terms: dict
    r2: dict
    rms: dict
    noise: dict
    significant: dict
    equivalent_wind: tuple[float, float]

    def sentences(self) -> list[str]:
        out = []
        for ax in AXES:
            if not self.significant[ax]:
                out.append(f"{ax}: no feature explains the residual force beyond noise "
                           f"(RMS {self.rms[ax]:.3f} m/s^2, noise {self.noise[ax]:.3f})")
                continue
            terms = sorted(self.terms[ax].items(), key=lambda kv: -abs(kv[1]["t_stat"]))
            words = "; ".join(f"{k} ({v['coef']:+.3f} m/s^2, t = {v['t_stat']:.0f}): {FEATURE_MEANING.get(k, k)}"
                              for k, v in terms)
            out.append(f"{ax}: residual force RMS {self.rms[ax]:.3f} m/s^2, {100 * self.r2[ax]:.0f} % explained by {words}")
        return out

    def to_dict(self) -> dict:
        return {"terms": self.terms, "r2": self.r2, "rms": self.rms, "noise": self.noise,
                "significant": self.significant, "equivalent_wind_m_s": list(self.equivalent_wind),
                "sentences": self.sentences()}


def stlsq(X: np.ndarray, y: np.ndarray, t_threshold: float = 4.0, max_iter: int = 10):
    """Sequentially thresholded least squares on t-statistics.

    Fit all columns, drop those with ``|coef / SE| < t_threshold``, refit, repeat until the
    support stops changing. ``X`` should be standardised. Returns ``(coef, t_stats, support)``.
    """
    n, m = X.shape
    support = np.ones(m, dtype=bool)
    coef = np.zeros(m)
    tstat = np.zeros(m)
    for _ in range(max_iter):
        if not support.any():
            break
        Xs = X[:, support]
        c, *_ = np.linalg.lstsq(Xs, y, rcond=None)
        r = y - Xs @ c
        dof = max(n - int(support.sum()), 1)
        s2 = float(r @ r) / dof
        cov = s2 * np.linalg.pinv(Xs.T @ Xs)
        ts = c / np.sqrt(np.maximum(np.diag(cov), 1e-300))
        coef = np.zeros(m)
        tstat = np.zeros(m)
        coef[support], tstat[support] = c, ts
        new = support.copy()
        new[support] = np.abs(ts) >= t_threshold
        if np.array_equal(new, support):
            break
        support = new
    coef[~support] = 0.0
    tstat[~support] = 0.0
    return coef, tstat, support


def force_hint(t, measured_velocity, model_acceleration_fn, features: dict, *, t_threshold: float = 4.0,
               half_window: int = 3, max_terms: int = 3) -> ForceHint:
    """Equation-error force and its sparse regression.

    Args:
        t: sample times [s].
        measured_velocity: ``(n, 3)`` measured NED velocity [m/s].
        model_acceleration_fn: ``v_smooth (n, 3) -> (n, 3)`` the model's NED acceleration at
            the measured positions and (smoothed) velocities.
        features: ``{name: (n,)}`` candidate features (standardised here).
        t_threshold: the STLSQ threshold on each coefficient's t-statistic, after dividing
            the t-statistics by ``sqrt(2 half_window + 1)``: the local-polynomial derivative
            correlates neighbouring samples, which would otherwise inflate them.
        half_window: the Savitzky-Golay half window [samples].
        max_terms: at most this many features are reported per axis (largest |t| first).
    """
    t = np.asarray(t, dtype=float)
    v = np.asarray(measured_velocity, dtype=float)
    v_s = np.stack([savgol_derivative(v[:, i], t, half_window, smooth=True) for i in range(3)], axis=1)
    a_meas = np.stack([savgol_derivative(v[:, i], t, half_window) for i in range(3)], axis=1)
    a_model = np.asarray(model_acceleration_fn(v_s))
    da = a_meas - a_model
    # drop the end windows, where one-sided derivatives are noisy
    keep = slice(half_window, len(t) - half_window)
    names = list(features)
    F = np.stack([np.asarray(features[k], dtype=float) for k in names], axis=1)
    mu, sd = F[keep].mean(axis=0), F[keep].std(axis=0)
    const = sd < 1e-12
    Xs = np.where(const, 1.0, (F - mu) / np.where(const, 1.0, sd))
    terms, r2, rms, noise, sig = {}, {}, {}, {}, {}
    for i, ax in enumerate(AXES):
        y = da[keep, i]
        coef, ts, support = stlsq(Xs[keep], y, t_threshold * math.sqrt(2 * half_window + 1))
        if support.sum() > max_terms:
            top = np.argsort(-np.abs(ts))[:max_terms]
            support = np.zeros_like(support)
            support[top] = True
            c, *_ = np.linalg.lstsq(Xs[keep][:, support], y, rcond=None)
            coef = np.zeros_like(coef)
            coef[support] = c
        pred = Xs[keep] @ coef
        ss = float(np.sum(y * y))  # the library holds the constant, so R^2 is about zero
        r2[ax] = float(1.0 - np.sum((y - pred) ** 2) / ss) if ss > 0 else 0.0
        rms[ax] = float(np.sqrt(np.mean(y * y)))
        d = np.diff(y)
        noise[ax] = float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2))
        terms[ax] = {names[j]: {"coef": float(coef[j]), "t_stat": float(ts[j])} for j in np.flatnonzero(support)}
        sig[ax] = bool(support.any())
    # the model's own sensitivity of the horizontal acceleration to the horizontal velocity
    # (central differences of 0.1 m/s): the wind error that would cause the mean force
    h = 0.1
    Jv = np.zeros((2, 2))
    for j in range(2):
        dv = np.zeros(3)
        dv[j] = h
        Jv[:, j] = np.mean((np.asarray(model_acceleration_fn(v_s + dv)) - np.asarray(model_acceleration_fn(v_s - dv)))
                           [keep, :2], axis=0) / (2 * h)
    # a(v - dW) ~ a(v) - Jv dW, so the missing wind dW solves mean(da) = -Jv dW
    eq = tuple(float(x) for x in np.linalg.lstsq(-Jv, np.mean(da[keep, :2], axis=0), rcond=None)[0])
    return ForceHint(t=t, residual_force=da, features=features, terms=terms, r2=r2, rms=rms, noise=noise,
                     significant=sig, equivalent_wind=eq)
