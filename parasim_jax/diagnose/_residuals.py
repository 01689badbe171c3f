"""Residual analysis of a fitted model against flight-test data (MATLAB's ``compare`` and
``resid``, with explicit tests).

Per channel: RMSE, bias, NRMSE fit percent, Theil's inequality coefficient, a robust noise
estimate; the residual autocorrelation with its 99 % band and a Ljung-Box whiteness test;
the cross-correlation of the residual with each input and candidate regressor with its 99 %
band and a Bonferroni-corrected test.

On multi-rate data (a ``mask`` saying which samples exist) every statistic of a channel is
computed on that channel's own samples: its residual sequence at the times it was sampled
(lags count the channel's samples, not the time grid's), with the regressors read at the
same times, and the bands and tests use the channel's own sample count.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import numpy as np

from ..data._flightdata import MIN_SAMPLES
from ._stats import acf, ccf, ccf_max_p, ljung_box, ljung_box_p, noise_sigma, norm_isf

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
            its p-value for white Gaussian noise of ``n_samples`` samples, calibrated by Monte
            Carlo (:func:`~parasim_jax.diagnose._stats.ljung_box_p`; the chi-squared
            approximation rejected a white 121-sample series 4.6x too often at 0.01/6).
        max_acf: largest ``|r_k|``, k = 1..L; ``acf_outside``: lags outside the 99 % band.
        white: passes the whiteness test at the analysis's corrected level.
        n_samples: the channel's samples the statistics use (its own, on multi-rate data).
        max_lag: L, the lags of its whiteness test and cross-correlations.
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
    n_samples: int
    max_lag: int


@dataclasses.dataclass
class ResidualAnalysis:
    """Residual statistics, whiteness and cross-correlation tests of one fitted model.

    Attributes:
        channels: output channel names; ``t``: sample times [s].
        residuals: ``(n, k)`` measured minus predicted; NaN where a sample is missing.
        stats: ``{channel: ChannelStats}``.
        acf: ``{channel: (L_c + 1,)}`` autocorrelation, lag 0..L_c (the channel's own lags);
            ``band``: the 99 % confidence half-width ``2.576 / sqrt(N)`` for a white
            residual with N the largest channel sample count; ``bands``: per channel, with
            that channel's own N (all equal to ``band`` on single-rate data).
        ccf: ``{channel: {regressor: (2L_c + 1,)}}`` for lags -L_c..L_c.
        max_lag: the largest L_c; ``n_samples``: ``{channel: N_c}``.
        xcorr: ``{channel: {regressor: {"max_abs", "lag", "p", "correlated"}}}``, where
            ``max_abs`` and ``lag`` are the largest ``|r_k|`` and its lag, ``p`` is the p-value
            of the largest lag-standardised correlation for a white residual (exact per lag;
            the union over the 2L+1 correlated lags by importance sampling for Gaussian lags,
            :func:`~parasim_jax.diagnose._stats.ccf_max_p`; Bonferroni over the lags was 7-30x
            conservative for a smooth regressor), and ``correlated`` means ``p`` is below the
            corrected level.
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
    bands: dict = dataclasses.field(default_factory=dict)
    n_samples: dict = dataclasses.field(default_factory=dict)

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
            "band_99_per_channel": dict(self.bands),
            "n_samples": dict(self.n_samples),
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
    mask: np.ndarray | None = None,
) -> ResidualAnalysis:
    """Compare measured ``y`` with predicted ``yhat`` (both ``(n, k)``, ``channels`` order).

    Args:
        t: sample times [s].
        y, yhat: measurements and the model's prediction.
        channels: the channel names of the columns.
        regressors: ``{name: (n,)}`` to cross-correlate the residuals with (e.g. the wind
            inputs, height, airspeed; see :data:`REGRESSOR_DESCRIPTIONS`); finite wherever a
            channel was sampled.
        max_lag: lags of the auto- and cross-correlations (default per channel
            :func:`default_max_lag` of its sample count).
        level: family-wise significance level of the tests.
        mask: ``(n, k)`` bool, True where channel j was sampled at ``t[i]`` (multi-rate
            data, e.g. ``data.masks(channels)``); ``y`` and ``yhat`` are ignored where it is
            False (NaN allowed there). Default: every sample exists.

    Raises:
        ValueError: shapes that do not match, fewer than 10 samples in a channel, non-finite
            values where a sample exists (without ``mask``: anywhere), a ``max_lag`` that
            does not fit a channel.
    """
    y = np.asarray(y, dtype=float)
    yhat = np.asarray(yhat, dtype=float)
    t = np.asarray(t, dtype=float)
    channels = tuple(channels)
    if y.shape != yhat.shape or y.ndim != 2 or y.shape[1] != len(channels) or t.shape != (y.shape[0],):
        raise ValueError(f"analyse_residuals: y {y.shape}, yhat {yhat.shape}, t {t.shape} and {len(channels)} channels "
                         "do not match")
    n = y.shape[0]
    if mask is None:
        mask = np.ones(y.shape, dtype=bool)
    else:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != y.shape:
            raise ValueError(f"analyse_residuals: mask {mask.shape} does not match y {y.shape}")
    if not (np.all(np.isfinite(y[mask])) and np.all(np.isfinite(yhat[mask]))):
        raise ValueError("analyse_residuals: the measurements or the prediction contain NaN or inf "
                         "(did the simulation fail? for multi-rate data pass mask=data.masks(channels))")
    counts = mask.sum(axis=0)
    short = {c: int(m) for c, m in zip(channels, counts) if m < MIN_SAMPLES}
    if short:
        raise ValueError(f"analyse_residuals needs at least {MIN_SAMPLES} samples per channel (the flight-data "
                         f"reader's minimum), got {short}")
    regressors = {k: np.asarray(v, dtype=float) for k, v in (regressors or {}).items()}
    for k, v in regressors.items():
        if v.shape != (n,):
            raise ValueError(f"regressor {k!r} has shape {v.shape}, expected ({n},)")
    e = np.where(mask, y - np.where(mask, yhat, 0.0), np.nan)
    z99 = norm_isf(0.005)
    band = z99 / math.sqrt(int(np.max(counts)))
    level_white = level / len(channels)
    n_pairs = max(1, len(channels) * len(regressors))
    level_xc = level / n_pairs

    stats, acfs, ccfs, xcorr, bands, n_samples = {}, {}, {}, {}, {}, {}
    for j, c in enumerate(channels):
        keep = mask[:, j]
        nj = int(np.sum(keep))
        L = default_max_lag(nj) if max_lag is None else int(max_lag)
        if not 1 <= L < nj // 2:
            raise ValueError(f"max_lag must be in [1, {nj // 2 - 1}] (channel {c!r} has {nj} samples), got {L}")
        ej, yj, hj = e[keep, j], y[keep, j], yhat[keep, j]
        rms = lambda a: float(np.sqrt(np.mean(a * a)))
        den = float(np.linalg.norm(yj - np.mean(yj)))
        fit = 100.0 * (1.0 - float(np.linalg.norm(ej)) / den) if den > 0 else float("nan")
        theil = rms(ej) / (rms(yj) + rms(hj)) if rms(yj) + rms(hj) > 0 else 0.0
        bj = z99 / math.sqrt(nj)
        r = acf(ej, L)
        Q, dof = ljung_box(r, nj)
        p_white = ljung_box_p(Q, nj, dof)
        stats[c] = ChannelStats(
            rmse=rms(ej), bias=float(np.mean(ej)), fit_percent=fit, theil=theil, sigma=noise_sigma(ej),
            ljung_box=Q, ljung_box_dof=dof, whiteness_p=p_white, max_acf=float(np.max(np.abs(r[1:]))),
            acf_outside=int(np.sum(np.abs(r[1:]) > bj)), white=bool(p_white >= level_white), n_samples=nj,
            max_lag=L,
        )
        acfs[c], bands[c], n_samples[c] = r, bj, nj
        ccfs[c], xcorr[c] = {}, {}
        for u, uv in regressors.items():
            uj = uv[keep]
            if not np.all(np.isfinite(uj)):
                raise ValueError(f"regressor {u!r} is not finite at the samples of channel {c!r}")
            rc = ccf(ej, uj, L)
            i = int(np.argmax(np.abs(rc)))
            # p of the largest standardised correlation over the 2L+1 lags (exact per lag, the
            # union over the correlated lags by importance sampling; _stats.ccf_max_p)
            p, _ = ccf_max_p(ej, uj, L)
            ccfs[c][u] = rc
            xcorr[c][u] = {"max_abs": float(abs(rc[i])), "lag": i - L, "p": p, "correlated": bool(p < level_xc)}
    return ResidualAnalysis(
        channels=channels, t=t, residuals=e, stats=stats, acf=acfs, band=band, ccf=ccfs, xcorr=xcorr,
        max_lag=max(s.max_lag for s in stats.values()), level=level, white=all(s.white for s in stats.values()),
        uncorrelated=not any(x["correlated"] for regs in xcorr.values() for x in regs.values()),
        bands=bands, n_samples=n_samples,
    )
