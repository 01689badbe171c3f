"""The figure and the run folder of a campaign fit (:func:`parasim_jax.fit_campaign`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from .._io import atomic_write_text, clear_run_folder, figures_failed_markdown, run_header, save_figures

FILES = ("campaign.json", "report.md", "figures/campaign.png")


def campaign_figure(result, lower, upper) -> Figure:
    """Left: each shared factor's estimate with its 1-SE bar, drawn in its box (0 = lower,
    1 = upper bound). Right: each drop's cost per residual-sample, against the campaign's."""
    fig = Figure(figsize=(11, 4), layout="constrained")
    a, b = fig.subplots(1, 2, width_ratios=[3, 2])
    span = np.asarray(upper) - np.asarray(lower)
    z = (np.asarray(result.theta_shared) - lower) / span
    e = np.asarray(result.se_shared) / span
    y = np.arange(len(z))[::-1]
    a.errorbar(z, y, xerr=np.minimum(e, 2.0), fmt="o", color="tab:blue", capsize=3)
    a.axvline(0, color="k", lw=0.8)
    a.axvline(1, color="k", lw=0.8)
    a.set_yticks(y, [f"{n} = {v:.3g} +- {s:.2g}" for n, v, s in zip(result.shared_names, result.theta_shared,
                                                                     result.se_shared)])
    a.set_xlim(-0.6, 1.6)
    a.set_xlabel("position in the box (0 = lower bound, 1 = upper), bar = 1 SE")
    a.set_title(f"{len(result.flight_names)} drops fitted jointly: shared factors")
    a.grid(alpha=0.3)
    per = np.asarray(result.flight_costs)
    b.bar(np.arange(len(per)), per, color="tab:gray")
    b.axhline(result.cost / max(len(per), 1), color="tab:red", lw=1, label="mean over drops")
    b.set_xlabel("drop")
    b.set_ylabel("cost (chi-squared)")
    b.set_title("each drop's cost")
    b.legend(fontsize=8)
    b.grid(alpha=0.3)
    return fig


def write_campaign_run(result, campaign, out_dir, *, command: str = "", extra: dict | None = None,
                       tool: str = "parasim_jax.report.write_campaign_run", status: str = "complete") -> dict:
    """Write ``campaign.json`` (every number), ``report.md`` and ``figures/campaign.png``:
    numbers first, each file atomically; a figure that fails is listed under ``figures_failed``
    and never loses the numbers. ``campaign.json`` starts with the run folders' header, then ``format``
    (``parasim_jax.campaign``), ``version`` and ``status`` (``complete`` or ``interrupted``:
    the numbers at the last accepted step). Returns its contents."""
    out = Path(out_dir)
    clear_run_folder(out, FILES)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    shared = campaign.shared
    summary = {**run_header(tool), "format": "parasim_jax.campaign", "version": 1, "status": status,
               "command": command, "flights": list(result.flight_names),
               "boxes": {n: [float(lo), float(hi)] for n, lo, hi in zip(shared.names, shared.lower, shared.upper)},
               **result.to_dict(), **(extra or {})}
    text = json.dumps(summary, indent=2, allow_nan=False, default=float) + "\n"
    atomic_write_text(out / "campaign.json", text)
    _, failed = save_figures(out / "figures", {"campaign": lambda: campaign_figure(result, shared.lower, shared.upper)},
                             dpi=100)
    if failed:  # the run-folder convention: {figure: "ErrorType: message"}, the numbers kept
        summary["figures_failed"] = failed
        atomic_write_text(out / "campaign.json", json.dumps(summary, indent=2, allow_nan=False, default=float) + "\n")
    lines = [f"# Campaign fit: {len(result.flight_names)} drops", ""]
    if status != "complete":
        lines += [f"**Interrupted**: the numbers at the last accepted step ({result.message}).", ""]
    lines += ["```", result.table(), "```", ""]
    if result.at_bound:
        lines += [f"On a bound of their box (their SE means little; widen the box or fix them): "
                  f"{', '.join(result.at_bound)}.", ""]
    if not result.converged:
        lines += [f"Not converged ({result.message}): run more iterations (`--iterations`), or start from a better "
                  "estimate (`--start FILE.json`).", ""]
    lines += ["Standard errors: Gauss-Newton, scaled by the reduced chi-squared over all drops (white residuals). "
              "The fit is local: compare the cost with fits from other starts.", "",
              "| drop | cost (chi-squared) |", "|---|---|"]
    lines += [f"| {n} | {c:.1f} |" for n, c in zip(result.flight_names, result.flight_costs)]
    lines += ["", "![campaign](figures/campaign.png)" if not failed else figures_failed_markdown(failed)]
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    return summary
