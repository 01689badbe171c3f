"""The claim rules of the missing-physics search: the evidence for one candidate effect
(:class:`CandidateResult`), :func:`judge` (likelihood ratio, Wald test, bounds, share of the
misfit explained), the refits of the chosen candidates and the forward selection.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from ..estimate._uncertainty import active_mask
from ._stats import chi2_sf
from ._models import CandidateModels, ModelFit


@dataclasses.dataclass
class CandidateResult:
    """The evidence for one candidate effect.

    Attributes:
        label, description: the effect and the first line of its docstring.
        parameters: its parameter names.
        score, score_dof, score_p: the Lagrange-multiplier (score) statistic at "effect off"
            (no refit), its degrees of freedom and chi-squared p-value.
        distinguishability: the smallest, over the effect's parameters, fraction of the
            parameter's sensitivity that the base parameters cannot reproduce
            (``|M J_b| / |J_b|``, ``M`` the projector off the base Jacobian): near 0 means
            the base model can mimic the effect (e.g. a density factor vs the drag
            coefficient), so its score is small however large the effect.
        mimicked_by: the base parameters that best reproduce the effect's sensitivity.
        predicted_reduction: the chi-squared reduction the linearised refit predicts, with
            its step shortened to stay inside the effect's bounds (the refit order).
        relative_se: the effect's largest Cramer-Rao SE at "effect off" (base parameters
            free) as a fraction of its bound range: at 1 or more the data cannot see it.
        refit: the augmented model's :class:`ModelFit` (top candidates only), with
            ``lr``/``lr_p`` (likelihood ratio against the equally polished nominal model),
            ``cost_reduction`` (fraction of the nominal PEM cost) and ``estimates``
            (``{name: (value, se_crlb, se_hac)}``).
        significant: the refit's likelihood ratio is significant at the family-wise level
            divided by the number of candidates (Bonferroni); False when not refitted (the
            score alone never makes a claim: ``score_p`` is reported beside it).
        wald, wald_p: the Wald statistic of the estimate against "no effect" with the
            coloured-residual (Newey-West) covariance, and its p-value.
        on_bound: the effect's parameters whose estimate sits on a bound of its box.
        refit_failed: the refit's simulation failed or it ended worse than the nominal fit.
        explained: the share of the nominal misfit above the noise the refit removes.
        claimable: all of :func:`judge`'s conditions hold (significant, clear of "no
            effect", not on a bound, refit sound); ``reasons``: the ones that did not, in words.
        reference: the model the refit is compared with (``"nominal"``).
    """

    label: str
    description: str
    parameters: tuple[str, ...]
    score: float
    score_dof: int
    score_p: float
    distinguishability: float
    mimicked_by: tuple[str, ...]
    predicted_reduction: float = 0.0
    relative_se: float = 0.0
    refit: ModelFit | None = None
    lr: float | None = None
    lr_p: float | None = None
    cost_reduction: float | None = None
    estimates: dict | None = None
    significant: bool = False
    wald: float | None = None
    wald_p: float | None = None
    on_bound: tuple = ()
    refit_failed: bool = False
    claimable: bool = False
    reasons: list = dataclasses.field(default_factory=list)
    reference: str = "nominal"
    explained: float = 0.0

    @property
    def score_z(self) -> float:
        """Wilson-Hilferty normal equivalent of the score statistic (ranks across dof)."""
        k = max(self.score_dof, 1)
        x = max(self.score, 0.0)
        return ((x / k) ** (1 / 3) - (1 - 2 / (9 * k))) / math.sqrt(2 / (9 * k))

    def to_dict(self, names) -> dict:
        d = {
            "label": self.label, "description": self.description, "parameters": list(self.parameters),
            "score": self.score, "score_dof": self.score_dof, "score_p": self.score_p, "score_z": self.score_z,
            "distinguishability": self.distinguishability, "mimicked_by": list(self.mimicked_by),
            "predicted_reduction": self.predicted_reduction, "relative_se": self.relative_se,
            "significant": self.significant, "claimable": self.claimable, "refitted": self.refit is not None,
            "reasons_not_claimed": list(self.reasons) if self.refit is not None else ["not refitted"],
        }
        if self.refit is not None:
            d.update({
                "lr": self.lr, "lr_p": self.lr_p, "cost_reduction": self.cost_reduction,
                "cost_reduction_definition": "(chi2_nominal - chi2_refit) / chi2_nominal, the LR test's chi2",
                "wald": self.wald, "wald_p": self.wald_p, "explained": self.explained, "on_bound": list(self.on_bound),
                "refit_failed": self.refit_failed, "chi2": self.refit.chi2,
                "aic": self.refit.aic, "bic": self.refit.bic, "pem_cost": self.refit.pem_cost,
                "residuals_pass_after": self.refit.residuals.passes,
                "estimates": {k: {"value": v[0], "se_crlb": v[1], "se_hac": v[2]} for k, v in self.estimates.items()},
            })
        return d


#: The least share of the model's misfit above the noise one forward-selection step must remove.
MIN_STEP_EXPLAINED = 0.25
#: The least share of the nominal misfit above the noise the selected effects together must
#: explain to be claimed as the missing physics (else they are reported as a partial explanation).
MIN_EXPLAINED = 0.8

#: Relative tolerance on chi-squared below which a nested refit counts as "no worse" than
#: the model it extends (round-off of the same cost evaluated twice).
NESTED_RTOL = 1e-9


def judge(search: "CandidateModels", r: CandidateResult, fit: ModelFit, reference: ModelFit,
          effects: tuple[str, ...], *, level: float, m: int) -> CandidateResult:
    """Fill ``r``'s evidence from the refit ``fit`` of ``reference`` + ``r.label`` (nested).

    One sigma (the search's), one likelihood (``chi2``) and one definition: the likelihood
    ratio ``LR = chi2_ref - chi2_fit``, the reported cost reduction ``LR / chi2_ref``, and
    the AIC/BIC differences all come from the same two chi-squared values. The effect is
    *claimable* when (a) the refit succeeded and is no worse than the model it extends, (b)
    the LR is significant at ``level / m`` (Bonferroni over the candidates), (c) its
    estimate is clear of "no effect": the Wald statistic with the coloured-residual
    (Newey-West) covariance is significant at the same level, and (d) no estimate of it sits
    on a bound of its box (the size would then be set by the box, not by the data), and (e)
    it explains at least :data:`MIN_STEP_EXPLAINED` of the reference model's misfit above the
    noise (``LR / (chi2_ref - (N - p_ref))``, N the samples, p_ref its free parameters).
    ``r.reasons`` says which of these failed, in words. (The effects the forward selection
    adds are claimed only if together they explain :data:`MIN_EXPLAINED` of the nominal
    misfit: see :func:`diagnose`.)
    """
    k = len(r.parameters)
    r.refit = fit
    ok = int(fit.status) == 0 and math.isfinite(fit.chi2)
    r.refit_failed = bool(not ok or fit.chi2 > reference.chi2 * (1 + NESTED_RTOL) + 1e-12)
    r.lr = max(reference.chi2 - fit.chi2, 0.0) if ok else 0.0
    r.lr_p = chi2_sf(r.lr, k)
    r.cost_reduction = r.lr / reference.chi2 if reference.chi2 > 0 else 0.0
    excess = reference.chi2 - (search.n_residuals - reference.n_params)
    r.explained = float(min(r.lr / excess, 1.0)) if excess > 0 and r.lr > 0 else (1.0 if r.lr > 0 else 0.0)
    r.reference = " + ".join(("nominal",) + tuple(reference.effects))
    idf = search.identifiability(fit.theta, effects)
    ix = [idf.names.index(n) for n in r.parameters]
    est = np.array([float(fit.theta[search.space.index(n)]) for n in r.parameters])
    off = np.array([float(search.theta(search.z_off)[search.space.index(n)]) for n in r.parameters])
    r.estimates = {n: (float(v), float(idf.se_crlb[i]), float(idf.se_hac[i])) for n, v, i in zip(r.parameters, est, ix)}
    cov = idf.cov_hac if idf.cov_hac is not None else None
    if cov is not None and ok:
        C = np.asarray(cov)[np.ix_(ix, ix)]
        d = est - off
        Ci = np.linalg.pinv(C, rcond=1e-12)
        r.wald = float(d @ Ci @ d)
        r.wald_p = chi2_sf(r.wald, max(int(np.linalg.matrix_rank(C, tol=1e-12 * max(np.max(np.abs(C)), 1e-300))), 1))
    else:
        r.wald, r.wald_p = None, 1.0
    on = active_mask(np.asarray(fit.theta, dtype=float), search.lower, search.lower + search.span)
    r.on_bound = tuple(n for n in r.parameters if on[search.space.index(n)] != 0)
    lvl = level / m
    r.significant = bool(ok and not r.refit_failed and r.lr_p < lvl)
    reasons = []
    if not ok:
        reasons.append("its refit's simulation failed")
    elif r.refit_failed:
        reasons.append(f"its refit ended worse than {r.reference} (chi2 {fit.chi2:.1f} > {reference.chi2:.1f}), "
                       "which a nested model cannot: the search did not converge")
    if ok and not r.significant and not r.refit_failed:
        reasons.append(("its refit does not lower the cost" if r.lr <= 0 else
                        f"its refit lowers the cost by only {_pct(r.cost_reduction)} (p = {r.lr_p:.2g}, "
                        f"level {lvl:.2g})"))
    if ok and r.significant and not (r.wald_p < lvl):
        reasons.append(f"its estimate is not clear of 'no effect' at the coloured-residual SE "
                       f"(Wald p = {r.wald_p:.2g}, level {lvl:.2g})")
    if r.significant and r.explained < MIN_STEP_EXPLAINED:
        reasons.append(f"it explains only {100 * r.explained:.0f} % of the misfit above the noise (chi2 "
                       f"{reference.chi2:.1f} -> {fit.chi2:.1f}; about {search.n_residuals - reference.n_params} at "
                       "the noise level): it helps, but something else is missing")
    if r.on_bound:
        reasons.append("its estimate sits on a bound of its box (" + ", ".join(
            f"{n} = {r.estimates[n][0]:.4g}" for n in r.on_bound) + "), so the data set its size only to the box")
    r.reasons = reasons
    r.claimable = bool(not reasons)
    return r


def _pct(x: float) -> str:
    """A fraction as a percentage in words-friendly precision (never negative: callers pass >= 0)."""
    x = 100 * max(float(x), 0.0)
    return f"{x:.2g} %" if x < 1 else f"{x:.1f} %"


def _refit_jobs(search: "CandidateModels", chosen: Sequence[str], nominal: ModelFit,
                starts: Sequence[np.ndarray]) -> list[tuple]:
    """``[(label, k, z)]``: each candidate's starts in order, ``k`` 0 the nominal optimum,
    ``1..len(starts)`` the ``starts``, then its extra starts from the nominal optimum."""
    z_nom = search.z(nominal.theta)
    return [(lab, k, z) for lab in chosen
            for k, z in enumerate([z_nom, *starts, *search.extra_starts(lab, z_nom)])]


def _judge_best(search, results, chosen, jobs, fits, nominal, *, level, m) -> None:
    best: dict = {}
    for (lab, _, _), f in zip(jobs, fits):
        if lab not in best or f.chi2 < best[lab].chi2:
            best[lab] = f
    for lab in chosen:
        judge(search, results[lab], best[lab], nominal, (lab,), level=level, m=m)


def refit_candidates(search: "CandidateModels", results: dict, chosen: Sequence[str], nominal: ModelFit,
                     starts: Sequence[np.ndarray], *, level: float, m: int, progress: bool = False) -> None:
    """Refit each ``chosen`` candidate (nominal + it) and judge it against ``nominal``.

    Every candidate starts from the nominal optimum itself with the effect off (so a nested
    refit can never end worse than the nominal fit: the LM accepts only steps that lower
    the cost) and from each of ``starts`` (other basins), plus the effect's own extra starts
    (:meth:`CandidateModels.extra_starts`, e.g. a layer's centre across the heights); the
    best by chi-squared is kept (the first of equals, in that order). (:func:`diagnose`
    does the same, with the refits from ``starts`` in the pool of the nominal polish.)
    """
    jobs = _refit_jobs(search, chosen, nominal, starts)
    fits = search.fit([((lab,), z, {}) for lab, _, z in jobs], progress=progress, desc="refits")
    _judge_best(search, results, chosen, jobs, fits, nominal, level=level, m=m)


@dataclasses.dataclass
class SelectionStep:
    """One step of the forward selection: ``added`` to the model ``effects[:-1]``.

    ``fit`` is the model with ``effects``; ``lr``, ``lr_p``, ``wald_p``, ``cost_reduction``
    compare it with the previous step's model (see :func:`judge`); ``tried`` lists the
    ``{label: reasons}`` of the additions that were not claimable at this step.
    """

    effects: tuple[str, ...]
    added: str | None
    fit: ModelFit
    lr: float = 0.0
    lr_p: float = 1.0
    wald_p: float = 1.0
    cost_reduction: float = 0.0
    estimates: dict = dataclasses.field(default_factory=dict)
    tried: dict = dataclasses.field(default_factory=dict)
    explained: float = 0.0

    def to_dict(self, n_residuals: int) -> dict:
        return {"effects": list(self.effects), "added": self.added, "chi2": self.fit.chi2,
                "chi2_per_sample": self.fit.chi2 / n_residuals, "aic": self.fit.aic, "bic": self.fit.bic,
                "pem_cost": self.fit.pem_cost, "lr": self.lr, "lr_p": self.lr_p, "wald_p": self.wald_p,
                "cost_reduction": self.cost_reduction, "explained": self.explained,
                "residuals_pass": self.fit.residuals.passes,
                "estimates": {k: {"value": v[0], "se_crlb": v[1], "se_hac": v[2]} for k, v in self.estimates.items()},
                "not_added": self.tried}


def forward_selection(search: "CandidateModels", results: dict, nominal: ModelFit, *, level: float, m: int,
                      max_effects: int = 3, progress: bool = False) -> list[SelectionStep]:
    """Forward selection over the refitted candidates: start from the claimable one with the
    lowest AIC, then refit every other refitted candidate on top of the current model (from
    its optimum, so never worse, and from the candidate's extra starts,
    :meth:`CandidateModels.extra_starts`) and add the best claimable one (judged
    against the current model by :func:`judge`), until none is, ``max_effects`` are in, or
    the current model's residuals pass the tests.

    Returns the steps, the first being the nominal model (``added`` None); empty additions
    leave just that step.
    """
    steps = [SelectionStep(effects=(), added=None, fit=nominal)]
    claimable = sorted([k for k, r in results.items() if r.refit is not None and r.claimable],
                       key=lambda k: results[k].refit.aic)
    steps[0].tried = {k: r.reasons for k, r in results.items() if r.refit is not None and not r.claimable}
    if not claimable or max_effects < 1:
        return steps
    k0 = claimable[0]
    r0 = results[k0]
    steps.append(SelectionStep(effects=(k0,), added=k0, fit=r0.refit, lr=r0.lr, lr_p=r0.lr_p, wald_p=r0.wald_p,
                               cost_reduction=r0.cost_reduction, estimates=r0.estimates, explained=r0.explained))
    # every refitted candidate, not only those significant alone: an effect can matter only
    # once another is in (its signature hidden under the larger one's misfit)
    pool = [k for k, r in results.items() if r.refit is not None and k != k0]
    # stop once the model's residuals pass: nothing more is missing that these data can see
    while len(steps) - 1 < max_effects and pool and not steps[-1].fit.residuals.passes:
        cur = steps[-1]
        z_cur = search.z(cur.fit.theta)
        # from the current optimum with the effect off (so never worse), and from the
        # effect's own extra starts (a layer's centre across the heights), as its refit had
        jobs = [(k, z) for k in pool for z in [z_cur, *search.extra_starts(k, z_cur)]]
        out = search.fit([(cur.effects + (k,), z, {}) for k, z in jobs], progress=progress,
                         desc=f"selection step {len(steps)}")
        best: dict = {}
        for (k, _), f in zip(jobs, out):
            if k not in best or f.chi2 < best[k].chi2:
                best[k] = f
        fits = [best[k] for k in pool]
        trial = {}
        for k, f in zip(pool, fits):
            base = results[k]
            tr = CandidateResult(label=k, description=base.description, parameters=base.parameters, score=base.score,
                                 score_dof=base.score_dof, score_p=base.score_p,
                                 distinguishability=base.distinguishability, mimicked_by=base.mimicked_by)
            trial[k] = judge(search, tr, f, cur.fit, cur.effects + (k,), level=level, m=m)
        ok = sorted([k for k in trial if trial[k].claimable], key=lambda k: trial[k].refit.aic)
        cur.tried.update({k: t.reasons for k, t in trial.items() if not t.claimable})
        if not ok:
            break
        k = ok[0]
        t = trial[k]
        steps.append(SelectionStep(effects=cur.effects + (k,), added=k, fit=t.refit, lr=t.lr, lr_p=t.lr_p,
                                   wald_p=t.wald_p, cost_reduction=t.cost_reduction, estimates=t.estimates,
                                   explained=t.explained))
        pool.remove(k)
    return steps
