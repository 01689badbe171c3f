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

import dataclasses
import math
import time
from typing import Iterable, Mapping, Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._simulate import output_channels
from ..data._flightdata import PAPER_CHANNELS
from ..estimate._cost import PEMCost, make_pem_cost
from ..estimate._gradient import LeastSquaresFit, fit_pooled
from ..estimate._parameters import MODEL_PARAMETER_NAMES, Parameter, ParameterSpace, paper_parameters
from ..estimate._study import first_samples, initial_guesses
from ..model._dynamics import body_to_ned, flight_conditions, vector_field
from ..model._effects import AbstractEffect
from ..model._library import effect_library
from ._hint import ForceHint, force_hint
from ._identifiability import Identifiability, identifiability
from ._residuals import ResidualAnalysis, analyse_residuals
from ._stats import chi2_sf, noise_sigma

_MOTION = ("X", "Y", "Z", "Xdot", "Ydot", "Zdot")


# -- compiled pieces (module level, shared by every search of the same shapes) ----------------


class _Reduced(eqx.Module):
    """Weighted residuals of one model as a function of its free parameters only.

    ``w`` holds the model's free parameters [normalised]; they are scattered into the full
    normalised vector at ``idx`` (padding entries, ``active = 0``, keep their fixed value),
    so the forward-mode Jacobian has one column per free parameter instead of one per
    parameter of the augmented model. Under ``filter_vmap`` every start has its own
    ``z_fixed``/``idx``/``active``; the cost and the box are shared.
    """

    cost: PEMCost
    lower: jax.Array
    span: jax.Array
    z_fixed: jax.Array
    idx: jax.Array
    active: jax.Array

    def __call__(self, w):
        z = self.z_fixed.at[self.idx].set(jnp.where(self.active > 0, w, self.z_fixed[self.idx]))
        return self.cost.weighted_residuals(self.lower + z * self.span, diffrax.ForwardMode())[0]


@eqx.filter_jit
def _predict_batch(cost: PEMCost, thetas):
    def one(th):
        tr = cost.predict(th)
        return jnp.stack([tr[c] for c in cost.channels], axis=1), tr.status, tr.states

    return jax.vmap(one)(thetas)


@eqx.filter_jit
def _jacobian(cost: PEMCost, theta):
    return cost.residual_jacobian(theta)


@eqx.filter_jit
def _conditions(cost: PEMCost, theta, states):
    _, _, effects = cost.space.assemble(theta, cost.fixed, cost.effects)
    fc = jax.vmap(lambda t, x: flight_conditions(t, x, cost.system, cost.wind, cost.atmosphere, effects))(cost.ts, states)
    return fc.airspeed, fc.alpha_T, fc.qbar


@eqx.filter_jit
def _hybrid_acceleration(cost: PEMCost, theta, states, positions, velocities):
    """The model's NED acceleration at measured position and velocity, model attitude/rates."""
    params, _, effects = cost.space.assemble(theta, cost.fixed, cost.effects)

    def one(t, x, pos, v_ned):
        dcm = body_to_ned(x[6], x[7], x[8])
        uvw = dcm.T @ v_ned
        xh = x.at[0:3].set(uvw).at[9:12].set(pos)
        dx = vector_field(t, xh, cost.system, params, cost.wind, cost.atmosphere, effects)
        return dcm @ (dx[0:3] + jnp.cross(xh[3:6], uvw))

    return jax.vmap(one)(cost.ts, states, positions, velocities)


def _canonical(space: ParameterSpace) -> ParameterSpace:
    # names only: the bounds live in traced arrays, so datasets with different boxes share programs
    return ParameterSpace(tuple(Parameter(p.name, p.unit, 0.0, 0.0, 1.0) for p in space.parameters))


# -- results ----------------------------------------------------------------------------------


