"""The diagnosis in plain words (:func:`verdict`), built from the same fields as
``Diagnosis.to_dict``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ._claims import MIN_EXPLAINED, _pct
from ._models import ModelFit

if TYPE_CHECKING:
    from ._search import Diagnosis


def _estimates_text(estimates: dict) -> str:
    return ", ".join(f"{n} = {v[0]:.4g} +- {v[2]:.2g}" for n, v in estimates.items())


def _fails_text(fit: ModelFit, k: int = 3) -> str:
    fails = fit.residuals.failures()
    return f"{len(fails)} residual test(s) fail, e.g. " + "; ".join(fails[:k])


def verdict(diag: Diagnosis) -> str:
    """The diagnosis in plain words: every claim with the numbers that make it, every
    refusal to claim with its reason (the same fields as :meth:`Diagnosis.to_dict`)."""
    c = diag.candidates
    nom = diag.nominal
    n_res = diag.search.n_residuals if diag.search is not None else max(len(nom.residuals.t) * len(diag.channels), 1)
    lvl = diag.level / max(len(c), 1)
    lines = []
    if nom.residuals.passes:
        lines.append(f"The nominal model fits to the noise: its residuals pass the whiteness and cross-correlation "
                     f"tests (level {diag.level:g}); chi2/N = {nom.chi2 / n_res:.2f} (about 1 at the noise level).")
    else:
        lines.append(f"The nominal model does not fit: chi2/N = {nom.chi2 / n_res:.2f} (about 1 at the noise level); "
                     + _fails_text(nom) + ".")
    if diag.found:
        for i, st in enumerate(diag.selection[1:], 1):
            prev = diag.selection[i - 1]
            r = c[st.added]
            head = "Most likely missing" if i == 1 else "Also missing"
            lines.append(
                f"{head}: {st.added} -- {r.description} Adding it to {' + '.join(('nominal',) + prev.effects)} lowers "
                f"chi2 from {prev.fit.chi2:.1f} to {st.fit.chi2:.1f} (by {_pct(st.cost_reduction)}, "
                f"{100 * st.explained:.0f} % of the misfit above the noise; likelihood ratio "
                f"{st.lr:.1f}, p = {st.lr_p:.2g}, level {lvl:.2g}; AIC {st.fit.aic - prev.fit.aic:+.1f}, "
                f"BIC {st.fit.bic - prev.fit.bic:+.1f}); estimate {_estimates_text(st.estimates)}, clear of "
                f"'no effect' (Wald p = {st.wald_p:.2g} with coloured-residual SEs).")
        best = diag.best_fit
        lines.append(f"With {diag.best_model}: chi2/N = {best.chi2 / n_res:.2f}; "
                     + ("the residuals pass the tests." if best.residuals.passes
                        else _fails_text(best) + ", so something else may be missing too."))
        if diag.indistinguishable:
            b = c[diag.found[0]]
            others = ", ".join(f"{k} (AIC {c[k].refit.aic - b.refit.aic:+.1f})" for k in diag.indistinguishable)
            lines.append(f"These data cannot tell {b.label} apart from {others}: alone, each explains the residuals "
                         f"about equally well (AIC within {diag.aic_margin:g}). Consider them together; data that "
                         "separate them (another flight, attitude channels) would decide.")
    else:
        refitted = [r for r in c.values() if r.refit is not None]
        why = "; ".join(f"{r.label}: {', and '.join(r.reasons)}" for r in
                        sorted(refitted, key=lambda r: -r.lr)[:4] if r.reasons)
        rest = len(c) - len(refitted)
        tail = (f" The other {rest} candidate(s) were not refitted (their score tests were not significant or the "
                "base parameters mimic them)." if rest else "")
        if diag.partial:
            last = diag.selection[-1]
            lines.append(
                "Nothing in the library explains the misfit. The best combination the search found, "
                f"{' + '.join(('nominal',) + tuple(diag.partial))}, explains only {100 * diag.explained:.0f} % of the "
                f"misfit above the noise (chi2 {nom.chi2:.1f} -> {last.fit.chi2:.1f}; about "
                f"{n_res - nom.n_params} at the noise level; {MIN_EXPLAINED:.0%} needed to claim it): a partial "
                "explanation, not the missing physics. No effect is claimed."
                + (f" Not added: {why}." if why else ""))
        elif nom.residuals.passes:
            lines.append("No effect is claimed, and none is needed: " + (why + "." if why else "") + tail)
        else:
            lines.append("Nothing in the library explains the misfit. No effect is claimed: " + (why + "." if why else "")
                         + tail)
        if not nom.residuals.passes and getattr(diag, "air_profile", None) is None:
            lines.append("Library-free next steps: ps.air_profile(data) estimates a smoothing-spline air-velocity "
                         "correction against height with the parameters (with SE bands, plain words and a ready-to-"
                         "paste AbstractEffect template); the localisation below says where to look.")
    loc = getattr(diag, "localisation", None)
    if loc is not None and not diag.best_fit.residuals.passes:
        sent = loc.summary()
        if sent:
            lines.append("Where the " + ("best" if diag.found else "nominal") + " model fails: " + " ".join(sent))
    prof = getattr(diag, "air_profile", None)
    if prof is not None:
        sent = prof.sentences()
        if sent:
            lines.append("Library-free air-velocity profile (a smoothing spline in height fitted with the parameters): "
                         + " ".join(sent))
    prof = getattr(diag, "force_profile", None)
    if prof is not None:
        sent = prof.sentences()
        if sent:
            lines.append("Library-free force profile (a smoothing spline in time fitted with the parameters): "
                         + " ".join(sent))
    weak = [r for r in c.values() if r.distinguishability < 0.2 and r.mimicked_by and not r.claimable
            and r.label not in diag.found]
    if weak:
        lines.append("Cannot be separated from the base parameters with these channels (confounded, so never "
                     "claimed from these data): "
                     + "; ".join(f"{r.label} (mimicked by {' and '.join(r.mimicked_by)}, "
                                 f"{100 * r.distinguishability:.0f} % distinguishable)" for r in weak) + ".")
    if diag.hint is not None and any(diag.hint.significant.values()):
        lines.append("Library-independent hint (equation-error force): " + " | ".join(
            s for s, ax in zip(diag.hint.sentences(), ("north", "east", "down")) if diag.hint.significant[ax]))
    periodic = {ch: pk for ch, pk in diag.periodic.items() if pk and pk.get("significant")}
    if periodic:
        from ._periodic import p_text

        head = (f"With {diag.best_model}, the residuals still oscillate" if diag.found
                else "The nominal model's residuals oscillate")
        lines.append(head + ": " + "; ".join(
            f"{ch} with a period of {pk['period_s']:.1f} s and an amplitude of {pk['amplitude']:.2g} "
            f"{'m/s' if ch.endswith('dot') else 'm'} ({p_text(pk)})" for ch, pk in periodic.items())
            + ". A periodic motion of that period (a canopy circling, coning or swinging, or a wind that changes with "
            "height) may be what is missing"
            + (f" (the library's {', '.join(sorted(diag.tuned_periods))} took the strongest period: "
               + "; ".join(f"{k}: {'claimed' if k in diag.found else ('; '.join(c[k].reasons) or 'not claimed') if c[k].refit is not None else 'not refitted'}"
                           for k in sorted(diag.tuned_periods) if k in c) + ")" if diag.tuned_periods else "")
            + "; otherwise write it as an AbstractEffect and test it with diagnose (--effects FILE.py).")
    cd = diag.effective_cd()
    if cd.get("value") is not None:
        se = "" if cd.get("se") is None else f" +- {cd['se']:.2g} (1 SE, coloured residuals)"
        lines.append(f"Effective C_d of the best model ({cd['model']}): {cd['value']:.4g}{se}.")
    on_bound = diag.at_bound()
    if on_bound:
        lines.append(f"On a bound of their box in the best model ({diag.best_model}; estimates and SEs not meaningful; "
                     "widen the box or fix them): " + ", ".join(on_bound) + ".")
    return "\n".join(lines)
