"""SPSA against autodiff estimators on the same data and the same starts.

:func:`compare_methods` runs every method from the same normalised starts (the study's
``initial_guesses``: theta_1..theta_7 uniform in the paper's box, initial states at the first
sample) and records, per method and per start, the best cost so far against iterations,
against model evaluations in *measured* simulation-equivalents, and against wall time.

Simulation-equivalents: before the runs, one batched cost evaluation, one batched
reverse-mode gradient and one batched forward-mode Jacobian (all starts, plain ``vmap``) are
timed at the starts; a gradient then counts ``t_grad / t_eval`` evaluations and a Jacobian
``t_jac / t_eval``. SPSA's evaluations count one each.

Wall time: each method runs in compiled chunks; the first chunk's compile time is
estimated as its time minus the steady per-iteration time of the later chunks and reported
separately, so the curves show steady running time and ``compile_s`` says what came on top.
"""

from __future__ import annotations

import dataclasses
import time
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..data._flightdata import PAPER_CHANNELS
from ._gradient import BoundedLBFGS, LeastSquaresFit, ProjectedAdam, fit_multistart
from ._spsa import SPSA, _chunk_batch, _drive, _finalise_batch, _init_batch_compiling_chunk
from ._study import StudyConfig, study_setup

METHODS = ("spsa-paper", "spsa-calibrated", "adam", "lbfgs", "lm")
METHOD_LABELS = {
    "spsa-paper": "SPSA, paper gains (a = 1)",
    "spsa-calibrated": "SPSA, calibrated gains",
    "adam": "projected Adam (optax)",
    "lbfgs": "L-BFGS (optax, sine box transform)",
    "lm": "Levenberg-Marquardt (optimistix)",
}


@dataclasses.dataclass(frozen=True)
class CompareConfig:
    """What :func:`compare_methods` runs.

    Attributes:
        methods: any of :data:`METHODS`.
        n_starts, seed: the starts (same draw as the study for the same seed).
        spsa_iterations: SPSA iterations (paper: 100), both SPSA variants.
        adam, lbfgs, lm: the estimators (their ``max_iterations`` and tolerances).
        spsa_target_step: the calibrated variant's first-step size [normalised units].
        chunk_size: iterations per compiled chunk.
        channels: measured channels in the cost.
        success_rtol: a start succeeds if its final cost is within this fraction of the best
            cost any method found (1 %).
    """

    methods: tuple = METHODS
    n_starts: int = 40
    seed: int = 0
    spsa_iterations: int = 100
    spsa_target_step: float = 0.05
    adam: ProjectedAdam = ProjectedAdam(max_iterations=200)
    lbfgs: BoundedLBFGS = BoundedLBFGS(max_iterations=60)
    lm: LeastSquaresFit = LeastSquaresFit(max_iterations=40)
    chunk_size: int = 5
    channels: tuple = PAPER_CHANNELS
    success_rtol: float = 0.01

    def __post_init__(self):
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ValueError(f"unknown method(s) {bad}; choose from {METHODS}")
        if not self.methods:
            raise ValueError("choose at least one method")
        if self.n_starts < 1 or self.spsa_iterations < 1 or self.chunk_size < 1:
            raise ValueError("n_starts, spsa_iterations and chunk_size must be >= 1")

    def spsa(self, method: str) -> SPSA:
        """The study's SPSA (:meth:`StudyConfig.paper`, its gains and options), with Spall's gain
        calibration to ``spsa_target_step`` for ``"spsa-calibrated"``."""
        calibrated = dict(calibrate=True, target_step=self.spsa_target_step) if method == "spsa-calibrated" else {}
        return StudyConfig.paper(n_iterations=self.spsa_iterations, **calibrated).spsa()


@dataclasses.dataclass
class MethodRun:
    """One method's run from all starts.

    Attributes:
        cost: best cost so far, ``(n_starts, iterations + 1)`` (column 0: the start).
        evaluations: cumulative simulation-equivalents, same shape.
        time_s: steady wall time at each iteration, ``(iterations + 1,)`` [s] (one batch).
        compile_s, wall_s: estimated compile time and the whole run's wall time [s].
        z_final, final_cost: each start's result (normalised) and its cost.
        stop: per-start stop reason (plain words).
        counts: per-start ``n_cost, n_grad, n_jac`` (or SPSA's evaluations).
    """

    method: str
    label: str
    cost: np.ndarray
    evaluations: np.ndarray
    time_s: np.ndarray
    compile_s: float
    wall_s: float
    z_final: np.ndarray
    final_cost: np.ndarray
    stop: list
    counts: dict

    @property
    def failed(self) -> np.ndarray:
        return ~np.isfinite(self.final_cost)

    def median_curve(self) -> np.ndarray:
        """Median over starts of the best cost so far, per iteration (failed starts as inf)."""
        return np.median(self.cost, axis=0)

    def time_to_reach(self, target: float) -> float | None:
        """Steady wall time [s] at which the median start's cost first is <= ``target``."""
        hit = np.flatnonzero(self.median_curve() <= target)
        return float(self.time_s[hit[0]]) if hit.size else None

    def evaluations_to_reach(self, target: float) -> float | None:
        med = self.median_curve()
        hit = np.flatnonzero(med <= target)
        return float(np.median(self.evaluations[:, hit[0]])) if hit.size else None


