"""Figure of :func:`parasim_jax.diagnose._localise.localise`: the residuals against height and
against time, with the noise band and the significant segments shaded and labelled."""

from __future__ import annotations

from typing import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np

from ..diagnose._localise import _p_words

_UNITS = {"X": "m", "Y": "m", "Z": "m", "Xdot": "m/s", "Ydot": "m/s", "Zdot": "m/s"}


def plot_localisation(residuals: np.ndarray, channels: Sequence[str], coords: Mapping[str, np.ndarray],
                      localisation, sigma: Sequence[float], path=None):
    """Residuals of each channel (one column per channel) against height (top row, height on the
    vertical axis as altitude is read) and against time (bottom row), with the ``+-2 sigma``
    noise band and the significant segments of ``localisation`` shaded and labelled.

    Args:
        residuals: ``(n, k)`` measured minus predicted (NaN where missing) [channel units].
        channels: the ``k`` names.
        coords: needs ``"height"`` [m] and/or ``"time"`` [s] (``(n,)``); a missing one leaves its
            row out.
        localisation: a :class:`~parasim_jax.diagnose._localise.Localisation` of these residuals.
        sigma: ``(k,)`` noise sigma per channel [channel units].
        path: where to save the figure (PNG, PDF, ... by suffix); not saved when None.

    Returns:
        the matplotlib Figure.
    """
    e = np.asarray(residuals, dtype=float)
    channels = tuple(channels)
    sig = np.asarray(sigma, dtype=float)
    if e.ndim != 2 or e.shape[1] != len(channels) or sig.shape != (len(channels),):
        raise ValueError(f"plot_localisation: residuals {e.shape}, {len(channels)} channels and sigma {sig.shape} "
                         "do not match")
    rows = [c for c in ("height", "time") if c in coords]
    if not rows:
        raise ValueError("plot_localisation: coords needs 'height' or 'time'")
    k = len(channels)
    fig, axes = plt.subplots(len(rows), k, figsize=(2.6 * k + 1, 3.4 * len(rows)), squeeze=False)
    sig_by = {}
    for s in localisation.significant():
        sig_by.setdefault((s.channel, s.coordinate), []).append(s)
    for r, cname in enumerate(rows):
        v = np.asarray(coords[cname], dtype=float)
        for j, ch in enumerate(channels):
            ax = axes[r, j]
            ok = np.isfinite(e[:, j]) & np.isfinite(v)
            unit = _UNITS.get(ch, "")
            lab = f"{ch} residual" + (f" [{unit}]" if unit else "")
            if cname == "height":
                ax.plot(e[ok, j], v[ok], ".", ms=3, color="C0")
                ax.axvspan(-2 * sig[j], 2 * sig[j], color="0.85", zorder=0, label="±2σ noise")
                ax.axvline(0, color="0.4", lw=0.8)
                ax.set_xlabel(lab)
                if j == 0:
                    ax.set_ylabel("height [m]")
            else:
                ax.plot(v[ok], e[ok, j], ".", ms=3, color="C0")
                ax.axhspan(-2 * sig[j], 2 * sig[j], color="0.85", zorder=0, label="±2σ noise")
                ax.axhline(0, color="0.4", lw=0.8)
                ax.set_ylabel(lab)
                ax.set_xlabel("time [s]")
            for s in sig_by.get((ch, cname), []):
                text = f"{s.mean:+.2g} {unit}\n" + _p_words(s.p_value, s.p_from_tail).split(",")[0]
                if cname == "height":
                    ax.axhspan(s.lo, s.hi, color="C3", alpha=0.25, zorder=0.5)
                    ax.plot([s.mean, s.mean], [s.lo, s.hi], color="C3", lw=2)
                    ax.text(0.02, 0.5 * (s.lo + s.hi), text, color="C3", fontsize=8, va="center",
                            transform=ax.get_yaxis_transform())
                else:
                    ax.axvspan(s.lo, s.hi, color="C3", alpha=0.25, zorder=0.5)
                    ax.plot([s.lo, s.hi], [s.mean, s.mean], color="C3", lw=2)
                    ax.text(0.5 * (s.lo + s.hi), 0.95, text, color="C3", fontsize=8, ha="center", va="top",
                            transform=ax.get_xaxis_transform())
            if r == 0:
                ax.set_title(ch)
    axes[0, 0].legend(loc="best", fontsize=7)
    n_sig = len(localisation.significant())
    fig.suptitle(f"Where the model fails: {n_sig} significant segment(s) (shaded; level {localisation.level:g} "
                 f"over {localisation.n_tests} tests)", fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig
