"""Figures, tables and the run folder of the missing-physics diagnosis."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from ._compare_report import clean_json

_UNITS = {"X": "m", "Y": "m", "Z": "m", "Xdot": "m/s", "Ydot": "m/s", "Zdot": "m/s",
          "phi": "rad", "theta": "rad", "psi": "rad", "p": "rad/s", "q": "rad/s", "r": "rad/s"}


def _after(diag):
    """The model to show "after": the last ladder step, else the best candidate's refit."""
    if diag.ladder:
        return diag.ladder[-1]
    if diag.found:
        return diag.best_fit
    return None


def _label(fit) -> str:
    return "nominal" if not fit.effects else "+ " + " + ".join(fit.effects)


def plot_residuals(diag, path=None):
    """Residual time series per channel, before (nominal) and after, with the +-2 sigma band."""
    after = _after(diag)
    ch = diag.channels
    fig, axes = plt.subplots(len(ch), 1, figsize=(9, 1.8 * len(ch)), sharex=True)
    axes = np.atleast_1d(axes)
    t = diag.nominal.residuals.t
    for j, (ax, c) in enumerate(zip(axes, ch)):
        # each channel at its own samples (NaN where it was not sampled, on multi-rate data)
        for f, color in ((diag.nominal, "tab:red"), (after, "tab:blue")):
            if f is None:
                continue
            r = f.residuals.residuals[:, j]
            ok = np.isfinite(r)
            sparse = ok.sum() < 0.5 * ok.size
            ax.plot(t[ok], r[ok], color=color, lw=1, marker="." if sparse else None, ms=3, label=_label(f))
        s = diag.sigma[c]
        ax.axhspan(-2 * s, 2 * s, color="0.85", zorder=0, label="±2σ noise")
        ax.set_ylabel(f"{c} [{_UNITS.get(c, '')}]")
    axes[0].legend(loc="upper left", fontsize=8, ncol=3)
    axes[0].set_title(f"{diag.dataset}: residuals (measured − predicted)")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return _save(fig, path)


def plot_whiteness(diag, path=None):
    """Residual autocorrelation per channel with the 99 % band (MATLAB ``resid``), before and after."""
    after = _after(diag)
    ch = diag.channels
    fig, axes = plt.subplots(2, math.ceil(len(ch) / 2), figsize=(10, 5), sharey=True)
    for ax, c in zip(np.ravel(axes), ch):
        ra = diag.nominal.residuals
        lags = np.arange(len(ra.acf[c]))  # the channel's own lags (its own samples)
        ax.stem(lags[1:], ra.acf[c][1:], linefmt="tab:red", markerfmt=".", basefmt=" ", label="nominal")
        if after is not None:
            la = np.arange(len(after.residuals.acf[c]))
            ax.plot(la[1:], after.residuals.acf[c][1:], "o-", color="tab:blue", ms=3, lw=1, label=_label(after))
        band = ra.bands.get(c, ra.band)
        ax.axhspan(-band, band, color="0.85", zorder=0)
        ax.set_title(f"{c}: LB p = {ra.stats[c].whiteness_p:.1g}" + (
            f" → {after.residuals.stats[c].whiteness_p:.2g}" if after is not None else ""), fontsize=9)
        ax.set_xlabel("lag [samples]")
    np.ravel(axes)[0].legend(fontsize=7)
    fig.suptitle("Residual autocorrelation with the 99 % band of a white residual")
    fig.tight_layout()
    return _save(fig, path)


def plot_xcorr(diag, path=None):
    """Largest |cross-correlation| of each channel's residual with each regressor (nominal
    and after); a dot marks a significant correlation."""
    after = _after(diag)
    fits = [diag.nominal] + ([after] if after is not None else [])
    fig, axes = plt.subplots(1, len(fits), figsize=(5.5 * len(fits), 3.8), squeeze=False)
    for ax, f in zip(axes[0], fits):
        ra = f.residuals
        regs = list(next(iter(ra.xcorr.values())).keys())
        M = np.array([[ra.xcorr[c][u]["max_abs"] for u in regs] for c in ra.channels])
        im = ax.imshow(M, vmin=0, vmax=1, cmap="magma_r", aspect="auto")
        for i, c in enumerate(ra.channels):
            for k, u in enumerate(regs):
                if ra.xcorr[c][u]["correlated"]:
                    ax.plot(k, i, "o", color="cyan", ms=4)
        ax.set_xticks(range(len(regs)), regs, rotation=45, ha="right", fontsize=8)
        ax.set_yticks(range(len(ra.channels)), ra.channels)
        bands = [ra.bands.get(c, ra.band) for c in ra.channels]
        btxt = f"{ra.band:.2f}" if max(bands) - min(bands) < 5e-3 else f"{min(bands):.2f}..{max(bands):.2f}"
        ax.set_title(f"{_label(f)}: max |r|, 99 % band {btxt}", fontsize=9)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8)
    return _save(fig, path)


def plot_ranking(diag, path=None):
    """The evidence per candidate: score statistic and, for refitted ones, the AIC drop."""
    labels = diag.ranking
    c = diag.candidates
    fig, axes = plt.subplots(1, 2, figsize=(11, 0.35 * len(labels) + 1.5), sharey=True)
    y = np.arange(len(labels))[::-1]
    score = [max(c[k].score, 1e-3) for k in labels]
    col = ["tab:green" if k in diag.found else ("tab:olive" if c[k].claimable else
                                                ("tab:orange" if c[k].significant else "0.6")) for k in labels]
    axes[0].barh(y, score, color=col)
    axes[0].set_xscale("log")
    axes[0].set_xlabel("score statistic at 'effect off' (log)")
    axes[0].set_yticks(y, labels)
    crit = [c[k].refit.aic - diag.nominal.aic if c[k].refit is not None else 0.0 for k in labels]
    axes[1].barh(y, [-v for v in crit], color=col)
    axes[1].set_xscale("symlog")
    axes[1].set_xlabel("AIC drop after the refit (symlog; 0 = not refitted or no gain)")
    fig.suptitle(f"{diag.dataset}: candidate effects (green: claimed, olive: claimable alone, "
                 "orange: lowers the cost significantly but not claimable)")
    fig.tight_layout()
    return _save(fig, path)


def plot_identifiability(diag, path=None):
    """Parameter correlation matrix and SE as a fraction of the bound range (base model)."""
    idf = diag.identifiability
    fig, axes = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1.2, 1]})
    im = axes[0].imshow(np.nan_to_num(idf.corr), vmin=-1, vmax=1, cmap="RdBu_r")
    axes[0].set_xticks(range(len(idf.names)), idf.names, rotation=90, fontsize=7)
    axes[0].set_yticks(range(len(idf.names)), idf.names, fontsize=7)
    axes[0].set_title("correlation of the estimates (Cramér–Rao)")
    fig.colorbar(im, ax=axes[0], shrink=0.8)
    rel = np.minimum(idf.relative_se("hac"), 10.0)
    axes[1].barh(np.arange(len(idf.names))[::-1], rel, color=["tab:red" if r >= 0.1 else "tab:blue" for r in rel])
    axes[1].set_yticks(np.arange(len(idf.names))[::-1], idf.names, fontsize=7)
    axes[1].set_xscale("log")
    axes[1].axvline(0.1, color="k", ls="--", lw=0.8)
    axes[1].set_xlabel("SE (coloured-residual) / bound range; red: not identifiable (≥ 0.1)")
    fig.tight_layout()
    return _save(fig, path)


def plot_ladder(diag, path=None):
    """The cost ladder from the nominal model through each added effect."""
    fits = diag.ladder
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.bar(range(len(fits)), [f.pem_cost for f in fits], color="tab:blue")
    ax.set_xticks(range(len(fits)), [_label(f) for f in fits], rotation=20, ha="right")
    ax.set_yscale("log")
    ax.set_ylabel("PEM cost (Eqn 21)")
    for i, f in enumerate(fits):
        ax.text(i, f.pem_cost, "pass" if f.residuals.passes else "fail", ha="center", va="bottom", fontsize=8)
    ax.set_title("cost ladder (pass/fail: residual tests)")
    fig.tight_layout()
    return _save(fig, path)


def plot_hint(diag, path=None):
    """The equation-error specific force per NED axis and its sparse-regression fit."""
    h = diag.hint
    fig, axes = plt.subplots(3, 1, figsize=(9, 6), sharex=True)
    for i, (ax, name) in enumerate(zip(axes, ("north", "east", "down"))):
        ax.plot(h.t, h.residual_force[:, i], color="0.4", lw=1)
        ax.set_ylabel(f"{name} [m/s²]")
        terms = ", ".join(h.terms[name]) or "none"
        ax.set_title(f"{name}: features kept: {terms} (R² {h.r2[name]:.2f})", fontsize=9)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("Equation-error force: measured acceleration − model acceleration at the measured motion")
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path):
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return Path(path)
    return fig