@dataclasses.dataclass
class CompareResult:
    config: CompareConfig
    space: object
    cost: object
    z0: np.ndarray
    equivalents: dict
    runs: dict

    @property
    def best_cost(self) -> float:
        finals = np.concatenate([r.final_cost for r in self.runs.values()])
        finals = finals[np.isfinite(finals)]
        return float(finals.min()) if finals.size else float("inf")

    def success_rate(self, method: str) -> float:
        r = self.runs[method]
        return float(np.mean(r.final_cost <= self.best_cost * (1.0 + self.config.success_rtol)))

    @property
    def spsa_target(self) -> float | None:
        """The SPSA study's median final cost (paper gains), the time-to-target threshold."""
        if "spsa-paper" not in self.runs:
            return None
        return float(np.median(self.runs["spsa-paper"].final_cost))


def _steady_times(chunk_times, n_total: int) -> tuple[np.ndarray, float]:
    """Per-iteration steady time axis from ``(n, seconds)`` chunks; and the compile estimate.

    The first entry is the initialisation (one batch of evaluations, dominated by its
    compile); its steady cost is taken as one iteration's.
    """
    its = [(n, dt) for n, dt in chunk_times if n > 0]
    init = [dt for n, dt in chunk_times if n == 0]
    later = [dt / n for n, dt in its[1:]]
    per_it = float(np.median(later)) if later else (its[0][1] / its[0][0] if its else 0.0)
    compile_s = 0.0
    times = [per_it]  # the start: one batch, as one iteration
    if init:
        compile_s += max(init[0] - per_it, 0.0)
    for j, (n, dt) in enumerate(its):
        if j == 0:
            compile_s += max(dt - per_it * n, 0.0)
            step = per_it
        else:
            step = dt / n
        times.extend([step] * n)
    t = np.cumsum(times)[: n_total + 1]
    return t, compile_s


def _pad(a: np.ndarray, width: int) -> np.ndarray:
    """Repeat the last column so every method's history has ``width`` columns."""
    if a.shape[-1] >= width:
        return a
    return np.concatenate([a, np.repeat(a[..., -1:], width - a.shape[-1], axis=-1)], axis=-1)


@eqx.filter_jit
def _batch_eval(cost, z):
    return jax.vmap(cost.normalised)(z)


@eqx.filter_jit
def _batch_grad(cost, z):
    return jax.vmap(jax.value_and_grad(cost.normalised))(z)


@eqx.filter_jit
def _batch_jac(cost, z):
    return jax.vmap(jax.jacfwd(cost.normalised_residuals))(z)


def measure_equivalents(cost, z: np.ndarray, repeats: int = 3) -> dict:
    """Time one batched cost evaluation, gradient and Jacobian at ``z`` ``(n, p)``.

    Returns seconds (median of ``repeats`` after a compile call) and the ratios
    ``grad_equivalents = t_grad / t_eval``, ``jac_equivalents = t_jac / t_eval``.
    """
    z = jnp.asarray(z)
    out = {}
    for name, fn in (("eval", _batch_eval), ("grad", _batch_grad), ("jac", _batch_jac)):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(cost, z))
        compile_s = time.perf_counter() - t0
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(cost, z))
            ts.append(time.perf_counter() - t0)
        out[f"t_{name}_s"] = float(np.median(ts))
        out[f"compile_{name}_s"] = compile_s
    out["grad_equivalents"] = out["t_grad_s"] / out["t_eval_s"]
    out["jac_equivalents"] = out["t_jac_s"] / out["t_eval_s"]
    out["batch"] = int(z.shape[0])
    out["how"] = ("one batched call over all starts (plain vmap), median of "
                  f"{repeats} after compiling; cost at the starts")
    return out


