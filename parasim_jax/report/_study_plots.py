"""The figures of the multistart SPSA study: the paper's Figs 9-24 and the convergence of the starts.

Every ``plot_*`` function returns a :class:`matplotlib.figure.Figure` built without
``pyplot`` (nothing is registered in pyplot's figure manager; safe under Agg); save it with
``fig.savefig(path)``. The numbers they show are computed in the estimate layer
(``parasim_jax.estimate._study_summary``); :func:`parasim_jax.report.write_study_run` draws
them all into the run folder.

The "median model" of the paper is the single parameter vector made of the per-parameter
medians of the inlier estimates (:meth:`StudyResult.median_theta`); Figs 10-24 show it.

Frames: NED (X north, Y east, Z down), so altitude above the datum is ``-Z``.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from .._simulate import OUTPUT_UNITS, Trajectory
from ..estimate._study import TABLE1_LABELS, StudyResult, outlier_threshold
from ..estimate._study_summary import check_study, cost_history, median_model, wind_error_xcorr
from ._plots import side_view_3d

#: One parachute length of the paper's G-12 (98.46 ft = 30.0 m); the position errors of
#: Figs 18-20 are judged against +- two of them.
PARACHUTE_LENGTH_M = 30.0
_FIT_CHANNELS = ("X", "Y", "Z", "Xdot", "Ydot", "Zdot")
_CHANNEL_TITLES = {
    "X": "X north", "Y": "Y east", "Z": "altitude -Z", "Xdot": "Xdot (north velocity)",
    "Ydot": "Ydot (east velocity)", "Zdot": "Zdot (descent rate, down positive)",
}
_FIG_NO = {"X": 10, "Y": 11, "Z": 12, "Xdot": 13, "Ydot": 14, "Zdot": 15}
_ERR_FIG_NO = {"X": 18, "Y": 19, "Z": 20, "Xdot": 21, "Ydot": 22, "Zdot": 23}


def _traj(result, traj):
    traj = median_model(result) if traj is None else traj
    s = int(np.asarray(traj.status))
    return traj, ("" if s == 0 else f"  [simulation status {s}: {traj.message()}]")


def _shown(ch, y):
    return -np.asarray(y) if ch == "Z" else np.asarray(y)


def plot_cost_histogram(result: StudyResult, *, noise_floor: float | None = None, bins: int = 20) -> Figure:
    """Fig. 9: histogram of the final cost of every start; outliers in red.

    Log-spaced bins when the costs span more than a decade. The outlier threshold (the rule
    in ``result.outlier_rule``) is a dashed line; the noise floor (expected cost at the true
    parameters) a dotted line when given. Non-finite costs are counted in the legend.
    """
    check_study(result)
    c = np.asarray(result.final_cost, dtype=float)
    ok = np.isfinite(c) & (c > 0)
    fig = Figure(figsize=(7.5, 4.8))
    ax = fig.add_subplot()
    thr = outlier_threshold(c, result.config.outlier_factor)
    marks = [v for v in (thr, noise_floor) if v is not None and v > 0]
    if ok.any():
        lo, hi = float(c[ok].min()), float(c[ok].max())
        lo_all, hi_all = min([lo, *marks]), max([hi, *marks])
        log = hi_all / lo_all > 10
        if log:
            edges = np.geomspace(lo * 0.98, hi * 1.02, bins + 1)
            ax.set_xscale("log")
        else:
            pad = 0.02 * max(hi - lo, abs(hi) * 1e-3, 1e-12)
            edges = np.linspace(lo - pad, hi + pad, bins + 1)
        inl, out = c[ok & ~result.outlier], c[ok & result.outlier]
        ax.hist([inl, out], bins=edges, stacked=True, color=["C0", "C3"], edgecolor="white",
                label=[f"inliers ({inl.size})", f"outliers ({out.size})"])
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    if thr is not None:
        ax.axvline(thr, color="C3", ls="--", lw=1.3, label=f"outlier threshold {thr:.4g}")
    if noise_floor is not None:
        ax.axvline(noise_floor, color="C2", ls=":", lw=2, label=f"noise floor {noise_floor:.4g}")
    n_bad = int((~ok).sum())
    if n_bad:
        ax.plot([], [], " ", label=f"{n_bad} start(s) with non-finite cost (not shown)")
    ax.set_xlabel("final cost H (Eqn 21) [-]")
    ax.set_ylabel("number of starts [-]")
    ax.set_title(f"Fig. 9: cost function distribution ({c.size} starts, {result.completed_iterations} iterations)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    return fig


def plot_fit(result: StudyResult, data, traj: Trajectory | None = None) -> Figure:
    """Figs 10-15: measured and simulated X, Y, altitude -Z, Xdot, Ydot, Zdot (median model)."""
    check_study(result, data)
    traj, suffix = _traj(result, traj)
    t = np.asarray(data.t)
    fig = Figure(figsize=(12, 9.5))
    axes = fig.subplots(3, 2, sharex=True)
    for j, ch in enumerate(_FIT_CHANNELS):
        ax = axes[j % 3, j // 3]
        unit = OUTPUT_UNITS[ch]
        if ch in data.channels:
            ax.plot(t, _shown(ch, data.channels[ch]), "k.", ms=3, label="measured")
        ax.plot(t, _shown(ch, traj[ch]), color="C0", lw=1.6, label="simulated (median model)")
        name = "altitude -Z" if ch == "Z" else ch
        ax.set_ylabel(f"{name} [{unit}]")
        note = " (NED Z down, shown as altitude)" if ch == "Z" else ""
        ax.set_title(f"Fig. {_FIG_NO[ch]}: {_CHANNEL_TITLES[ch]}{note}", fontsize="medium")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(fontsize="small")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("Figs 10-15: measured vs simulated outputs, median of the inlier estimates" + suffix)
    fig.tight_layout()
    return fig


def plot_ground_track_fit(result: StudyResult, data, traj: Trajectory | None = None) -> Figure:
    """Fig. 16: ground track, Y east on the x-axis and X north on the y-axis [m], equal scales."""
    check_study(result, data)
    traj, suffix = _traj(result, traj)
    fig = Figure(figsize=(7, 6.5))
    ax = fig.add_subplot()
    if "X" in data.channels and "Y" in data.channels:
        ax.plot(data.channels["Y"], data.channels["X"], "k.", ms=3.5, label="measured")
    xs, ys = np.asarray(traj["X"]), np.asarray(traj["Y"])
    ax.plot(ys, xs, color="C0", lw=1.8, label="simulated (median model)")
    ax.plot(ys[0], xs[0], "o", color="C2", label=f"start (t = {float(data.t[0]):.0f} s)")
    ax.plot(ys[-1], xs[-1], "s", color="C3", label=f"end (t = {float(data.t[-1]):.0f} s)")
    ax.set_xlabel("Y east [m]")
    ax.set_ylabel("X north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", loc="best")
    ax.set_title("Fig. 16: trajectory in the horizontal plane" + suffix)
    fig.tight_layout()
    return fig


def plot_trajectory_3d_fit(result: StudyResult, data, traj: Trajectory | None = None) -> Figure:
    """Fig. 17: 3-D trajectory, east (Y) and north (X) horizontal, altitude (-Z) up [m]."""
    check_study(result, data)
    traj, suffix = _traj(result, traj)
    fig = Figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    if all(c in data.channels for c in ("X", "Y", "Z")):
        pts = np.stack([np.asarray(data.channels[c], dtype=float) for c in ("Y", "X", "Z")], axis=1)
        pts = pts[np.all(np.isfinite(pts), axis=1)]  # the times all three were sampled (multi-rate data)
        ax.scatter(pts[:, 0], pts[:, 1], -pts[:, 2], color="k", s=4, label="measured", depthshade=False)
    xs, ys, alt = np.asarray(traj["X"]), np.asarray(traj["Y"]), -np.asarray(traj["Z"])
    ax.plot(ys, xs, alt, color="C0", lw=1.8, label="simulated (median model)")
    floor = float(np.min(alt))
    ax.plot(ys, xs, np.full_like(alt, floor), color="0.6", lw=1.0, ls="--",
            label=f"simulated ground track (at {floor:.0f} m)")
    side_view_3d(ax, ys, xs)
    ax.legend(fontsize="small", loc="upper left")
    ax.set_title("Fig. 17: parachute trajectory" + suffix)
    fig.tight_layout()
    return fig


def plot_errors(result: StudyResult, data, traj: Trajectory | None = None,
                parachute_length: float = PARACHUTE_LENGTH_M) -> Figure:
    """Figs 18-23: ``measured - simulated`` per channel; +- two parachute lengths on positions.

    Errors are in the NED channels as measured (``e_Z`` is down-positive, so a positive
    ``e_Z`` means the parachute is *lower* than the model).
    """
    check_study(result, data)
    traj, suffix = _traj(result, traj)
    t = np.asarray(data.t)
    band = 2.0 * parachute_length
    fig = Figure(figsize=(12, 9.5))
    axes = fig.subplots(3, 2, sharex=True)
    for j, ch in enumerate(_FIT_CHANNELS):
        ax = axes[j % 3, j // 3]
        unit = OUTPUT_UNITS[ch]
        ax.axhline(0.0, color="0.5", lw=0.8)
        note = ""
        if ch in data.channels:
            err = np.asarray(data.channels[ch]) - np.asarray(traj[ch])
            ok = np.isfinite(err)  # the channel's own samples (NaN where it was not sampled)
            sparse = ok.sum() < 0.5 * ok.size
            ax.plot(t[ok], err[ok], color="C1", lw=1.2, marker="." if sparse else None, ms=3,
                    label="measured - simulated")
            err = err[ok]
            rms, emax = float(np.sqrt(np.mean(err**2))), float(np.max(np.abs(err)))
            note = f"RMS {rms:.3g} {unit}, max |e| {emax:.3g} {unit}"
            if ch in ("X", "Y", "Z"):
                n_out = int(np.sum(np.abs(err) > band))
                note += (f"; all |e| < {band:.0f} m" if n_out == 0 else
                         f"; {n_out} of {err.size} samples outside +- {band:.0f} m")
                if emax < band / 3:  # the band would flatten the error: zoom in and say so
                    ax.set_ylim(-1.4 * emax, 1.4 * emax)
                    note += " (band outside the view)"
                else:
                    lim = 1.15 * max(emax, band)
                    ax.set_ylim(-lim, lim)
                    ax.axhspan(-band, band, color="C2", alpha=0.12,
                               label=f"+- 2 parachute lengths (+- {band:.0f} m)")
                    ax.axhline(band, color="C2", lw=0.8, ls="--")
                    ax.axhline(-band, color="C2", lw=0.8, ls="--")
            ax.text(0.01, 0.97, note, transform=ax.transAxes, va="top", fontsize="small",
                    bbox=dict(facecolor="white", alpha=0.7, edgecolor="none", pad=1.5))
        down = " (down positive)" if ch in ("Z", "Zdot") else ""
        ax.set_ylabel(f"e_{ch} [{unit}]")
        ax.set_title(f"Fig. {_ERR_FIG_NO[ch]}: error in {ch}{down}", fontsize="medium")
        ax.grid(True, alpha=0.3)
        if ch in ("Z", "Xdot"):
            ax.legend(fontsize="small", loc="lower right")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"Figs 18-23: output errors of the median model (one parachute length = 98.46 ft = "
                 f"{parachute_length:.1f} m)" + suffix)
    fig.tight_layout()
    return fig


def plot_wind_error_xcorr(result: StudyResult, data, traj: Trajectory | None = None, max_lag: int | None = None,
                          confidence: float = 0.99) -> Figure:
    """Fig. 24: normalised cross-correlation of X-wind (mean removed) and X-position error.

    See :func:`cross_correlation` for the normalisation and the confidence bounds.
    """
    xc = wind_error_xcorr(result, data, traj, max_lag=max_lag, confidence=confidence)
    fig = Figure(figsize=(8, 4.8))
    ax = fig.add_subplot()
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.vlines(xc.lags_s, 0.0, xc.r, color="C0", lw=1.2)
    ax.plot(xc.lags_s, xc.r, ".", color="C0", ms=4, label="r(tau)")
    ax.axhspan(-xc.bound, xc.bound, color="C2", alpha=0.15,
               label=f"{xc.confidence * 100:g} % bounds for no correlation (+- {xc.bound:.3f})")
    ax.set_xlabel("lag tau [s] (positive: X error follows the X-wind)")
    ax.set_ylabel("normalised cross-correlation r [-]")
    ax.set_ylim(-1.05, 1.05)
    ax.set_title("Fig. 24: cross-correlation between X-wind and X-position error")
    ax.text(0.01, 0.03,
            "r(tau) = sum_k u~(k) e~(k+tau) / (N s_u s_e); u = wind_x, e = X_meas - X_sim, both means removed\n"
            f"N = {xc.n}; |r| > bound at {xc.fraction_outside * 100:.0f} % of lags; peak |r| = "
            f"{np.max(np.abs(xc.r)):.2f} at tau = {xc.peak_lag_s:g} s",
            transform=ax.transAxes, fontsize="x-small", va="bottom")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", loc="upper right")
    fig.tight_layout()
    return fig


def plot_convergence(result: StudyResult, *, noise_floor: float | None = None, truth: Mapping | None = None) -> Figure:
    """Cost against iteration (median and quartile band of the inliers, log scale) and
    initial-vs-final ``cd_offset`` and ``cd_scale`` of every start (outliers marked)."""
    check_study(result)
    k, H = cost_history(result)
    inl = result.inliers
    fig = Figure(figsize=(14, 4.6))
    ax, *scatter = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.4, 1, 1]})
    Hp = np.where(np.isfinite(H) & (H > 0), H, np.nan)
    for i in range(Hp.shape[0]):
        ax.plot(k, Hp[i], color="C3" if result.outlier[i] else "0.6", lw=0.6, alpha=0.7, zorder=1)
    if inl.any() and np.any(np.isfinite(Hp[inl])):
        q25, med, q75 = np.nanpercentile(Hp[inl], [25, 50, 75], axis=0)
        ax.fill_between(k, q25, q75, color="C0", alpha=0.3, label="inlier quartiles", zorder=2)
        ax.plot(k, med, color="C0", lw=2, label=f"inlier median ({int(inl.sum())} starts)", zorder=3)
    ax.plot([], [], color="0.6", lw=0.8, label="single starts")
    if result.outlier.any():
        ax.plot([], [], color="C3", lw=0.8, label="outlier starts")
    if noise_floor is not None:
        ax.axhline(noise_floor, color="C2", ls=":", lw=2, label=f"noise floor {noise_floor:.4g}")
    ax.set_yscale("log")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("iteration k [-]")
    ax.set_ylabel("cost H [-]")
    ax.set_title("Convergence of the SPSA starts", fontsize="medium")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small")
    sp = result.space
    for a, name in zip(scatter, ("cd_offset", "cd_scale")):
        if name not in sp.names:
            a.set_axis_off()
            continue
        i = sp.index(name)
        x0, x1 = result.theta0[:, i], result.theta[:, i]
        lo, hi = sp.lower[i], sp.upper[i]
        a.plot([lo, hi], [lo, hi], color="0.7", lw=0.8, ls="--", label="no change")
        a.scatter(x0[inl], x1[inl], color="C0", s=22, label="inlier starts")
        if result.outlier.any():
            a.scatter(x0[~inl], x1[~inl], color="C3", marker="x", s=30, label="outliers")
        if truth is not None and name in truth.get("params", {}):
            a.axhline(float(truth["params"][name]), color="C2", lw=1.5, label="truth")
        pad = 0.03 * (hi - lo)  # starts at a bound stay visible
        a.set_xlim(lo - pad, hi + pad)
        a.set_ylim(lo - pad, hi + pad)
        a.set_aspect("equal")
        a.set_xlabel(f"initial {name} [-]")
        a.set_ylabel(f"final {name} [-]")
        a.set_title(f"{TABLE1_LABELS.get(name, name)}: initial vs final", fontsize="medium")
        a.grid(True, alpha=0.3)
        a.legend(fontsize="x-small", loc="best")
    fig.tight_layout()
    return fig