def truth_check(diag, truth) -> dict:
    """Compare with a synthetic truth: the hidden effect, its estimate in standard errors,
    and each relevant model's PEM cost over the noise floor."""
    from ..data import noise_floor

    # E[H] = sum_c N_c P_cc sigma_c^2 with each channel's own sample count N_c (multi-rate data)
    counts = diag.search.mask.sum(axis=0)
    if np.all(counts == len(diag.nominal.residuals.t)):
        floor = noise_floor(truth, diag.search.pem_weights, len(diag.nominal.residuals.t), channels=diag.channels)
    else:
        floor = float(sum(noise_floor(truth, {c: float(w)}, int(n_c), channels=(c,))
                          for c, w, n_c in zip(diag.channels, diag.search.pem_weights, counts)))
    hidden = dict(truth.get("effect_params", {}))
    labels = sorted({k.split(".")[0] for k in hidden})
    out = {"noise_floor": floor, "hidden_effects": labels, "hidden_params": hidden,
           "nominal_cost_over_floor": diag.nominal.pem_cost / floor, "found_hidden": None, "estimates": {}}
    if labels:
        out["found_hidden"] = all(lab in diag.found for lab in labels)
        for lab in labels:
            r = diag.candidates.get(lab)
            if r is None or r.refit is None:
                continue
            out[f"{lab}_cost_over_floor"] = r.refit.pem_cost / floor
            for n, (v, se_c, se_h) in r.estimates.items():
                tv = hidden.get(n)
                se = se_h if math.isfinite(se_h) and se_h > 0 else se_c
                out["estimates"][n] = {"estimate": v, "truth": tv, "se": se,
                                       "error_in_se": (v - tv) / se if tv is not None and se > 0 else None}
    else:
        out["found_hidden"] = not diag.found
    return out