def _run_spsa(method, config, cost, z0, keys, progress) -> MethodRun:
    spsa = config.spsa(method)
    objective = cost.normalised
    lower, upper = jnp.zeros(z0.shape[1]), jnp.ones(z0.shape[1])
    t_start = time.perf_counter()
    t0 = time.perf_counter()
    states, row0 = _init_batch_compiling_chunk(spsa, objective, jnp.asarray(z0), keys, lower, upper,
                                               config.chunk_size)
    jax.block_until_ready(states.z)
    chunk_times = [(0, time.perf_counter() - t0)]
    states, hist, completed = _drive(spsa, objective, states, row0, _chunk_batch, config.chunk_size, progress,
                                     METHOD_LABELS[method], axis=1, chunk_times=chunk_times)
    if completed < spsa.num_iterations:  # a comparison of methods has no use for a partial run
        raise KeyboardInterrupt
    res = _finalise_batch(spsa, objective, states, hist)
    jax.block_until_ready(res.z)
    wall = time.perf_counter() - t_start
    K = spsa.num_iterations
    cost_hist = np.minimum.accumulate(np.where(np.isfinite(np.asarray(res.history.cost)),
                                               np.asarray(res.history.cost), np.inf), axis=1)
    per_it = 2 * spsa.gradient_averages + (0 if spsa.blocking is None else 1)
    n_init = 1 + (0 if spsa.calibration is None else 2 * spsa.calibration.n)
    evals = n_init + per_it * np.arange(K + 1)[None, :] * np.ones((z0.shape[0], 1))
    t, compile_s = _steady_times(chunk_times, K)
    final = np.asarray(res.cost, dtype=float)
    return MethodRun(
        method=method, label=METHOD_LABELS[method], cost=cost_hist, evaluations=evals, time_s=t,
        compile_s=compile_s, wall_s=wall, z_final=np.asarray(res.z), final_cost=final,
        stop=[f"{K} iterations"] * z0.shape[0],
        counts={"n_evaluations": np.asarray(res.n_evaluations).tolist()},
    )


def _run_gradient(method, config, cost, z0, eq, progress) -> MethodRun:
    est = {"adam": config.adam, "lbfgs": config.lbfgs, "lm": config.lm}[method]
    fn = cost.normalised_residuals if est.objective == "residuals" else cost.normalised
    t_start = time.perf_counter()
    res = fit_multistart(est, fn, z0, chunk_size=config.chunk_size, progress=progress, desc=METHOD_LABELS[method])
    wall = time.perf_counter() - t_start
    h = res.history
    evals = (np.asarray(h.n_cost) + eq["grad_equivalents"] * np.asarray(h.n_grad)
             + eq["jac_equivalents"] * np.asarray(h.n_jac))
    n_its = int(np.asarray(h.cost).shape[1]) - 1
    t, compile_s = _steady_times(res.chunk_times, n_its)
    return MethodRun(
        method=method, label=METHOD_LABELS[method], cost=np.asarray(h.cost), evaluations=evals, time_s=t,
        compile_s=compile_s, wall_s=wall, z_final=np.asarray(res.z), final_cost=np.asarray(res.cost, dtype=float),
        stop=list(res.messages()),
        counts={"n_iterations": np.asarray(res.n_iterations).tolist(), "n_cost": np.asarray(res.n_cost).tolist(),
                "n_grad": np.asarray(res.n_grad).tolist(), "n_jac": np.asarray(res.n_jac).tolist()},
    )


def compare_methods(
    data,
    config: CompareConfig = CompareConfig(),
    *,
    space=None,
    system=None,
    atmosphere=None,
    equivalents: dict | None = None,
    progress: bool = True,
) -> CompareResult:
    """Run SPSA (paper and calibrated gains), Adam, L-BFGS and LM from the same starts.

    Args:
        data: :class:`~parasim_jax.data.FlightData`.
        config: :class:`CompareConfig`.
        space: estimated parameters (default :func:`paper_parameters` of the first sample).
        system: parachute (default ``G12()``); atmosphere: default the dataset's own
            (:func:`~parasim_jax.data_atmosphere`).
        equivalents: a :func:`measure_equivalents` result for this cost and these starts, if
            already measured (default: measure it here).
        progress: tqdm bars.

    Returns:
        :class:`CompareResult` (``runs`` keyed by method, plus the measured equivalents).
    """
    space, cost, z0, keys = study_setup(data, config.channels, config.n_starts, config.seed, space=space, system=system,
                                        atmosphere=atmosphere)
    eq = measure_equivalents(cost, z0) if equivalents is None else equivalents
    runs = {}
    for m in config.methods:
        if m.startswith("spsa"):
            runs[m] = _run_spsa(m, config, cost, z0, keys, progress)
        else:
            runs[m] = _run_gradient(m, config, cost, z0, eq, progress)
    width = max(r.cost.shape[1] for r in runs.values())
    for r in runs.values():
        r.cost, r.evaluations = _pad(r.cost, width), _pad(r.evaluations, width)
        r.time_s = _pad(r.time_s[None], width)[0]
    return CompareResult(config=config, space=space, cost=cost, z0=z0, equivalents=eq, runs=runs)
