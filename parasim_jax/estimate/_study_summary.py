"""The statistics and re-simulations of a multistart study (:class:`StudyResult`) that its report shows.

The "median model" of the paper is the single parameter vector made of the per-parameter
medians of the inlier estimates (:meth:`StudyResult.median_theta`); Figs 10-24 show it
(:func:`model_theta`, simulated by :func:`median_model`). :func:`study_summary` is every number
of the run folder's ``summary.json`` that does not depend on where files go; the figures and
the folder are drawn and written by ``parasim_jax.report`` (``report/_study_plots.py``,
``report/_study_report.py``).

Frames: NED (X north, Y east, Z down), so altitude above the datum is ``-Z``.
"""

from __future__ import annotations

import math
from typing import Mapping

import equinox as eqx
import jax
import numpy as np

from .._simulate import Trajectory
from ..data._flightdata import MIN_SAMPLES
from ..data._synthetic import noise_floor as _noise_floor
from ..model._dynamics import flight_conditions
from ._study import StudyResult
from ._xcorr import CrossCorrelation, cross_correlation


def _stats(x) -> dict:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": None, "median": None, "std": None}
    return {"mean": float(np.mean(x)), "median": float(np.median(x)),
            "std": float(np.std(x, ddof=1)) if x.size > 1 else 0.0}


def _num(x):
    """A JSON number, or None for NaN/inf."""
    x = float(x)
    return x if math.isfinite(x) else None


def model_theta(result: StudyResult) -> np.ndarray:
    """The parameters Figs 10-24 show: the inlier median; the best start if that is not finite."""
    theta = result.median_theta() if np.any(result.inliers) else np.full(len(result.space), np.nan)
    if not np.all(np.isfinite(theta)):
        costs = np.where(np.isfinite(result.final_cost), result.final_cost, np.inf)
        theta = result.theta[int(np.argmin(costs))]
    return np.asarray(theta)


def median_model(result: StudyResult) -> Trajectory:
    """The median-parameter model simulated on the data's time grid (``result.cost.predict``)."""
    return result.cost.predict(np.asarray(model_theta(result)))


def alpha_t_series(result: StudyResult, traj: Trajectory, theta=None) -> np.ndarray:
    """Total angle of attack ``alpha_T`` [rad] at every sample of ``traj`` (Eqns 8-11)."""
    theta = model_theta(result) if theta is None else np.asarray(theta)
    cost = result.cost
    _, _, effects = cost.space.assemble(theta, cost.fixed, cost.effects)
    return np.asarray(_alpha_t(traj.ts, traj.states, cost.system, cost.wind, cost.atmosphere, effects))


@eqx.filter_jit
def _alpha_t(ts, states, system, wind, atmosphere, effects):
    return jax.vmap(lambda t, y: flight_conditions(t, y, system, wind, atmosphere, effects).alpha_T)(ts, states)


def _ratio_stats(r: np.ndarray) -> dict | None:
    """Median, quartiles and range of finite cost ratios (``None`` if there are none)."""
    if not r.size:
        return None
    return {"median": float(np.median(r)), "q25": float(np.percentile(r, 25)),
            "q75": float(np.percentile(r, 75)), "min": float(r.min()), "max": float(r.max())}


def _realised_ratio_stats(r: np.ndarray) -> dict | None:
    """:func:`_ratio_stats` of the finite ratios to the realised floor, with the fraction within 10 %."""
    r = r[np.isfinite(r)]
    stats = _ratio_stats(r)
    if stats is not None:
        stats["fraction_within_10_percent"] = float(np.mean(r < 1.10))
    return stats


def effective_cd(result: StudyResult, theta, alpha_t: float) -> np.ndarray:
    """``C_d = cd_offset + cd_scale C_d*(alpha_T)`` (Eqn 16) for each row of ``theta`` ``(..., p)``.

    ``result`` is anything with the estimation's ``space`` and ``cost`` (a
    :class:`StudyResult` or a ``CompareResult``)."""
    theta = np.asarray(theta, dtype=float)
    cd_star = float(result.cost.system.cd_table(float(alpha_t)))
    sp = result.space
    off = theta[..., sp.index("cd_offset")] if "cd_offset" in sp.names else _fixed(result, "cd_offset", 0.0)
    scale = theta[..., sp.index("cd_scale")] if "cd_scale" in sp.names else _fixed(result, "cd_scale", 1.0)
    return off + scale * cd_star


def _fixed(result: StudyResult, name: str, default: float) -> float:
    fixed = result.cost.fixed
    if fixed is not None and name in fixed.names:
        return float(fixed[name].nominal)
    return default