def diagnosis_markdown(diag, truth_summary=None) -> str:
    d = diag
    lines = [f"# Diagnosis of `{d.dataset}`", "", "## Verdict", "", *d.verdict.split("\n"), ""]
    lines += ["## Residuals of the nominal model", "",
              "| channel | RMSE | bias | fit % | Theil U | noise σ | Ljung–Box p | white |", "|---|---|---|---|---|---|---|---|"]
    for c, s in d.nominal.residuals.stats.items():
        lines.append(f"| {c} | {s.rmse:.4g} | {s.bias:+.3g} | {s.fit_percent:.2f} | {s.theil:.3g} | {s.sigma:.3g} | "
                     f"{s.whiteness_p:.2g} | {'yes' if s.white else 'no'} |")
    counts = {c: s.n_samples for c, s in d.nominal.residuals.stats.items()}
    if len(set(counts.values())) > 1:
        lines += ["", "Multi-rate data: each channel's statistics use its own samples ("
                  + ", ".join(f"{c} {n}" for c, n in counts.items()) + ")."]
    lines += ["", "## Candidate effects", "",
              "χ² drop, LR p, ΔAIC and ΔBIC compare each refit with the nominal fit (one σ, one χ²); "
              "an effect is claimed only if its LR is significant, its estimate is clear of 'no effect' "
              "(Wald, coloured-residual SE) and not on a bound.", "",
              "| rank | effect | score | dof | score p | distinguishable | χ² drop | LR p | ΔAIC | ΔBIC | estimates (± SE) | why not claimed |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for i, k in enumerate(d.ranking, 1):
        r = d.candidates[k]
        if r.refit is not None:
            est = "; ".join(f"{n} = {v[0]:.4g} ± {v[2]:.2g}" for n, v in r.estimates.items())
            why = "claimable" if r.claimable else "; ".join(r.reasons)
            extra = (f"{100 * r.cost_reduction:.2g} % | {r.lr_p:.2g} | {r.refit.aic - d.nominal.aic:+.1f} | "
                     f"{r.refit.bic - d.nominal.bic:+.1f} | {est} | {why}")
        else:
            extra = "not refitted | | | | | "
        mark = " **(found)**" if k in d.found else ""
        lines.append(f"| {i} | {k}{mark} | {r.score:.1f} | {r.score_dof} | {r.score_p:.2g} | "
                     f"{100 * r.distinguishability:.0f} % | {extra} |")
    idf = d.identifiability
    lines += ["", "## Identifiability of the base parameters (at the nominal fit)", "", "```", idf.summary(), "```", "",
              "Strongest correlations: " + "; ".join(f"{a}–{b} {c:+.3f}" for a, b, c in idf.strongest_correlations(5)),
              "", "Least-informed combinations (eigenvectors of the range-scaled information):", ""]
    for u in idf.unidentifiable_directions():
        comp = ", ".join(f"{k} {v:+.2f}" for k, v in u["components"].items())
        lines.append(f"- SE along it {u['se_fraction_of_range']:.3g} × range: {comp}")
    if d.hint is not None:
        lines += ["", "## Library-independent hint (equation-error force, sparse regression)", ""]
        lines += [f"- {s}" for s in d.hint.sentences()]
        lines.append(f"- equivalent horizontal wind error: ({d.hint.equivalent_wind[0]:+.2f}, "
                     f"{d.hint.equivalent_wind[1]:+.2f}) m/s (north, east)")
    if len(d.selection) > 0:
        n_res = d.search.n_residuals if d.search is not None else 1
        lines += ["", "## Forward selection", "",
                  "Each step adds the claimable effect with the lowest AIC to the model above it, refitted from "
                  "that model's optimum.", "",
                  "| step | model | χ² | χ²/N | AIC | BIC | LR p (vs step above) | residual tests |",
                  "|---|---|---|---|---|---|---|---|"]
        for i, st in enumerate(d.selection):
            lab = " + ".join(("nominal",) + tuple(st.effects))
            lrp = "" if st.added is None else f"{st.lr_p:.2g}"
            lines.append(f"| {i} | {lab} | {st.fit.chi2:.1f} | {st.fit.chi2 / n_res:.3f} | {st.fit.aic:.1f} | "
                         f"{st.fit.bic:.1f} | {lrp} | {'pass' if st.fit.residuals.passes else 'fail'} |")
        last = d.selection[-1]
        if last.tried:
            lines += ["", "Not added at the last step:", ""]
            lines += [f"- {k}: {'; '.join(v)}" for k, v in last.tried.items()]
    if d.ladder:
        lines += ["", "## Cost ladder", "", "| model | PEM cost | χ² | AIC | BIC | residual tests |", "|---|---|---|---|---|---|"]
        for f in d.ladder:
            lines.append(f"| {_label(f)} | {f.pem_cost:.5g} | {f.chi2:.1f} | {f.aic:.1f} | {f.bic:.1f} | "
                         f"{'pass' if f.residuals.passes else 'fail'} |")
    if truth_summary is not None:
        t = truth_summary
        lines += ["", "## Against the synthetic truth", "",
                  f"- hidden effect(s): {', '.join(t['hidden_effects']) or 'none'}; found: {t['found_hidden']}",
                  f"- nominal cost / noise floor: {t['nominal_cost_over_floor']:.3f}"]
        for lab in t["hidden_effects"]:
            if f"{lab}_cost_over_floor" in t:
                lines.append(f"- with {lab}: cost / noise floor {t[f'{lab}_cost_over_floor']:.3f}")
        for n, e in t["estimates"].items():
            lines.append(f"- {n}: {e['estimate']:.4g} (truth {e['truth']:.4g}, {e['error_in_se']:+.1f} SE)")
    lines += ["", "## Timings", "", ", ".join(f"{k} {v:.1f} s" for k, v in d.timings.items()), ""]
    return "\n".join(lines)


#: The files a diagnosis run writes (a reused folder is cleared of them first).
RUN_FILES = ("diagnosis.json", "summary.json", "ranking.csv", "report.md", "nominal_estimate.json",
             *(f"figures/{f}.png" for f in ("residuals", "whiteness", "cross_correlation", "ranking", "identifiability",
                                             "ladder", "force_hint", "localisation", "air_profile",
                                             "force_profile")))


def write_diagnosis_run(diag, out_dir, truth=None, status: str = "complete", extra=None, status_reason=None,
                        signals=None, tool: str = "parasim_jax.report.write_diagnosis_run") -> dict:
    """Write a diagnosis run folder: the numbers first -- ``diagnosis.json`` (also as
    ``summary.json``) and ``ranking.csv`` -- then ``figures/*.png`` and ``report.md``. Every
    file is written under a temporary name and renamed; the files of an earlier run in the
    same folder are removed first; a figure that fails is listed under ``figures_failed``
    (the numbers are kept). ``extra`` (JSON-ready: the command line, the data check) is kept
    under ``extra``. With ``signals`` (a :class:`~parasim_jax._interrupt.StopSignals`), a
    signal that arrives while the figures are drawn skips those left (``status``
    interrupted; the numbers are complete). The JSON starts with the run folders' header
    (:func:`parasim_jax._io.run_header`, ``tool``: the command that wrote it). Returns the JSON
    dict (with ``status``)."""
    import io

    from .._io import atomic_write_text, clear_run_folder, run_header

    out = Path(out_dir)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    clear_run_folder(out, RUN_FILES)
    from ..data import read_truth

    truth_dict = read_truth(truth) if isinstance(truth, (str, Path)) else truth
    s = {**run_header(tool), **diag.to_dict()}
    s["status"] = status
    s["status_reason"] = status_reason
    if extra is not None:
        s["extra"] = dict(extra)
    ts = truth_check(diag, truth_dict) if truth_dict is not None else None
    if ts is not None:
        s["truth"] = ts
    s = clean_json(s)

    def write_json():
        for name in ("diagnosis.json", "summary.json"):
            atomic_write_text(out / name, json.dumps(s, indent=2) + "\n")

    write_json()
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["rank", "effect", "score", "score_dof", "score_p", "distinguishability", "refitted",
                "cost_reduction", "lr", "lr_p", "wald_p", "delta_aic", "delta_bic", "significant", "claimable",
                "found", "reasons_not_claimed"])
    for i, k in enumerate(diag.ranking, 1):
        r = diag.candidates[k]
        ref = r.refit is not None
        w.writerow([i, k, r.score, r.score_dof, r.score_p, r.distinguishability, ref,
                    r.cost_reduction if ref else "", r.lr if ref else "", r.lr_p if ref else "",
                    r.wald_p if ref else "",
                    r.refit.aic - diag.nominal.aic if ref else "", r.refit.bic - diag.nominal.bic if ref else "",
                    r.significant, r.claimable, k in diag.found, "; ".join(r.reasons) if ref else "not refitted"])
    atomic_write_text(out / "ranking.csv", buf.getvalue())
    fig = out / "figures"
    plots = {"residuals": plot_residuals, "whiteness": plot_whiteness, "cross_correlation": plot_xcorr,
             "ranking": plot_ranking, "identifiability": plot_identifiability}
    if diag.ladder:
        plots["ladder"] = plot_ladder
    if diag.hint is not None:
        plots["force_hint"] = plot_hint
    if getattr(diag, "localisation", None) is not None:
        plots["localisation"] = plot_localisation_of
    if getattr(diag, "air_profile", None) is not None:
        plots["air_profile"] = lambda d, path: d.air_profile.figure(path)
    if getattr(diag, "force_profile", None) is not None:
        plots["force_profile"] = lambda d, path: d.force_profile.figure(path)
    failed = {}
    n0 = len(signals.received) if signals is not None else 0
    for name, fn in plots.items():
        if signals is not None and len(signals.received) > n0:
            failed[name] = "skipped: interrupted"
            continue
        try:
            f = fn(diag, fig / f".{name}.tmp.png")
            (fig / f".{name}.tmp.png").replace(fig / f"{name}.png")
            if isinstance(f, plt.Figure):
                plt.close(f)
        except Exception as e:  # noqa: BLE001 -- a figure never loses the numbers
            failed[name] = f"{type(e).__name__}: {e}"
            (fig / f".{name}.tmp.png").unlink(missing_ok=True)
    if signals is not None and len(signals.received) > n0:
        s["status"] = "interrupted"
        s["status_reason"] = (f"{signals.received[n0]} while the figures were drawn: the numbers are complete; "
                              f"figures not drawn: {', '.join(k for k, v in failed.items() if v.startswith('skipped'))}")
    if failed:
        s["figures_failed"] = failed
    if failed or s["status"] != status:
        write_json()
    atomic_write_text(out / "report.md", diagnosis_markdown(diag, ts) + (
        "\n## Figures that failed\n\n" + "\n".join(f"- {k}: {v}" for k, v in failed.items()) + "\n" if failed else ""))
    return s


def plot_localisation_of(diag, path=None):
    """Residuals of the best model against height and time, with the localised segments."""
    from ._localise_figure import plot_localisation

    fit = diag.best_fit
    s = diag.search
    coords = s.regressors(fit.theta, s.predict(fit.theta[None])[2][0])
    return plot_localisation(fit.residuals.residuals, diag.channels, coords, diag.localisation,
                             np.asarray(s.sigma), path=path)
