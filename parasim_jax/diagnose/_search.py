"""The missing-physics search: fit, test, rank candidate effects, add them and refit.

One augmented model holds the base parameters (the paper's 19) and every candidate
effect's parameters; a model "without" an effect freezes that effect's parameters at their
"no effect" values (a degenerate box, ``lower == upper``). So the nominal model, each
augmented model, profile likelihoods and the cost ladder are all the same compiled
least-squares program, run through one work pool of vmapped lanes
(:func:`~parasim_jax.estimate._gradient.fit_pooled`: a lane whose fit stopped takes the next
model) -- and datasets of the same shape share it too (the parameter bounds are traced, not
baked in), so a second diagnosis in the same process compiles nothing.

Statistics use whitened residuals ``rho = e / sigma_c``, with the per-channel noise
``sigma_c`` estimated robustly from the nominal fit's residual differences (so that a
model error does not inflate it); ``chi2 = |rho|^2`` is then -2 log-likelihood up to a
constant, and AIC = chi2 + 2 p, BIC = chi2 + p ln N.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from typing import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._simulate import output_channels
from ..data._flightdata import PAPER_CHANNELS
from ..estimate._parameters import ParameterSpace
from ..estimate._study import initial_guesses
from ..estimate._uncertainty import BOUND_TOLERANCE, active_mask
from ..model._effects import AbstractEffect
from ._hint import ForceHint, force_hint
from ._identifiability import Identifiability
from ._claims import (  # noqa: F401 (their old home: diagnose._search)
    MIN_EXPLAINED, MIN_STEP_EXPLAINED, NESTED_RTOL, CandidateResult, SelectionStep, _judge_best, _refit_jobs,
    forward_selection, judge, refit_candidates,
)
from ._models import (  # noqa: F401 (their old home: diagnose._search)
    _MOTION, FIT_FTOL, FIT_PATIENCE, CandidateModels, ModelFit, _hybrid_acceleration,
)
from ._verdict import verdict


@dataclasses.dataclass
class Diagnosis:
    """Everything the search found for one dataset (see :func:`diagnose`).

    Attributes:
        dataset: the data's name; ``channels``: the fitted channels.
        names: all parameter names of the augmented model (base then effects).
        sigma: the per-channel noise estimates used for the statistics.
        nominal: the nominal model's :class:`ModelFit` (as polished alongside the refits).
        identifiability: of the base parameters at the nominal fit.
        candidates: ``{label: CandidateResult}`` in ranking order.
        ranking: labels, most likely missing first.
        found: the labels the evidence points to (the best and any it cannot be told from).
        indistinguishable: labels that explain the data as well as the best (AIC within
            ``aic_margin``) and so cannot be told apart from it by these data.
        verdict: plain words.
        hint: the library-independent :class:`ForceHint` (None without velocity channels).
        ladder: ``[ModelFit]`` from the nominal model to the one with every ``add`` effect.
        timings: seconds per stage.
        best_identifiability: identifiability of the best model (nominal + the best effect)
            at its refit, the nominal's when nothing was found.
        periodic: the strongest period in each channel's residuals of the best model (the
            best refit, else the nominal fit): :func:`~parasim_jax.diagnose._periodic.spectral_peak`,
            with ``significant`` (p <= level / number of channels, and an amplitude above twice
            the noise sigma).
        air_profile, force_profile: the library-free corrections :func:`diagnose` ran with
            ``profiles=("air", ...)`` / ``("force", ...)`` (an
            :class:`~parasim_jax.diagnose._nonparametric.AirProfile` in height, a
            :class:`~parasim_jax.diagnose._nonparametric.ForceProfile` in time), else None.
    """

    dataset: str
    channels: tuple[str, ...]
    names: tuple[str, ...]
    sigma: dict
    nominal: ModelFit
    identifiability: Identifiability
    candidates: dict
    ranking: list
    found: list
    indistinguishable: list
    verdict: str
    hint: ForceHint | None
    ladder: list
    timings: dict
    level: float
    aic_margin: float
    search: "CandidateModels" = dataclasses.field(repr=False, default=None)
    periodic: dict = dataclasses.field(default_factory=dict)
    best_identifiability: Identifiability | None = None
    selection: list = dataclasses.field(default_factory=list)
    localisation: object = None
    air_profile: object = None
    force_profile: object = None
    tuned_periods: dict = dataclasses.field(default_factory=dict)
    partial: list = dataclasses.field(default_factory=list)
    explained: float = 0.0

    @property
    def best(self) -> str | None:
        return self.found[0] if self.found else None

    @property
    def best_model(self) -> str:
        return " + ".join(["nominal", *self.found])

    @property
    def best_fit(self) -> ModelFit:
        """The fit of the best model: the last forward-selection step when its effects are
        claimed (:attr:`found`), else the nominal fit."""
        return self.selection[-1].fit if self.found else self.nominal

    def effective_cd(self) -> dict:
        """C_d,eff = theta_1 + theta_2 C_d*(0) of the best model (the nominal one plus the best
        effect, at its refit; the nominal fit when nothing was found), with its coloured-
        residual (Newey-West) standard error by the delta method over theta_1, theta_2."""
        from ..estimate._uncertainty import effective_cd

        ident = self.best_identifiability or self.identifiability
        names = list(ident.names)
        vals = {n: float(ident.theta[names.index(n)]) for n in ("cd_offset", "cd_scale") if n in names}
        cov = None
        if ident.cov_hac is not None:
            cov = {(a, b): float(ident.cov_hac[names.index(a), names.index(b)]) for a in vals for b in vals}
        system = self.search.cost.system if self.search is not None else None
        if system is None:
            return {"value": None, "se": None}
        v, se = effective_cd(system, vals, cov)
        return {"value": v, "se": se, "model": self.best_model,
                "definition": "theta_1 + theta_2 C_d*(0) of the best model; SE Newey-West (delta method)"}

    def at_bound(self, tol: float = BOUND_TOLERANCE) -> list[str]:
        """Parameters of the best model (base and its effect's) that sit on a bound of their
        box (the library's one rule, :func:`~parasim_jax.estimate.active_mask`)."""
        if self.search is None:
            return []
        s = self.search
        fit = self.best_fit
        idx = s.free_indices(fit.effects)
        on = active_mask(np.asarray(fit.theta, dtype=float), s.lower, s.lower + s.span, tol)
        return [s.names[i] for i in idx if on[i] != 0]

    def to_dict(self) -> dict:
        names = list(self.names)
        return {
            "dataset": self.dataset,
            "channels": list(self.channels),
            "level": self.level,
            "aic_margin": self.aic_margin,
            "noise_sigma": self.sigma,
            "verdict": self.verdict,
            "effective_cd": self.effective_cd(),
            "at_bound": self.at_bound(),
            "residual_periods": self.periodic,
            "localisation": None if self.localisation is None else self.localisation.to_dict(),
            "air_profile": None if self.air_profile is None else self.air_profile.to_dict(),
            "force_profile": None if self.force_profile is None else self.force_profile.to_dict(),
            "found": self.found,
            "claims": ("found lists the effects claimed, in the order the forward selection added them; partial the "
                       "effects it added that together explain less than MIN_EXPLAINED of the misfit above the noise"),
            "partial": self.partial,
            "explained": self.explained,
            "min_explained": MIN_EXPLAINED,
            "best_model": self.best_model,
            "tuned_periods_s": self.tuned_periods,
            "selection": [st.to_dict(self.search.n_residuals if self.search else 1) for st in self.selection],
            "indistinguishable": self.indistinguishable,
            "ranking": self.ranking,
            "nominal": {**self.nominal.to_dict(names), "residuals": self.nominal.residuals.to_dict()},
            "identifiability": self.identifiability.to_dict(),
            "candidates": [self.candidates[k].to_dict(names) for k in self.ranking],
            "hint": None if self.hint is None else self.hint.to_dict(),
            "ladder": [{**m.to_dict(names), "residuals": m.residuals.to_dict()} for m in self.ladder],
            "timings_s": self.timings,
        }


# -- the search -------------------------------------------------------------------------------


def _first_line(obj) -> str:
    doc = (type(obj).__doc__ or type(obj).__name__).strip()
    return doc.split("\n\n")[0].replace("\n", " ")


@contextlib.contextmanager
def _timed(timings: dict, key: str):
    """Record the seconds the ``with`` block took as ``timings[key]`` (not when it raises)."""
    t0 = time.perf_counter()
    yield
    timings[key] = time.perf_counter() - t0


def diagnose(
    data,
    candidates: Mapping[str, AbstractEffect] | None = None,
    *,
    theta: np.ndarray | Mapping[str, float] | None = None,
    space: ParameterSpace | None = None,
    channels: Sequence[str] = PAPER_CHANNELS,
    system=None,
    atmosphere=None,
    top: int = 3,
    refit_all_significant: bool = True,
    also_from_estimate: bool = False,
    min_distinguishability: float = 0.1,
    add: Sequence[str] = (),
    level: float = 0.01,
    aic_margin: float = 10.0,
    n_starts: int = 4,
    iterations: int = 40,
    ftol: float | None = None,
    patience: int | None = None,
    seed: int = 0,
    hint: bool = True,
    progress: bool = True,
    search: CandidateModels | None = None,
    max_effects: int = 3,
    finished: dict | None = None,
    warm_up: bool = True,
    profiles: Sequence[str] = (),
) -> Diagnosis:
    """Diagnose what the model is missing for ``data``: residual analysis, identifiability,
    a score test of every candidate effect, refits of the top ones, a ranking in plain words,
    the library-independent force hint and (with ``add``) the cost ladder.

    The stages, in order (each a private function of this module, timed under its key of
    :attr:`Diagnosis.timings`): ``setup`` (the :class:`CandidateModels`), ``nominal_fit``
    (:func:`_nominal_stage`; then the periodic candidates' periods, :func:`tune_periods`),
    ``score_tests_and_identifiability`` (:func:`_score_stage`), ``refits``
    (:func:`_refit_stage`), ``selection`` (:func:`_selection_stage`), ``hint``, ``ladder``
    (:func:`_ladder_stage`), ``periodicity_and_localisation`` (:func:`_finish`), ``profiles``
    (:func:`_profile_stage`; only with ``profiles``), ``total``; then the verdict.

    Args:
        data: :class:`~parasim_jax.data.FlightData` (measured channels and wind inputs).
        candidates: ``{label: effect}`` to test (default the whole effect library); add your
            own :class:`~parasim_jax.AbstractEffect` here.
        theta: the current estimate of the base parameters (physical vector of the base
            space, or ``{name: value}``); default: fit the nominal model by
            Levenberg-Marquardt from ``n_starts`` starts (the nominal model and random
            theta_1..7, drawn from ``seed``).
        space: the base parameters (default the paper's 19 for this data).
        channels, system: as :func:`~parasim_jax.make_pem_cost`; atmosphere: default the dataset's
            own (:func:`~parasim_jax.data_atmosphere`).
        top: the candidates refitted whatever their score (the first ``top`` by the score's
            bounded predicted reduction).
        refit_all_significant: also refit every other candidate whose score is significant
            and whose ``distinguishability`` is at least ``min_distinguishability`` and whose
            ``relative_se`` is below 1 (the score is a local test; the refit decides).
            ``False``: only the ``top``.
        also_from_estimate: refit every model also from the full current estimate
            (initial states included) and keep the better fit (doubles the refits).
        add: effects to switch on one after another for the cost ladder (``--add``).
        level: family-wise significance level (Bonferroni over candidates, channels).
        aic_margin: candidates whose refit AIC is within this of the best's cannot be told
            apart from it.
        n_starts, iterations: the nominal fit's starts and the most LM steps of every fit.
        ftol, patience: every fit also stops when its cost improved by less than ``ftol``
            (relative) over ``patience`` steps (default :data:`FIT_FTOL` over
            :data:`FIT_PATIENCE`).
        hint: compute the equation-error force hint (needs X..Zdot and the wind inputs).
        progress: progress bars.
        search: reuse a :class:`CandidateModels` (same data) instead of building one.
        max_effects: the most effects the forward selection adds (0: rank only, claim nothing).
        finished: a dict that receives the stages done as they finish, so that an interrupted
            diagnosis keeps them: ``nominal_theta`` (``{base name: value}``, the nominal fit's
            estimate, which ``theta=`` / ``--estimate`` takes to skip that fit next time).
        warm_up: compile the later stages' programs in a background thread while the
            nominal fit runs (:meth:`CandidateModels.warm_up`; same results, a shorter
            first call).
        profiles: library-free discovery after the search: ``"air"`` runs
            :func:`~parasim_jax.air_profile` (a smooth air-velocity correction in height),
            ``"force"`` :func:`~parasim_jax.force_profile` (a smooth force in time), each with
            this diagnosis's base space, channels, system, atmosphere and ``iterations``, and
            its nominal estimate's base parameters as ``theta=`` (the start of the profile's
            own nominal fit, which then needs only a few steps; their defaults otherwise), into
            :attr:`Diagnosis.air_profile` / :attr:`Diagnosis.force_profile`, with their
            sentences in the verdict and their ``to_dict`` in :meth:`Diagnosis.to_dict`;
            timed under ``timings["profiles"]``. Default none (each is a fit of its own:
            tens of seconds to minutes).

    Returns:
        :class:`Diagnosis`.

    Raises:
        ValueError: a ``profiles`` name other than ``"air"`` and ``"force"``, ``"air"`` on
            data without a ``Z`` channel or ``iterations < 2`` with ``profiles`` (all before
            any fit); a ``theta`` of the wrong shape, a failing nominal simulation, ``top < 1``
            or ``max_effects < 0``.
        KeyError: an ``add`` label that is not a candidate.
    """
    profiles = _check_profiles(profiles, data, iterations)
    timings = {}
    with _timed(timings, "setup"):
        if search is None:
            search = CandidateModels(data, candidates, space=space, channels=channels, system=system,
                                     atmosphere=atmosphere, batch=4, iterations=iterations, ftol=ftol,
                                     patience=patience)
        add = list(add)
        _check_options(search, add, top, max_effects)
        warming = search.warm_up() if warm_up else None

    with _timed(timings, "nominal_fit"):
        theta0, yhat0 = _nominal_stage(search, theta, n_starts=n_starts, seed=seed, progress=progress)
    if finished is not None:
        finished["nominal_theta"] = {n: float(v) for n, v in zip(search.base.names, theta0[:search.n_base])}
        finished["nominal_fit_s"] = timings["nominal_fit"]
    periods = tune_periods(search, yhat0, level)

    with _timed(timings, "score_tests_and_identifiability"):
        results, ident, by_score = _score_stage(search, theta0)
    with _timed(timings, "refits"):
        nominal, z_start = _refit_stage(search, results, by_score, theta0, top=top,
                                        refit_all_significant=refit_all_significant,
                                        min_distinguishability=min_distinguishability,
                                        also_from_estimate=also_from_estimate, level=level, progress=progress)
    with _timed(timings, "selection"):
        claims = _selection_stage(search, results, by_score, nominal, level=level, max_effects=max_effects,
                                  aic_margin=aic_margin, progress=progress)
    with _timed(timings, "hint"):
        force = _hint(search, nominal) if hint else None
    with _timed(timings, "ladder"):
        ladder = _ladder_stage(search, nominal, add, z_start, progress=progress)

    diag = Diagnosis(
        dataset=data.name if hasattr(data, "name") else "data", channels=search.channels, names=search.names,
        sigma=dict(zip(search.channels, map(float, search.sigma))), nominal=nominal, identifiability=ident,
        verdict="", hint=force, ladder=ladder, timings=timings, level=level, aic_margin=aic_margin, search=search,
        tuned_periods=periods, **claims,
    )
    with _timed(timings, "periodicity_and_localisation"):
        _finish(diag, level)
    if profiles:
        with _timed(timings, "profiles"):
            _profile_stage(diag, data, profiles, iterations=iterations, progress=progress)
    timings["total"] = sum(v for k, v in timings.items() if k != "total")
    diag.verdict = verdict(diag)
    if warming is not None:
        warming.join()  # long done by now; no compiling thread is left running at exit
    return diag


#: The library-free profiles :func:`diagnose` can run (``profiles=``), with their function.
PROFILES = ("air", "force")


def _check_profiles(profiles, data, iterations: int) -> tuple[str, ...]:
    """``profiles`` as a tuple without repeats (a single name may be given as a string);
    ValueError, before any work, for a name not in :data:`PROFILES`, ``"air"`` on data
    without a ``Z`` channel, or ``iterations < 2`` (the profiles' fits need 2)."""
    names = (profiles,) if isinstance(profiles, str) else tuple(profiles)
    unknown = [p for p in names if p not in PROFILES]
    if unknown:
        raise ValueError(f"profiles: unknown {unknown}; the allowed values are {list(PROFILES)}")
    names = tuple(dict.fromkeys(names))
    if "air" in names and "Z" not in getattr(data, "channels", {}):
        raise ValueError("profiles: 'air' needs a Z channel for the heights; the data has none")
    if names and not (isinstance(iterations, (int, np.integer)) and iterations >= 2):
        raise ValueError(f"profiles: the profiles' fits need iterations >= 2 (an integer), got {iterations!r}")
    return names


def _check_options(search: CandidateModels, add: list, top: int, max_effects: int) -> None:
    """Refuse ``add`` labels that are not candidates, ``top < 1`` and ``max_effects < 0``."""
    unknown = [a for a in add if a not in search.groups]
    if unknown:
        raise KeyError(f"--add: unknown effect(s) {unknown}; candidates are {list(search.groups)}")
    if top < 1:
        raise ValueError(f"top must be >= 1, got {top}")
    if max_effects < 0:
        raise ValueError(f"max_effects must be >= 0, got {max_effects}")


def _nominal_stage(search: CandidateModels, theta, *, n_starts: int, seed: int,
                   progress: bool) -> tuple[np.ndarray, np.ndarray]:
    """Stage 1, the nominal fit: Levenberg-Marquardt from ``n_starts`` starts (the nominal
    model and random theta_1..7 drawn from ``seed``) keeping the lowest PEM cost, or the given
    base estimate ``theta`` (vector or ``{name: value}``) with the effects off. Sets the noise
    ``search.sigma`` from that estimate's residuals.

    Returns ``(theta0, yhat0)``: the full (augmented) parameter vector and its prediction
    ``(n, k)``. Raises ValueError on a ``theta`` of the wrong shape or a failing simulation."""
    nb = search.n_base
    if theta is None:
        z0 = np.tile(search.z_off, (max(n_starts, 1), 1))
        if n_starts > 1:
            zb = initial_guesses(search.base, n_starts - 1, jax.random.PRNGKey(seed))
            z0[1:, :nb] = zb
        fits = search.fit([((), z, {}) for z in z0], progress=progress, desc="nominal fit")
        start = min(fits, key=lambda f: f.pem_cost)
        theta0 = start.theta
    else:
        th = search.base.vector(theta) if isinstance(theta, Mapping) else np.asarray(theta, dtype=float)
        if th.shape != (nb,):
            raise ValueError(f"theta must hold the {nb} base parameters {search.base.names}, got shape {th.shape}")
        theta0 = np.concatenate([th, search.theta(search.z_off)[nb:]])
    yhat0, status0, _ = search.predict(theta0[None])
    if int(status0[0]) != 0:
        raise ValueError("the nominal model's simulation fails at the starting estimate; check the data and theta")
    search.set_noise(yhat0[0])
    return theta0, yhat0[0]


def _score_stage(search: CandidateModels, theta0: np.ndarray) -> tuple[dict, Identifiability, list]:
    """Stage 2, at the nominal estimate ``theta0``: every candidate's score test and the base
    parameters' identifiability.

    Returns ``(results, ident, by_score)``: ``{label: CandidateResult}`` (not yet refitted),
    the :class:`Identifiability` and the labels by the score's predicted reduction, largest
    first."""
    scores = search.score_tests(theta0)
    ident = search.identifiability(theta0)
    results = {lab: CandidateResult(label=lab, description=_first_line(search.candidates[lab]),
                                    parameters=tuple(search.names[i] for i in search.groups[lab]),
                                    score=s[0], score_dof=s[1], score_p=s[2], distinguishability=s[3],
                                    mimicked_by=s[4], predicted_reduction=s[5], relative_se=s[6])
               for lab, s in scores.items()}
    by_score = sorted(results, key=lambda k: -results[k].predicted_reduction)
    return results, ident, by_score


def _refit_choice(search: CandidateModels, results: dict, by_score: list, *, top: int, refit_all_significant: bool,
                  min_distinguishability: float, level: float) -> list:
    """The candidates to refit: the ``top`` by score and (``refit_all_significant``) every
    other whose score is significant (Bonferroni over the candidates), that the base
    parameters cannot mimic and whose relative SE is below 1, and every one that declares
    refit starts."""
    if not refit_all_significant:
        return by_score[:top]
    m = len(results)
    chosen = by_score[:top] + [k for k in by_score[top:] if results[k].score_p < level / m
                               and results[k].distinguishability >= min_distinguishability
                               and results[k].relative_se < 1.0]
    # an effect that is not testable at "effect off" (it declares refit starts: a layer
    # whose centre is unidentifiable while its strength is 0) is always refitted
    chosen += [k for k in by_score if k not in chosen and hasattr(search.candidates[k], "refit_starts")]
    return chosen


def _refit_stage(search: CandidateModels, results: dict, by_score: list, theta0: np.ndarray, *, top: int,
                 refit_all_significant: bool, min_distinguishability: float, also_from_estimate: bool, level: float,
                 progress: bool) -> tuple[ModelFit, np.ndarray]:
    """Stage 3: polish the nominal model, then refit the chosen candidates
    (:func:`_refit_choice`) from its optimum, all in one work pool; the refits are judged into
    ``results`` (updated in place: each refitted :class:`CandidateResult` gets its ``refit``).

    The score test is local (a glide, for one, barely shows at "effect off" when the fitted
    heading is arbitrary), so by default every candidate whose score is significant and that
    the base parameters cannot mimic is refitted, and at least the ``top`` by score.

    Returns ``(nominal, z_start)``: the polished nominal :class:`ModelFit` (the best of the
    polish and ``theta0``) and the normalised start the refits used (the ladder's too)."""
    nb = search.n_base
    m = len(results)
    chosen = _refit_choice(search, results, by_score, top=top, refit_all_significant=refit_all_significant,
                           min_distinguishability=min_distinguishability, level=level)
    # The polish starts from the current estimate's model factors (theta_1..7, pulled 2 %
    # inside the box: a factor the nominal fit pushed onto a bound cannot leave it in the
    # sine coordinates of the box) with the initial states re-initialised from the data's
    # first sample: the current estimate's initial states have been bent to mimic the
    # missing effect, and from there some effects (a glide) are not found.
    z_est = search.z(theta0)
    z_est[:nb] = np.clip(z_est[:nb], 0.02, 0.98)
    z_start = search.refit_start(theta0)
    starts = [z_start] + ([z_est] if also_from_estimate else [])
    first = search.summarise([()], theta0[None])[0]
    # One pool: the polish and the candidates' refits from z_start (which do not depend on it)
    # start at once; when the polish ends, the refits from its optimum join the same pool.
    n_pol = len(starts)
    polish: dict = {}
    plan: dict = {}

    def then(i, theta):
        if i >= n_pol:
            return []
        polish[i] = theta
        if len(polish) < n_pol:
            return []
        polished = search.summarise([()] * n_pol, np.stack([polish[k] for k in range(n_pol)]))
        plan["nominal"] = min(polished + [first], key=lambda f: f.chi2)
        plan["jobs"] = _refit_jobs(search, chosen, plan["nominal"], [z_start])
        return [((lab,), z, {}) for lab, k, z in plan["jobs"] if k != 1]

    out = search.fit([((), z, {}) for z in starts] + [((lab,), z_start, {}) for lab in chosen], then=then,
                     progress=progress, desc="nominal polish and refits")
    nominal = plan["nominal"]
    early = dict(zip(chosen, out[n_pol:n_pol + len(chosen)]))
    later = iter(out[n_pol + len(chosen):])
    fits = [early[lab] if k == 1 else next(later) for lab, k, _ in plan["jobs"]]
    _judge_best(search, results, chosen, plan["jobs"], fits, nominal, level=level, m=m)
    return nominal, z_start


def _selection_stage(search: CandidateModels, results: dict, by_score: list, nominal: ModelFit, *, level: float,
                     max_effects: int, aic_margin: float, progress: bool) -> dict:
    """Stage 4, forward selection (:func:`forward_selection`): the best claimable effect,
    then the best addition to it, ...; then the claims: the effects added are ``found`` only
    if together they explain at least :data:`MIN_EXPLAINED` of the nominal misfit above the
    noise (else they are ``partial``), and the refitted claimable candidates whose AIC is
    within ``aic_margin`` of the first found are ``indistinguishable`` from it.

    Returns the :class:`Diagnosis` fields ``candidates`` (``results`` in ranking order: the
    refitted by AIC, then the others by score), ``ranking``, ``found``, ``indistinguishable``,
    ``selection``, ``partial`` and ``explained`` (0 when nothing was added) as a dict."""
    m = len(results)
    selection = forward_selection(search, results, nominal, level=level, m=m, max_effects=max_effects,
                                  progress=progress)
    refitted = sorted([k for k in results if results[k].refit is not None], key=lambda k: results[k].refit.aic)
    ranking = refitted + [k for k in by_score if k not in refitted]
    found = [s.added for s in selection if s.added is not None]
    excess = nominal.chi2 - (search.n_residuals - nominal.n_params)
    explained = (float(min((nominal.chi2 - selection[-1].fit.chi2) / excess, 1.0)) if excess > 0 else 1.0)
    partial = []
    if found and explained < MIN_EXPLAINED:  # a partial explanation, not the missing physics
        partial, found = found, []
    alike = []
    if found:
        a0 = results[found[0]].refit.aic
        alike = [k for k in refitted if k != found[0] and k not in found and results[k].claimable
                 and results[k].refit.aic - a0 < aic_margin]
    return dict(candidates={k: results[k] for k in ranking}, ranking=ranking, found=found, indistinguishable=alike,
                selection=selection, partial=partial, explained=explained if (found or partial) else 0.0)


def _ladder_stage(search: CandidateModels, nominal: ModelFit, add: list, z_start: np.ndarray, *,
                  progress: bool) -> list:
    """Stage 6, the cost ladder: the nominal fit, then the models with the first 1, 2, ...
    effects of ``add`` switched on, each fitted from ``z_start``. Returns ``[ModelFit]``
    (empty without ``add``)."""
    if not add:
        return []
    steps = [tuple(add[: i + 1]) for i in range(len(add))]
    return [nominal] + search.fit([(s, z_start, {}) for s in steps], progress=progress, desc="ladder")


def _profile_stage(diag: Diagnosis, data, profiles: tuple[str, ...], *, iterations: int, progress: bool) -> None:
    """After the search, the library-free profiles named in ``profiles`` (see
    :func:`diagnose`): :func:`~parasim_jax.air_profile` into ``diag.air_profile`` and
    :func:`~parasim_jax.force_profile` into ``diag.force_profile``, on the same base space,
    channels, system and atmosphere as the search (``diag.search``), ``iterations`` LM steps
    per fit and their own defaults otherwise. Each profile's nominal fit starts at the
    diagnosis's nominal estimate (``theta=`` the base parameters of ``diag.nominal``, in the
    order of ``search.base.names``) instead of the space's nominal values; it still runs to its
    own stopping test (the profiles weight the data by its own noise estimate, not by the
    search's weights), so a profile's nominal estimate is its own objective's optimum and
    the search's estimate only shortens that fit. Returns nothing."""
    from ._nonparametric import air_profile, force_profile

    search = diag.search
    common = dict(system=search.cost.system, atmosphere=search.cost.atmosphere, space=search.base,
                  channels=search.channels, iterations=int(iterations), progress=progress,
                  theta=np.asarray(diag.nominal.theta, dtype=float)[:search.n_base])
    if "air" in profiles:
        diag.air_profile = air_profile(data, **common)
    if "force" in profiles:
        diag.force_profile = force_profile(data, **common)


def _finish(diag: Diagnosis, level: float) -> None:
    """The last stage, on the best model's fit (:attr:`Diagnosis.best_fit`): its residuals'
    periodicity, its identifiability (only when effects were found: else it is the nominal's)
    and where its residuals depart from the noise. Sets ``diag.periodic``,
    ``diag.best_identifiability`` and ``diag.localisation``; returns nothing."""
    search = diag.search
    best_fit = diag.best_fit
    diag.periodic = _periodic_residuals(search, best_fit, level)
    if diag.found:
        diag.best_identifiability = search.identifiability(best_fit.theta, effects=tuple(diag.found))
    diag.localisation = localise_fit(search, best_fit, level)


def tune_periods(search: "CandidateModels", yhat: np.ndarray, level: float) -> dict:
    """Set the ``period`` of every periodic candidate (an effect with a ``period`` field, e.g.
    a canopy breathing or coning) from the residual spectrum of the fit ``yhat``: the
    period of the strongest significant peak (p <= level / channels) among the channels the
    effect names in ``period_channels`` (default all fitted channels). A candidate keeps its
    own period when no such peak exists. Returns ``{label: period_s}`` of those set."""
    from ._periodic import spectral_peak

    periodic = {lab: e for lab, e in search.candidates.items() if hasattr(e, "period")}
    if not periodic:
        return {}
    e = search.measured() - yhat
    t = np.asarray(search.data.t, dtype=float)
    peaks = {}
    for j, ch in enumerate(search.channels):
        ok = np.isfinite(e[:, j])
        pk = spectral_peak(t[ok], e[ok, j])
        if pk is not None and pk["p_value"] <= level / len(search.channels):
            peaks[ch] = pk
    out = {}
    for lab, eff in periodic.items():
        chans = getattr(type(eff), "period_channels", search.channels)
        cands = [peaks[ch] for ch in chans if ch in peaks]
        if not cands:
            continue
        period = float(max(cands, key=lambda pk: pk["power"])["period_s"])
        value = jnp.asarray(period, dtype=jnp.asarray(eff.period).dtype)
        search.cost = eqx.tree_at(lambda c: c.effects[lab].period, search.cost, value)
        search.candidates[lab] = eqx.tree_at(lambda x: x.period, eff, value)
        out[lab] = period
    return out


def localise_fit(search: "CandidateModels", fit: ModelFit, level: float):
    """Where ``fit``'s residuals depart from the noise: :func:`~parasim_jax.diagnose._localise.localise`
    against height, time, airspeed and heading along the fitted trajectory."""
    from ._localise import localise

    _, _, states = search.predict(np.asarray(fit.theta)[None])
    reg = search.regressors(fit.theta, states[0])
    coords = {k: reg[k] for k in ("height", "time", "airspeed", "heading") if k in reg}
    return localise(fit.residuals.residuals, search.sigma, search.channels, coords, mask=search.mask, level=level)


def _periodic_residuals(search: "CandidateModels", fit: "ModelFit", level: float) -> dict:
    from ._periodic import spectral_peak

    out = {}
    y = search.measured()
    t = np.asarray(search.data.t, dtype=float)
    for j, c in enumerate(search.channels):
        e = y[:, j] - np.asarray(fit.prediction)[:, j]
        ok = np.isfinite(e)
        pk = spectral_peak(t[ok], e[ok])
        if pk is not None:
            # Bonferroni over the channels, as the residual tests do
            pk["significant"] = bool(pk["p_value"] <= level / len(search.channels)
                                     and pk["amplitude"] > 2 * float(search.sigma[j]))
            pk["noise_sigma"] = float(search.sigma[j])
        out[c] = pk
    return out


#: The fewest times at which every motion channel was sampled for the force hint to run.
HINT_MIN_COMMON_SAMPLES = 20


def _hint(search: CandidateModels, fit: ModelFit) -> ForceHint | None:
    """The equation-error force hint at the times where all six motion channels were
    sampled (every time on single-rate data); None without them or with fewer than
    :data:`HINT_MIN_COMMON_SAMPLES` such times."""
    data = search.data
    need = [c for c in _MOTION if c not in data.channels]
    if need:
        return None
    rows = np.all(np.stack([~np.isnan(np.asarray(data.channels[c], dtype=float)) for c in _MOTION], axis=1), axis=1)
    if int(np.sum(rows)) < HINT_MIN_COMMON_SAMPLES:
        return None
    _, _, states = search.predict(fit.theta[None])
    states = np.asarray(states[0])
    out = output_channels(jnp.asarray(states))
    # velocity features from the model's trajectory, not the measurements: the measurement
    # noise is in the residual force too, and a regressor carrying it would explain it
    vm_full = np.stack([np.asarray(out[c]) for c in ("Xdot", "Ydot", "Zdot")], axis=1)
    pos_full = np.stack([np.asarray(data.channels[c]) for c in ("X", "Y", "Z")], axis=1)
    vel = np.stack([np.asarray(data.channels[c]) for c in ("Xdot", "Ydot", "Zdot")], axis=1)[rows]
    # the model's acceleration is evaluated on the whole grid (one compiled program for every
    # dataset of this shape) and read at `rows`; elsewhere it sees the model's own motion
    pos_full = np.where(rows[:, None], pos_full, states[:, 9:12])
    t_full = np.asarray(data.t, dtype=float)
    t = t_full[rows]
    wx = np.asarray(data.inputs.get("wind_x", np.zeros_like(t_full)), dtype=float)[rows]
    wy = np.asarray(data.inputs.get("wind_y", np.zeros_like(t_full)), dtype=float)[rows]

    def accel(v_s):
        v_full = vm_full.copy()
        v_full[rows] = v_s
        a = np.asarray(_hybrid_acceleration(search.cost, jnp.asarray(fit.theta), jnp.asarray(states),
                                            jnp.asarray(pos_full), jnp.asarray(v_full)))
        return a[rows]

    span = max(t[-1] - t[0], 1e-9)
    pos, vm = pos_full[rows], vm_full[rows]
    features = {
        "const": np.ones_like(t), "height": -pos[:, 2] / 1000.0, "wind_x": wx, "wind_y": wy,
        "air_x": vm[:, 0] - wx, "air_y": vm[:, 1] - wy, "air_z": vm[:, 2],
        "sin_t": np.sin(2 * np.pi * (t - t[0]) / span), "cos_t": np.cos(2 * np.pi * (t - t[0]) / span),
    }
    return force_hint(t, vel, accel, features)
