"""Residual analysis of a fitted model against flight-test data (MATLAB's ``compare`` and
``resid``, with explicit tests).

Per channel: RMSE, bias, NRMSE fit percent, Theil's inequality coefficient, a robust noise
estimate; the residual autocorrelation with its 99 % band and a Ljung-Box whiteness test;
the cross-correlation of the residual with each input and candidate regressor with its 99 %
band and a Bonferroni-corrected test.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import numpy as np

from ._stats import acf, ccf, chi2_sf, ljung_box, noise_sigma, norm_isf

#: Regressors the residuals are cross-correlated with (besides the wind inputs).
REGRESSOR_DESCRIPTIONS = {
    "wind_x": "recorded wind toward north [m/s]",
    "wind_y": "recorded wind toward east [m/s]",
    "height": "height above the datum, -Z [m]",
    "airspeed": "model airspeed [m/s]",
    "alpha_T": "model total angle of attack [rad]",
    "qbar": "model dynamic pressure [Pa]",
    "heading": "model heading psi [rad]",
    "time": "time [s]",
}


@dataclasses.dataclass(frozen=True)
class ChannelStats:
    """Fit statistics of one output channel (units of the channel unless noted).

    Attributes:
        rmse: root-mean-square residual.
        bias: mean residual (measured minus predicted).
        fit_percent: NRMSE fit ``100 (1 - |y - y_hat| / |y - mean y|)`` (MATLAB ``compare``).
        theil: Theil's inequality coefficient ``rms(e) / (rms(y) + rms(y_hat))`` (0 perfect, 1 worst).
        sigma: robust noise standard deviation from the residual's first differences.
        ljung_box, ljung_box_dof, whiteness_p: the Ljung-Box statistic over lags 1..L and
            its chi-squared p-value.
        max_acf: largest ``|r_k|``, k = 1..L; ``acf_outside``: lags outside the 99 % band.
        white: passes the whiteness test at the analysis's corrected level.
    """

    rmse: float
    bias: float
    fit_percent: float
    theil: float
    sigma: float
    ljung_box: float
    ljung_box_dof: int
    whiteness_p: float
    max_acf: float
    acf_outside: int
    white: bool


@dataclasses.dataclass
class ResidualAnalysis:
    """Residual statistics, whiteness and cross-correlation tests of one fitted model.

    Attributes:
        channels: output channel names; ``t``: sample times [s].
        residuals: ``(n, k)`` measured minus predicted.
        stats: ``{channel: ChannelStats}``.
        acf: ``{channel: (L + 1,)}`` autocorrelation, lag 0..L; ``band``: the 99 %
            confidence half-width ``2.576 / sqrt(N)`` for a white residual.
        ccf: ``{channel: {regressor: (2L + 1,)}}`` for lags -L..L.
        xcorr: ``{channel: {regressor: {"max_abs", "lag", "p", "correlated"}}}``, where ``p``
            is the Bonferroni p-value over lags of the largest ``|r_k|`` and ``correlated``
            means ``p`` is below the corrected level.
        level: the family-wise significance level (0.01), split by Bonferroni over channels
            (whiteness) and over channels x regressors (cross-correlation).
        white, uncorrelated: every channel passes; ``passes``: both.
    """

    channels: tuple[str, ...]
    t: np.ndarray
    residuals: np.ndarray
    stats: dict
    acf: dict
    band: float
    ccf: dict
    xcorr: dict
    max_lag: int
    level: float
    white: bool
    uncorrelated: bool

    @property
    def passes(self) -> bool:
        return self.white and self.uncorrelated

    def failures(self) -> list[str]:
        """Plain-words list of the failed tests."""
        out = [f"{c} residual is not white (Ljung-Box p = {s.whiteness_p:.2g})"
               for c, s in self.stats.items() if not s.white]
        for c, regs in self.xcorr.items():
            for u, x in regs.items():
                if x["correlated"]:
                    out.append(f"{c} residual correlates with {u} (max |r| = {x['max_abs']:.2f} at lag {x['lag']}, "
                               f"p = {x['p']:.2g})")
        return out

    def to_dict(self) -> dict:
        return {
            "channels": list(self.channels),
            "level": self.level,
            "max_lag": self.max_lag,
            "band_99": self.band,
            "white": self.white,
            "uncorrelated": self.uncorrelated,
            "passes": self.passes,
            "failures": self.failures(),
            "channel_stats": {c: dataclasses.asdict(s) for c, s in self.stats.items()},
            "cross_correlation": self.xcorr,
        }


def default_max_lag(n: int) -> int:
    """``min(20, n // 5)`` lags, as is usual for the whiteness tests."""
    return max(1, min(20, n // 5))


def analyse_residuals(
    t: np.ndarray,
    y: np.ndarray,
    yhat: np.ndarray,
    channels: Sequence[str],
    regressors: Mapping[str, np.ndarray] | None = None,
    *,
    max_lag: int | None = None,
    level: float = 0.01,
) -> ResidualAnalysis:
    """Compare measured ``y`` with predicted ``yhat`` (both ``(n, k)``, ``channels`` order).

    Args:
        t: sample times [s].
        y, yhat: measurements and the model's prediction.
        channels: the channel names of the columns.
        regressors: ``{name: (n,)}`` to cross-correlate the residuals with (e.g. the wind
            inputs, height, airspeed; see :data:`REGRESSOR_DESCRIPTIONS`).
        max_lag: lags of the auto- and cross-correlations (default :func:`default_max_lag`).
        level: family-wise significance level of the tests.

    Raises:
        ValueError: shapes that do not match, fewer than 10 samples, non-finite values.
    """
    y = np.asarray(y, dtype=float)
    yhat = np.asarray(yhat, dtype=float)
    t = np.asarray(t, dtype=float)
    channels = tuple(channels)
    if y.shape != yhat.shape or y.ndim != 2 or y.shape[1] != len(channels) or t.shape != (y.shape[0],):
        raise ValueError(f"analyse_residuals: y {y.shape}, yhat {yhat.shape}, t {t.shape} and {len(channels)} channels "
                         "do not match")
    n = y.shape[0]
    if n < 10:
        raise ValueError(f"analyse_residuals needs at least 10 samples, got {n}")
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(yhat))):
        raise ValueError("analyse_residuals: the measurements or the prediction contain NaN or inf "
                         "(did the simulation fail?)")
    L = default_max_lag(n) if max_lag is None else int(max_lag)
    if not 1 <= L < n // 2:
        raise ValueError(f"max_lag must be in [1, {n // 2 - 1}], got {L}")
    regressors = {k: np.asarray(v, dtype=float) for k, v in (regressors or {}).items()}
    for k, v in regressors.items():
        if v.shape != (n,):
            raise ValueError(f"regressor {k!r} has shape {v.shape}, expected ({n},)")
    e = y - yhat
    band = norm_isf(0.005) / math.sqrt(n)
    level_white = level / len(channels)
    n_pairs = max(1, len(channels) * len(regressors))
    level_xc = level / n_pairs

    stats, acfs, ccfs, xcorr = {}, {}, {}, {}
    for j, c in enumerate(channels):
        ej, yj, hj = e[:, j], y[:, j], yhat[:, j]
        rms = lambda a: float(np.sqrt(np.mean(a * a)))
        den = float(np.linalg.norm(yj - np.mean(yj)))
        fit = 100.0 * (1.0 - float(np.linalg.norm(ej)) / den) if den > 0 else float("nan")
        theil = rms(ej) / (rms(yj) + rms(hj)) if rms(yj) + rms(hj) > 0 else 0.0
        r = acf(ej, L)
        Q, dof = ljung_box(r, n)
        p_white = chi2_sf(Q, dof)
        stats[c] = ChannelStats(
            rmse=rms(ej), bias=float(np.mean(ej)), fit_percent=fit, theil=theil, sigma=noise_sigma(ej),
            ljung_box=Q, ljung_box_dof=dof, whiteness_p=p_white, max_acf=float(np.max(np.abs(r[1:]))),
            acf_outside=int(np.sum(np.abs(r[1:]) > band)), white=bool(p_white >= level_white),
        )
        acfs[c] = r
        ccfs[c], xcorr[c] = {}, {}
        for u, uv in regressors.items():
            rc = ccf(ej, uv, L)
            i = int(np.argmax(np.abs(rc)))
            z = abs(rc[i]) * math.sqrt(n)
            # two-sided p of the largest of 2L+1 correlations, Bonferroni over the lags
            p = min(1.0, (2 * L + 1) * math.erfc(z / math.sqrt(2)))
            ccfs[c][u] = rc
            xcorr[c][u] = {"max_abs": float(abs(rc[i])), "lag": i - L, "p": p, "correlated": bool(p < level_xc)}
    return ResidualAnalysis(
        channels=channels, t=t, residuals=e, stats=stats, acf=acfs, band=band, ccf=ccfs, xcorr=xcorr, max_lag=L,
        level=level, white=all(s.white for s in stats.values()),
        uncorrelated=not any(x["correlated"] for regs in xcorr.values() for x in regs.values()),
    )