def cost_history(result: StudyResult) -> tuple[np.ndarray, np.ndarray]:
    """Cost of every start's iterate against the iteration number.

    With blocking the history holds ``H(theta_k)`` at every iteration. Without it SPSA never
    evaluates its iterates, so the cost is evaluated here at up to 11 evenly spaced
    iterations (one batched simulation of all starts; it compiles once).

    Returns:
        ``(iterations (m,), costs (n_starts, m))``.
    """
    cost = np.asarray(result.spsa.history.cost, dtype=float)
    k = np.arange(cost.shape[1])
    if not np.any(np.isnan(cost[:, 1:])):
        return k, cost
    idx = np.unique(np.linspace(0, cost.shape[1] - 1, min(cost.shape[1], 11)).round().astype(int))
    z = np.asarray(result.spsa.history.z)[:, idx]  # (n_starts, m, p), normalised
    flat = z.reshape(-1, z.shape[-1])
    vals = np.asarray(jax.jit(jax.vmap(result.cost.normalised))(flat)).reshape(z.shape[:2])
    return k[idx], vals


def check_study(result, data=None):
    """Raise ValueError unless ``result`` is a StudyResult (and was run on ``data``, when given)."""
    if not isinstance(result, StudyResult):
        raise ValueError(f"expected a StudyResult (from run_study), got {type(result).__name__}")
    if data is not None and len(data) != int(np.asarray(result.cost.ts).shape[0]):
        raise ValueError(f"the data has {len(data)} samples, the study's cost {np.asarray(result.cost.ts).shape[0]}: "
                         "pass the dataset the study was run on")


def wind_error_xcorr(result: StudyResult, data, traj: Trajectory | None = None, max_lag: int | None = None,
                     confidence: float = 0.99) -> CrossCorrelation:
    """Fig. 24's numbers: cross-correlation of ``data.inputs['wind_x']`` with the X-position error.

    On multi-rate data, at the times X was sampled (lags in X's own samples, ``dt`` its
    median sample step)."""
    check_study(result, data)
    if "wind_x" not in data.inputs or "X" not in data.channels:
        raise ValueError("the X-wind / X-position cross-correlation needs input 'wind_x' and channel 'X' in the data")
    traj = median_model(result) if traj is None else traj
    err = np.asarray(data.channels["X"]) - np.asarray(traj["X"])
    ok = np.isfinite(err)
    if int(ok.sum()) < MIN_SAMPLES:
        raise ValueError(f"the X-wind / X-position cross-correlation needs at least {MIN_SAMPLES} X samples "
                         f"(the flight-data reader's minimum), got {int(ok.sum())}")
    dt = float(np.median(np.diff(np.asarray(data.t)[ok])))
    return cross_correlation(np.asarray(data.inputs["wind_x"])[ok], err[ok], dt=dt, max_lag=max_lag,
                             confidence=confidence)


def study_summary(result: StudyResult, data, traj: Trajectory | None = None, truth: Mapping | None = None) -> dict:
    """The numbers of ``summary.json`` that do not depend on where files go (see
    :func:`parasim_jax.report.write_study_run`)."""
    traj = median_model(result) if traj is None else traj
    sp = result.space
    inl = result.inliers
    theta_med = model_theta(result)
    alpha = alpha_t_series(result, traj, theta_med)
    alpha_typ = float(np.median(np.abs(alpha)))
    cd0, cd1 = effective_cd(result, result.theta0, alpha_typ), effective_cd(result, result.theta, alpha_typ)
    cd_model = float(effective_cd(result, theta_med, alpha_typ))
    eff = {
        "definition": "C_d,eff = cd_offset + cd_scale * C_d*(alpha_T,typ) (Eqn 16)",
        "alpha_T_source": "median of |alpha_T| along the median-parameter model's trajectory",
        "alpha_T_typical_rad": alpha_typ, "alpha_T_typical_deg": math.degrees(alpha_typ),
        "cd_star_at_alpha_T": float(result.cost.system.cd_table(alpha_typ)),
        "estimate": _stats(cd1[inl]), "initial": _stats(cd0[inl]), "initial_all_starts": _stats(cd0),
        "median_model": cd_model,
        "statistics_over": "inlier starts (estimate) and the same starts' initial guesses (initial)",
    }
    nf = None
    if truth is not None:
        weights = dict(zip(result.cost.channels, map(float, np.asarray(result.cost.weights))))
        n = int(np.asarray(result.cost.ts).shape[0])
        counts = dict(zip(result.cost.channels, map(int, np.asarray(result.cost.mask).sum(axis=0))))
        if all(v == n for v in counts.values()):
            floor = _noise_floor(truth, weights, n)
        else:  # multi-rate data: each channel's own sample count, sum_i N_i P_ii sigma_i^2
            floor = float(sum(_noise_floor(truth, {c: w}, counts[c], channels=(c,)) for c, w in weights.items()))
        ratio = np.asarray(result.final_cost)[inl] / floor
        ratio = ratio[np.isfinite(ratio)]
        p, n_res = len(sp), sum(counts.values())
        nf = {
            "value": floor, "n_samples": n, "n_samples_per_channel": counts, "weights": weights,
            "weight_rule": getattr(result.cost, "weight_rule", "paper"),
            "definition": "E[H] at the true parameters = sum_i N_i P_ii sigma_i^2 (pure measurement noise; "
                          "N_i = channel i's samples)",
            "expected_after_fit": floor * (1.0 - p / n_res),
            "final_cost_ratio": _ratio_stats(ratio),
            "ratio_over": "inlier starts",
        }
    tr = None
    if truth is not None:
        tv = {**{k: float(v) for k, v in truth.get("params", {}).items()},
              **{k: float(v) for k, v in truth.get("y0", {}).items()}}
        known = {n: tv[n] for n in sp.names if n in tv}
        theta_true = sp.vector(known)
        cd_true = float(effective_cd(result, theta_true, alpha_typ))
        cd_est = eff["estimate"]["median"]
        params = {}
        for i, n in enumerate(sp.names):
            if n not in known:
                continue
            est = float(theta_med[i])
            params[n] = {"truth": known[n], "median_estimate": est, "error": est - known[n],
                         "error_percent": (est - known[n]) / abs(known[n]) * 100 if known[n] != 0 else None,
                         "truth_in_bounds": bool(sp.lower[i] <= known[n] <= sp.upper[i])}
        cost_true = _num(result.cost(np.asarray(theta_true)))
        if nf is not None and cost_true is not None and cost_true > 0:
            # the realised floor: the true model's cost given this record's noise (the expected
            # floor's finite-sample draw); no fit of these data can do much better than it
            nf["realised"] = {
                "value": cost_true, "over_expected": cost_true / nf["value"],
                "definition": "H(theta_true) on these data (the cost of the true model given this noise realisation)",
                "final_cost_ratio": _realised_ratio_stats(np.asarray(result.final_cost)[inl] / cost_true),
            }
        tr = {
            "params": dict(truth.get("params", {})), "y0": dict(truth.get("y0", {})),
            "cost_at_truth": cost_true,
            "effective_cd": {"truth": cd_true, "estimate_median": cd_est, "median_model": cd_model,
                             "error_percent": (cd_est - cd_true) / cd_true * 100 if cd_est is not None else None,
                             "at_alpha_T_rad": alpha_typ},
            "parameters": params,
        }
    starts = start_rows(result, cd0, cd1)
    return {"starts": starts, "effective_cd": eff, "noise_floor": nf, "truth": tr,
            "median_theta": sp.as_dict(theta_med)}