@dataclasses.dataclass
class ModelFit:
    """One fitted model of the search.

    Attributes:
        effects: labels of the effects switched on (``()``: the nominal model).
        free: names of the estimated parameters.
        theta: all parameters [physical units] (frozen ones at their fixed values).
        pem_cost: the PEM cost (Eqn 21, the study's weights).
        chi2: ``|rho|^2`` with the search's noise sigmas; ``n_params``: free parameters;
            ``aic``, ``bic``: from ``chi2``.
        residuals: :class:`ResidualAnalysis` of the fit.
        status: 0 if the prediction succeeded.
    """

    effects: tuple[str, ...]
    free: tuple[str, ...]
    theta: np.ndarray
    pem_cost: float
    chi2: float
    n_params: int
    aic: float
    bic: float
    residuals: ResidualAnalysis
    status: int
    prediction: np.ndarray = dataclasses.field(repr=False, default=None)

    def to_dict(self, names) -> dict:
        return {
            "effects": list(self.effects), "n_params": self.n_params, "pem_cost": self.pem_cost, "chi2": self.chi2,
            "aic": self.aic, "bic": self.bic, "status": self.status, "residuals_pass": self.residuals.passes,
            "residual_failures": self.residuals.failures(),
            "theta": dict(zip(names, map(float, self.theta))),
        }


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

    def at_bound(self, tol: float = 1e-3) -> list[str]:
        """Parameters of the best model (base and its effect's) that sit on a bound of their box."""
        if self.search is None:
            return []
        s = self.search
        fit = self.best_fit
        idx = s.free_indices(fit.effects)
        z = (np.asarray(fit.theta, dtype=float) - s.lower) / s.span
        return [s.names[i] for i in idx if z[i] < tol or z[i] > 1 - tol]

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


