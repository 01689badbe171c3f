"""Figures and the run folder of a descent fit (:func:`parasim_jax.fit_descent`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from .._io import atomic_write_text, clear_run_folder, run_header

_UNITS = {"X": "m", "Y": "m", "Z": "m", "Xdot": "m/s", "Ydot": "m/s", "Zdot": "m/s"}


def descent_figure(fit) -> Figure:
    """Measured and fitted channels against time, and the residuals against altitude."""
    data = fit.data
    tr = fit.predict()
    chans = list(fit.cost_fn.channels)
    fig = Figure(figsize=(12, 2.3 * len(chans)), layout="constrained")
    axs = fig.subplots(len(chans), 2, squeeze=False, width_ratios=[2, 1])
    z_model = np.asarray(tr["Z"])
    for i, c in enumerate(chans):
        m = data.mask(c)
        t = data.t[m]
        y = data.channels[c][m]
        yh = np.asarray(tr[c])[m]
        a = axs[i, 0]
        a.plot(t, y, ".", ms=2.5, color="k", label="measured")
        a.plot(data.t, np.asarray(tr[c]), color="tab:red", lw=1.2, label="fitted model")
        a.set_ylabel(f"{c} [{_UNITS.get(c, '')}]")
        a.grid(alpha=0.3)
        b = axs[i, 1]
        b.plot(y - yh, -z_model[m], ".", ms=2.5, color="tab:blue")
        b.axvline(0, color="k", lw=0.8)
        b.set_xlabel(f"residual {c} [{_UNITS.get(c, '')}]")
        b.set_ylabel("height above datum [m]")
        b.grid(alpha=0.3)
    axs[0, 0].legend(fontsize=8)
    axs[0, 0].set_title(f"{data.name}: C_d,eff = {fit.cd_eff:.3f} +- {fit.cd_eff_se:.3f}, cost {fit.cost_ratio:.1f} x noise floor")
    axs[0, 1].set_title("residuals against height")
    axs[-1, 0].set_xlabel("time [s]")
    return fig


def write_descent_run(fit, out_dir, *, command: str = "", extra: dict | None = None,
                      tool: str = "parasim_jax.report.write_descent_run") -> dict:
    """Write ``descent.json`` (every number, ``status``), ``report.md`` and
    ``figures/descent.png``: numbers first, each file atomically; a figure that fails is
    reported, never loses the numbers. ``descent.json`` starts with the run folders' header
    (:func:`parasim_jax._io.run_header`, ``tool``: the command that wrote it), then its own
    ``format`` and ``version``. Returns the ``descent.json`` contents."""
    out = Path(out_dir)
    clear_run_folder(out, ("descent.json", "report.md", "figures/descent.png"))
    (out / "figures").mkdir(parents=True, exist_ok=True)
    summary = {**run_header(tool), "format": "parasim_jax.descent", "version": 1, "status": "complete",
               "data": fit.data.name, "command": command, **fit.to_dict(), **(extra or {})}
    atomic_write_text(out / "descent.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    figure_error = None
    try:
        fig = descent_figure(fit)
        tmp = out / "figures" / ".descent.tmp.png"
        fig.savefig(tmp, dpi=100)
        tmp.replace(out / "figures" / "descent.png")
    except Exception as e:  # noqa: BLE001 - a figure never loses the numbers
        figure_error = f"{type(e).__name__}: {e}"
        summary["figure_error"] = figure_error
        atomic_write_text(out / "descent.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    lines = [f"# Descent fit: {fit.data.name}", "", "```", fit.summary(), "```", ""]
    lines.append(f"Weights: each channel's noise sigma estimated from its own samples ({summary['weights']['rule']}): "
                 + ", ".join(f"{c} {s:.3g}" for c, s in summary["weights"]["sigma"].items()) + ".")
    lines.append("")
    lines.append(f"System check: {fit.check.get('message', '')}.")
    if fit.cost_ratio > 2:
        lines += ["", f"The cost is {fit.cost_ratio:.1f} x what white noise alone would give: the model misses something "
                  "(see the residuals; `python -m parasim_jax.diagnose` looks for what)."]
    lines += ["", "![fit](figures/descent.png)" if figure_error is None else f"The figure failed: {figure_error}"]
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    return summary