def start_rows(result: StudyResult, cd0=None, cd1=None) -> list[dict]:
    """The per-start numbers of ``summary.json`` and ``starts.csv``. ``cd0``, ``cd1``: the
    effective C_d of every start's initial guess and estimate (:func:`effective_cd`); without
    them those two are None (what the run folder keeps when :func:`study_summary` fails)."""
    sp = result.space
    nev, nbl = np.asarray(result.spsa.n_evaluations).ravel(), np.asarray(result.spsa.n_blocked).ravel()
    return [{
        "index": i, "initial_theta": sp.as_dict(result.theta0[i]), "final_theta": sp.as_dict(result.theta[i]),
        "initial_cost": _num(result.initial_cost[i]), "final_cost": _num(result.final_cost[i]),
        "outlier": bool(result.outlier[i]), "n_evaluations": int(nev[i]), "n_blocked": int(nbl[i]),
        "effective_cd_initial": None if cd0 is None else _num(cd0[i]),
        "effective_cd_final": None if cd1 is None else _num(cd1[i]),
        "spsa_final_cost": _num(result.spsa_final_cost[i]),
    } for i in range(result.theta.shape[0])]


def polish_summary(result: StudyResult, noise_floor: dict | None) -> dict | None:
    """``summary["polish"]``: the Levenberg-Marquardt refinement of every start (None if not run);
    ``noise_floor`` is :func:`study_summary`'s ``"noise_floor"``."""
    fit = result.polish
    if fit is None:
        return None
    out = {
        "method": "Levenberg-Marquardt (parasim_jax.LeastSquaresFit, optimistix) from each start's SPSA estimate, "
                  "forward-mode Jacobians through the solver",
        "max_iterations": int(result.config.polish_iterations),
        "iterations": [int(v) for v in np.asarray(fit.n_iterations)],
        "stop": list(fit.messages()),
        "wall_s": float(result.polish_s),
        "n_cost_evaluations": int(np.sum(np.asarray(fit.n_cost))), "n_jacobians": int(np.sum(np.asarray(fit.n_jac))),
        "spsa_final_cost_ratio": None,
    }
    nf = noise_floor
    if nf is not None:  # SPSA's own inlier costs over the floors, to set beside the polished ones
        inl = result.inliers
        r = np.asarray(result.spsa_final_cost)[inl]
        out["spsa_final_cost_ratio"] = {"expected": _ratio_stats(r[np.isfinite(r)] / nf["value"])}
        if "realised" in nf:
            out["spsa_final_cost_ratio"]["realised"] = _realised_ratio_stats(r / nf["realised"]["value"])
    return out