class CandidateModels:
    """The base model plus every candidate effect, as one parameter space and one cost.

    Args:
        data: :class:`~parasim_jax.data.FlightData`.
        candidates: ``{label: AbstractEffect}`` at "no effect" values (default: the whole
            :func:`~parasim_jax.effect_library`); user-written effects go here too.
        space: the base parameters (default :func:`paper_parameters` of the first sample).
        channels: fitted channels (default the paper's positions and velocities).
        system: the parachute (default ``G12()``).
        atmosphere: the day's atmosphere (default the dataset's own: :func:`~parasim_jax.data_atmosphere`).
        batch: models fitted at once: the lanes of the fits' work pool (one compiled program of
            that width serves any number of models; a lane whose fit stopped takes the next).
        iterations: Levenberg-Marquardt steps per fit.

    Raises:
        ValueError: no candidates, a candidate that is not an effect or has no parameters,
            a label clash.
    """

    def __init__(self, data, candidates: Mapping[str, AbstractEffect] | None = None, *,
                 space: ParameterSpace | None = None, channels: Sequence[str] = PAPER_CHANNELS, system=None, atmosphere=None,
                 batch: int = 4, iterations: int = 40):
        self.data = data
        self.candidates = dict(effect_library() if candidates is None else candidates)
        if not self.candidates:
            raise ValueError("give at least one candidate effect")
        if space is None:
            missing = [c for c in _MOTION if c not in data.channels]
            if missing:
                raise ValueError(f"the default parameter box needs the first sample of {missing}; give `space`")
            space = paper_parameters(first_samples(data))
        self.base = space
        self.space = space.with_effects(self.candidates)
        self.channels = tuple(channels)
        if atmosphere is None:
            from ..model._spec import data_atmosphere

            atmosphere = data_atmosphere(data)
        cost = make_pem_cost(data, self.space, effects=self.candidates, channels=self.channels, system=system,
                             atmosphere=atmosphere)
        self.cost = dataclasses.replace(cost, space=_canonical(self.space))
        self.pem_weights = np.asarray(cost.weights)  # Eqn 22, for the reported PEM cost
        self.mask = np.asarray(cost.mask) > 0  # (n, k): True where the sample exists (multi-rate data)
        self.groups = {lab: tuple(i for i, n in enumerate(self.space.names) if n.startswith(lab + "."))
                       for lab in self.candidates}
        self.n_base = len(space)
        self.lower = np.asarray(self.space.lower, dtype=float)
        self.span = np.asarray(self.space.span, dtype=float)
        z = np.asarray(self.space.to_normalised(self.space.nominal), dtype=float)
        self.z_off = np.clip(z, 0.0, 1.0)
        self.batch = int(batch)
        self.iterations = int(iterations)
        self.patience = 5
        #: LM iterations between the work pool's collections of stopped fits
        self.chunk_size = 5
        #: one entry per :meth:`fit` call: its description, models, each model's LM iterations,
        #: the lane-iterations the pool ran (lanes x iterations: the work) and seconds
        self.fit_log: list = []
        self.sigma: np.ndarray | None = None
        self.width = self.n_base + max(len(g) for g in self.groups.values())

    # -- conversions ------------------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        return self.space.names

    def theta(self, z) -> np.ndarray:
        return self.lower + np.asarray(z) * self.span

    def z(self, theta) -> np.ndarray:
        return np.clip((np.asarray(theta, dtype=float) - self.lower) / self.span, 0.0, 1.0)

    def free_indices(self, effects: Iterable[str] = (), fixed: Iterable[str] = ()) -> np.ndarray:
        effects = list(effects)
        unknown = [e for e in effects if e not in self.groups]
        if unknown:
            raise KeyError(f"unknown effect(s) {unknown}; candidates are {list(self.groups)}")
        idx = set(range(self.n_base))
        for e in effects:
            idx.update(self.groups[e])
        idx -= {self.space.index(n) for n in fixed}
        return np.array(sorted(idx))

    def box(self, effects: Iterable[str] = (), fixed: Mapping[str, float] | None = None):
        """Normalised ``(lower, upper)``: the base parameters and ``effects`` free in [0, 1],
        every other effect frozen at "no effect", and ``fixed`` (``{name: physical value}``)
        frozen at those values."""
        fixed = dict(fixed or {})
        free = np.zeros(len(self.space), dtype=bool)
        free[self.free_indices(effects, fixed)] = True
        zf = self.z_off.copy()
        for n, v in fixed.items():
            i = self.space.index(n)
            zf[i] = float(np.clip((float(v) - self.lower[i]) / self.span[i], 0.0, 1.0))
        return np.where(free, 0.0, zf), np.where(free, 1.0, zf)

    # -- evaluation -------------------------------------------------------------------------
    def predict(self, thetas) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(yhat (m, n, k), status (m,), states (m, n, 12))`` for physical ``thetas (m, p)``."""
        thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
        m = thetas.shape[0]
        pad = (-m) % self.batch
        th = np.concatenate([thetas, np.repeat(thetas[-1:], pad, axis=0)]) if pad else thetas
        out = [_predict_batch(self.cost, jnp.asarray(th[i:i + self.batch])) for i in range(0, th.shape[0], self.batch)]
        yhat, status, states = (np.concatenate([np.asarray(o[j]) for o in out])[:m] for j in range(3))
        return yhat, status, states

    def measured(self) -> np.ndarray:
        """The fitted channels' measurements ``(n, k)``; NaN where a sample is missing
        (:attr:`mask` is False)."""
        return np.where(self.mask, np.asarray(self.cost.y), np.nan)

    @property
    def n_residuals(self) -> int:
        """The number of measured samples over all fitted channels (``mask.sum()``; ``n k``
        on single-rate data): the N of the BIC."""
        return int(np.sum(self.mask))

    def chi2(self, yhat: np.ndarray) -> float:
        """``sum (e / sigma)^2`` over the samples that exist (``inf`` if the prediction is
        not finite at one of them)."""
        e = np.where(self.mask, (np.asarray(self.cost.y) - yhat) / self.sigma, 0.0)
        ok = np.all(np.isfinite(np.where(self.mask, yhat, 0.0)))
        return float(np.sum(e * e)) if ok and np.all(np.isfinite(e)) else float("inf")

    def whitened_jacobian(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """``(rho (n k,), J (n k, p))`` whitened residuals and their Jacobian [physical units].

        Rows are sample-major (sample i, channel c at ``i k + c``); a missing sample's row is
        exactly 0 in both (the cost's mask), so it adds nothing to ``J^T J`` or ``J^T rho``."""
        r, J = _jacobian(self.cost, jnp.asarray(theta, dtype=float))
        scale = np.tile(1.0 / (np.sqrt(np.asarray(self.cost.weights)) * self.sigma), len(self.data.t))
        return np.asarray(r) * scale, np.asarray(J) * scale[:, None]

    def regressors(self, theta, states) -> dict:
        """Inputs and candidate regressors along the fitted trajectory (for cross-correlation)."""
        airspeed, alpha_T, qbar = (np.asarray(a) for a in _conditions(self.cost, jnp.asarray(theta), jnp.asarray(states)))
        out = {}
        for k in ("wind_x", "wind_y"):
            if k in self.data.inputs:
                out[k] = np.asarray(self.data.inputs[k], dtype=float)
        z = np.asarray(states)[:, 11]
        if "Z" in self.data.channels:  # the measured height where it exists, the model's elsewhere
            zm = np.asarray(self.data.channels["Z"], dtype=float)
            z = np.where(np.isnan(zm), z, zm)
        out.update(height=-z, airspeed=airspeed, alpha_T=alpha_T, qbar=qbar, heading=np.asarray(states)[:, 8],
                   time=np.asarray(self.data.t, dtype=float))
        return out

    # -- fitting ----------------------------------------------------------------------------
    def fit(self, models: Sequence[tuple], *, iterations: int | None = None, progress: bool = False,
            desc: str = "fits", then=None) -> list[ModelFit]:
        """Fit several models at once, through one work pool of :attr:`batch` lanes.

        Args:
            models: ``[(effects, z0, fixed), ...]``: effect labels switched on, a normalised
                start ``(p,)`` and ``{name: physical value}`` to freeze (may be ``{}``).
            iterations: LM steps (default the search's).
            then: called as ``then(i, theta)`` as soon as model ``i`` is fitted (``theta``
                its estimate, physical); returns further models (same form, at most
                :attr:`width` free parameters) that join the same pool, numbered on.

        Returns:
            one :class:`ModelFit` per model, the added ones last (statistics need
            :attr:`sigma`, else nan).
        """
        iterations = self.iterations if iterations is None else int(iterations)
        width = max([self.width] + [len(self.free_indices(e, f)) for e, _, f in models])
        models = list(models)
        zf, idx, act = [], [], []

        def row(model):
            effects, z0, fixed = model
            lo, hi = self.box(effects, fixed)
            z_fixed = np.clip(np.asarray(z0, dtype=float), lo, hi)
            free = self.free_indices(effects, fixed)
            if len(free) > width:
                raise ValueError(f"a model added by `then` has {len(free)} free parameters, more than {width}")
            frozen = np.setdiff1d(np.arange(len(self.space)), free)
            pad = width - len(free)
            ix = np.concatenate([free, np.repeat(frozen[:1], pad)]).astype(np.int32)
            active = np.concatenate([np.ones(len(free)), np.zeros(pad)])
            zf.append(z_fixed)
            idx.append(ix)
            act.append(active)
            w0 = z_fixed[ix]
            return w0, np.where(active > 0, 0.0, w0), np.where(active > 0, 1.0, w0)

        def z_of(j, w):
            z = zf[j].copy()
            z[idx[j][act[j] > 0]] = np.asarray(w)[act[j] > 0]
            return z

        rows = [row(m) for m in models]
        lower, span = jnp.asarray(self.lower), jnp.asarray(self.span)

        def lane_fn(r):
            return _Reduced(self.cost, lower, span, np.stack([zf[j] for j in r]), np.stack([idx[j] for j in r]),
                            np.stack([act[j] for j in r]))

        def feed(j, w):
            added = list(then(j, self.theta(z_of(j, w)))) if then is not None else []
            models.extend(added)
            return [row(m) for m in added]

        est = LeastSquaresFit(max_iterations=iterations, patience=self.patience)
        axes = _Reduced(cost=None, lower=None, span=None, z_fixed=0, idx=0, active=0)
        w0, wlo, whi = (np.stack([r[j] for r in rows]) for j in range(3))
        t0 = time.perf_counter()
        res = fit_pooled(est, None, w0, wlo, whi, fn_axes=axes, lane_fn=lane_fn, feed=feed, lanes=self.batch,
                         chunk_size=self.chunk_size, progress=progress, desc=desc)
        self.fit_log.append({"desc": desc, "n_models": len(models), "iterations": [int(v) for v in res.n_iterations],
                             "lane_iterations": self.batch * sum(n for n, _ in res.chunk_times),
                             "seconds": time.perf_counter() - t0})
        thetas = self.theta(np.stack([z_of(j, w) for j, w in enumerate(np.asarray(res.z))]))
        return self.summarise([m[0] for m in models], thetas, [m[2] for m in models])

    def summarise(self, effects_list, thetas, fixed_list=None) -> list[ModelFit]:
        thetas = np.atleast_2d(thetas)
        fixed_list = fixed_list or [{}] * len(thetas)
        yhat, status, states = self.predict(thetas)
        y = self.measured()  # NaN where missing
        y0 = np.where(self.mask, y, 0.0)
        w = self.pem_weights
        n_res = self.n_residuals
        out = []
        for eff, th, fx, yh, st, xs in zip(effects_list, thetas, fixed_list, yhat, status, states):
            free = self.free_indices(eff, fx)
            ok = int(st) == 0 and np.all(np.isfinite(yh))
            pem = float(np.sum(np.where(self.mask, y0 - yh, 0.0) ** 2 * w)) if ok else float("inf")
            if not ok:
                c2 = float("inf")
            else:
                c2 = self.chi2(yh) if self.sigma is not None else float("nan")
            k = len(free)
            ra = (analyse_residuals(self.data.t, y, yh, self.channels, self.regressors(th, xs), mask=self.mask)
                  if ok else None)
            out.append(ModelFit(effects=tuple(eff), free=tuple(self.names[i] for i in free), theta=th, pem_cost=pem,
                                chi2=c2, n_params=k, aic=c2 + 2 * k, bic=c2 + k * math.log(n_res), residuals=ra,
                                status=int(st), prediction=yh))
        return out

    def set_noise(self, yhat=None, sigma=None) -> np.ndarray:
        """Set the per-channel noise sigma -- given, or estimated from a fit's residuals
        (:func:`noise_sigma`) -- and from then on fit by maximum likelihood: the fits'
        weights become ``1 / sigma^2`` (the reported PEM cost keeps Eqn 22's weights).

        Each channel's sigma is estimated from its own samples only (the residual sequence
        at the times the channel was sampled)."""
        if sigma is None:
            e = self.measured() - yhat
            sigma = [max(noise_sigma(e[self.mask[:, j], j]), 1e-12) for j in range(e.shape[1])]
        self.sigma = np.asarray(sigma, dtype=float)
        if self.sigma.shape != (len(self.channels),) or not np.all(self.sigma > 0):
            raise ValueError(f"sigma must be {len(self.channels)} positive numbers, got {sigma}")
        self.cost = eqx.tree_at(lambda c: c.weights, self.cost, jnp.asarray(1.0 / self.sigma**2))
        return self.sigma

    def identifiability(self, theta, effects: Iterable[str] = ()) -> Identifiability:
        """Identifiability of the free parameters (base + ``effects``) at ``theta``."""
        rho, J = self.whitened_jacobian(theta)
        idx = self.free_indices(effects)
        return identifiability(J[:, idx], rho, len(self.data.t), [self.names[i] for i in idx],
                               [self.space.units[i] for i in idx], np.asarray(theta)[idx], self.span[idx])

    def extra_starts(self, label: str, z: np.ndarray) -> list[np.ndarray]:
        """Further normalised starts of ``label``'s refit from ``z``.

        An effect whose parameters are not all identifiable at "no effect" (a layer's centre
        and thickness while its strength is 0) may define ``refit_starts(heights)``: given
        the data's heights above the datum [m] it returns ``[{field: value}, ...]``; each is
        ``z`` with those fields set (clipped to the box). None otherwise."""
        effect = self.candidates[label]
        if not hasattr(effect, "refit_starts"):
            return []
        h = -np.asarray(self.data.channels["Z"], dtype=float) if "Z" in self.data.channels else np.empty(0)
        h = h[np.isfinite(h)]
        out = []
        for values in effect.refit_starts(h) if h.size else []:
            zz = np.array(z, dtype=float)
            for field, v in values.items():
                i = self.space.index(f"{label}.{field}")
                zz[i] = float(np.clip((float(v) - self.lower[i]) / self.span[i], 0.0, 1.0))
            out.append(zz)
        return out

    def refit_start(self, theta) -> np.ndarray:
        """The normalised start of a refit from the estimate ``theta``: its model factors
        theta_1..7, pulled 2 % inside their box (a factor on a bound cannot leave it in the
        sine coordinates of the box), with the initial states and effects at ``z_off`` (the
        data's first sample, effects off)."""
        z = self.z_off.copy()
        factors = [self.space.index(n) for n in MODEL_PARAMETER_NAMES if n in self.base.names]
        z[factors] = np.clip(self.z(theta)[factors], 0.02, 0.98)
        return z

    def profile(self, theta, name: str, values: Sequence[float], effects: Iterable[str] = (), **kw) -> dict:
        """Profile likelihood: refit everything else with ``name`` held at each value.

        ``theta`` should be the fitted optimum of the same model (its chi2 is the reference).

        Returns:
            ``{"values", "chi2", "delta_chi2", "ci95"}``; ``ci95`` is the range where
            ``delta_chi2 < 3.84`` on the grid (``None`` at a grid end means "beyond").
        """
        if self.sigma is None:
            raise ValueError("set the noise first (set_noise, or run diagnose), so that chi2 is defined")
        effects = tuple(effects)
        z0 = self.z(theta)
        # two starts per point, keeping the better: theta itself, and theta's model factors
        # with the initial states re-initialised (a single start can stall off the profile)
        z1 = self.refit_start(theta)
        fits = self.fit([(effects, z, {name: float(v)}) for v in values for z in (z0, z1)], **kw)
        c2 = np.array([min(fits[2 * i].chi2, fits[2 * i + 1].chi2) for i in range(len(values))])
        # the reference is the best of the profile and of theta itself (normally the fit's optimum)
        best = min(float(np.min(c2)), self.summarise([effects], np.asarray(theta)[None])[0].chi2)
        d = c2 - best
        inside = np.flatnonzero(d < 3.84)
        ci = (None, None)
        if inside.size:
            lo_i, hi_i = inside[0], inside[-1]
            ci = (None if lo_i == 0 else float(values[lo_i]), None if hi_i == len(values) - 1 else float(values[hi_i]))
        return {"name": name, "values": [float(v) for v in values], "chi2": c2.tolist(), "delta_chi2": d.tolist(),
                "ci95": ci}

    # -- tests ------------------------------------------------------------------------------
    def score_tests(self, theta) -> dict:
        """Score (Lagrange-multiplier) test of every candidate at "effect off" (no refit).

        ``LM = rho^T X (X^T X)^+ X^T rho`` with ``X = M J_b``, ``J_b`` the Jacobian columns of
        the effect's parameters and ``M`` the projector off the base parameters' columns:
        the part of the residual the effect could explain that the base cannot, in units of
        the noise; chi-squared with rank(X) degrees of freedom when the effect is absent.
        """
        rho, J = self.whitened_jacobian(theta)
        base = J[:, : self.n_base]
        U, s, _ = np.linalg.svd(base, full_matrices=False)
        Q = U[:, s > 1e-10 * s[0]]
        out = {}
        for lab, idx in self.groups.items():
            Jb = J[:, list(idx)]
            X = Jb - Q @ (Q.T @ Jb)
            Ux, sx, _ = np.linalg.svd(X, full_matrices=False)
            keep = sx > 1e-8 * max(float(np.max(np.linalg.norm(Jb, axis=0))), 1e-300)
            proj = Ux[:, keep].T @ rho
            stat = float(proj @ proj)
            dof = int(np.sum(keep))
            # the linearised refit's step, shortened to stay inside the effect's box: the
            # cost reduction it predicts is the score statistic when the step fits, and much
            # less when the effect is so nearly mimicked by the base parameters that the
            # linear step is absurdly large
            beta = np.linalg.lstsq(X, rho, rcond=1e-10)[0] if dof else np.zeros(len(idx))
            off = self.theta(self.z_off)[list(idx)]
            lo, hi = self.lower[list(idx)], self.lower[list(idx)] + self.span[list(idx)]
            with np.errstate(divide="ignore", invalid="ignore"):
                room = np.where(beta > 0, (hi - off) / beta, np.where(beta < 0, (lo - off) / beta, np.inf))
            tstep = float(min(1.0, np.min(room))) if dof else 0.0
            g = float(beta @ (X.T @ rho))
            predicted = max(2 * tstep * g - tstep**2 * float(beta @ (X.T @ (X @ beta))), 0.0)
            norms = np.linalg.norm(Jb, axis=0)
            # over the parameters the data see at "effect off" (a layer's centre has no
            # sensitivity while its strength is 0: it says nothing about mimicry)
            seen = norms > 1e-12 * max(float(np.max(norms)), 1e-300)
            dist = (float(np.min(np.linalg.norm(X, axis=0)[seen] / norms[seen])) if np.any(seen) else 0.0)
            # which base parameters reproduce the effect's first sensitivity best
            col = Jb[:, int(np.argmax(norms))]
            coef = np.linalg.lstsq(base * self.span[: self.n_base], col, rcond=1e-10)[0]
            contrib = np.abs(coef) * np.linalg.norm(base * self.span[: self.n_base], axis=0)
            mimic = tuple(self.names[i] for i in np.argsort(-contrib)[:2]) if dist < 0.5 else ()
            # how well the data could estimate the effect at all: its Cramer-Rao SE (with the
            # base parameters free) as a fraction of its bound range
            cols = list(range(self.n_base)) + list(idx)
            Js = J[:, cols] * self.span[cols]
            cov = np.linalg.pinv(Js.T @ Js, rcond=1e-12)
            rel_se = float(np.max(np.sqrt(np.maximum(np.diag(cov)[self.n_base:], 0.0))))
            out[lab] = (stat, dof, chi2_sf(stat, dof) if dof else 1.0, dist, mimic, predicted, rel_se)
        return out


def _first_line(obj) -> str:
    doc = (type(obj).__doc__ or type(obj).__name__).strip()
    return doc.split("\n\n")[0].replace("\n", " ")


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
    seed: int = 0,
    hint: bool = True,
    progress: bool = True,
    search: CandidateModels | None = None,
    max_effects: int = 3,
    finished: dict | None = None,
) -> Diagnosis:
    """Diagnose what the model is missing for ``data``: residual analysis, identifiability,
    a score test of every candidate effect, refits of the top ones, a ranking in plain words,
    the library-independent force hint and (with ``add``) the cost ladder.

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
        n_starts, iterations: the nominal fit's starts and the LM steps of every fit.
        hint: compute the equation-error force hint (needs X..Zdot and the wind inputs).
        progress: progress bars.
        search: reuse a :class:`CandidateModels` (same data) instead of building one.
        max_effects: the most effects the forward selection adds (0: rank only, claim nothing).
        finished: a dict that receives the stages done as they finish, so that an interrupted
            diagnosis keeps them: ``nominal_theta`` (``{base name: value}``, the nominal fit's
            estimate, which ``theta=`` / ``--estimate`` takes to skip that fit next time).

    Returns:
        :class:`Diagnosis`.
    """
    timings = {}
    t0 = time.perf_counter()
    if search is None:
        search = CandidateModels(data, candidates, space=space, channels=channels, system=system,
                                 atmosphere=atmosphere, batch=4, iterations=iterations)
    add = list(add)
    unknown = [a for a in add if a not in search.groups]
    if unknown:
        raise KeyError(f"--add: unknown effect(s) {unknown}; candidates are {list(search.groups)}")
    if top < 1:
        raise ValueError(f"top must be >= 1, got {top}")
    if max_effects < 0:
        raise ValueError(f"max_effects must be >= 0, got {max_effects}")
    timings["setup"] = time.perf_counter() - t0

    # 1. the nominal fit
    t0 = time.perf_counter()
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
    timings["nominal_fit"] = time.perf_counter() - t0
    if finished is not None:
        finished["nominal_theta"] = {n: float(v) for n, v in zip(search.base.names, theta0[:nb])}
        finished["nominal_fit_s"] = timings["nominal_fit"]
    periods = tune_periods(search, yhat0[0], level)

    # 2. score tests and identifiability at the nominal estimate
    t0 = time.perf_counter()
    scores = search.score_tests(theta0)
    ident = search.identifiability(theta0)
    timings["score_tests_and_identifiability"] = time.perf_counter() - t0
    results = {lab: CandidateResult(label=lab, description=_first_line(search.candidates[lab]),
                                    parameters=tuple(search.names[i] for i in search.groups[lab]),
                                    score=s[0], score_dof=s[1], score_p=s[2], distinguishability=s[3],
                                    mimicked_by=s[4], predicted_reduction=s[5], relative_se=s[6])
               for lab, s in scores.items()}
    m = len(results)
    by_score = sorted(results, key=lambda k: -results[k].predicted_reduction)

    # 3. polish the nominal model, then refit the candidates from its optimum. The score
    #    test is local (a glide, for one, barely shows at "effect off" when the fitted
    #    heading is arbitrary), so by default every candidate whose score is significant and
    #    that the base parameters cannot mimic is refitted, and at least the `top` by score.
    t0 = time.perf_counter()
    if refit_all_significant:
        chosen = by_score[:top] + [k for k in by_score[top:] if results[k].score_p < level / m
                                   and results[k].distinguishability >= min_distinguishability
                                   and results[k].relative_se < 1.0]
        # an effect that is not testable at "effect off" (it declares refit starts: a layer
        # whose centre is unidentifiable while its strength is 0) is always refitted
        chosen += [k for k in by_score if k not in chosen and hasattr(search.candidates[k], "refit_starts")]
    else:
        chosen = by_score[:top]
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
    timings["refits"] = time.perf_counter() - t0

    # 4. forward selection: the best claimable effect, then the best addition to it, ...
    t0 = time.perf_counter()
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
    results = {k: results[k] for k in ranking}
    timings["selection"] = time.perf_counter() - t0

    # 5. the library-independent hint
    t0 = time.perf_counter()
    force = _hint(search, nominal) if hint else None
    timings["hint"] = time.perf_counter() - t0

    # 6. the ladder
    t0 = time.perf_counter()
    ladder = []
    if add:
        steps = [tuple(add[: i + 1]) for i in range(len(add))]
        ladder = [nominal] + search.fit([(s, z_start, {}) for s in steps], progress=progress, desc="ladder")
    timings["ladder"] = time.perf_counter() - t0

    diag = Diagnosis(
        dataset=data.name if hasattr(data, "name") else "data", channels=search.channels, names=search.names,
        sigma=dict(zip(search.channels, map(float, search.sigma))), nominal=nominal, identifiability=ident,
        candidates=results, ranking=ranking, found=found, indistinguishable=alike, verdict="", hint=force,
        ladder=ladder, timings=timings, level=level, aic_margin=aic_margin, search=search, selection=selection,
        tuned_periods=periods, partial=partial, explained=explained if (found or partial) else 0.0,
    )
    t0 = time.perf_counter()
    best_fit = diag.best_fit
    diag.periodic = _periodic_residuals(search, best_fit, level)
    if found:
        diag.best_identifiability = search.identifiability(best_fit.theta, effects=tuple(found))
    diag.localisation = localise_fit(search, best_fit, level)
    timings["periodicity_and_localisation"] = time.perf_counter() - t0
    timings["total"] = sum(v for k, v in timings.items() if k != "total")
    diag.verdict = verdict(diag)
    return diag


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
    z = search.z(fit.theta)
    r.on_bound = tuple(n for n in r.parameters if z[search.space.index(n)] < 1e-3 or z[search.space.index(n)] > 1 - 1e-3)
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
        if not nom.residuals.passes:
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
