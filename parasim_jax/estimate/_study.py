"""The paper's 40-start SPSA study (Results section, Table 1, Fig. 9) as one function."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..model._system import ParachuteSystem
from ._cost import PAPER_CHANNELS, PEMCost, make_pem_cost
from ._parameters import MODEL_PARAMETER_NAMES, ParameterSpace, paper_parameters
from ._pool import check_pool_slots
from .._interrupt import Interrupted
from ._gradient import STOP_INTERRUPTED, FitResult, LeastSquaresFit, fit_multistart
from ._spsa import (FLAT_OPTIONS, SPSA, GainSchedule, SPSAResult, _chunk_batch, _drive, _finalise_batch,
                    _init_batch_compiling_chunk, _interrupted_if_short, spsa_options)

TABLE1_LABELS = {
    "cd_offset": "C_d offset",
    "cd_scale": "C_d scale factor",
    "cm_scale": "C_m scale factor",
    "a11_scale": "A_11 scale factor",
    "a15_scale": "A_15 scale factor",
    "a33_scale": "A_33 scale factor",
    "a55_scale": "A_55 scale factor",
}
# The paper's Table 1 (after removing its two outliers): (mean, median, STD) initial / estimate.
PAPER_TABLE1 = {
    "cd_offset": ((0.7267, 0.6916, 0.1795), (0.6249, 0.6743, 0.0893)),
    "cd_scale": ((0.5718, 0.5293, 0.4373), (0.0978, 0.0270, 0.1244)),
    "cm_scale": ((1.2745, 1.2542, 0.4214), (1.2702, 1.2548, 0.4234)),
    "a11_scale": ((1.5360, 1.7042, 0.7553), (1.5047, 1.4718, 0.7943)),
    "a15_scale": ((1.5910, 1.6353, 0.8996), (1.5091, 1.4677, 0.8690)),
    "a33_scale": ((1.5833, 1.6369, 0.6903), (1.5871, 1.5594, 0.7169)),
    "a55_scale": ((1.6331, 1.8531, 0.8751), (1.6793, 1.7241, 0.9011)),
}


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """Settings of the multistart study.

    Two presets: :meth:`StudyConfig.paper` (the same as ``StudyConfig()``: the paper's literal
    gains and nothing after SPSA) and :meth:`StudyConfig.recommended` (the default of
    :func:`run_study` and of ``python -m parasim_jax.run``: Spall's calibrated gain and a short
    Levenberg-Marquardt polish, which takes the starts to the noise floor; see
    ``docs/study.md``). Keyword arguments of either override single fields.

    The SPSA options are flat fields, spelled as :class:`SPSA`'s old keywords (``blocking``,
    ``block_tolerance``, ``calibrate``, ``target_step``, ``averaging``, ``rescale_*``: the
    names of ``summary.json``'s ``config`` and of a checkpoint's fingerprint);
    :meth:`spsa_options` turns them into SPSA's option objects
    (:class:`~parasim_jax.estimate.Blocking`, ...) and :meth:`spsa` builds the optimiser.

    Attributes:
        n_starts: number of SPSA starts (40).
        n_iterations: SPSA iterations per start (100).
        seed: seeds the initial guesses and every start's PRNG key.
        a, c, A, alpha, gamma: SPSA gains (1, 0.01, 10, 0.602, 0.101), in normalised units.
        blocking: Spall's third evaluation, rejecting steps that worsen the cost.
        block_tolerance: with blocking, the cost increase a step may make and still be
            accepted [cost units] (0: every increase is rejected). Spall (1998) allows one
            so that the iterate can leave shallow local minima.
        calibrate: Spall's gain calibration of ``a`` from the initial gradient magnitude.
        target_step: the calibrated first step size [normalised units].
        averaging: ``None`` or ``"tail"`` iterate averaging.
        gradient_averages: simultaneous-perturbation gradient estimates averaged per iteration
            (Spall 1998; 1, the paper's, by default). Each costs two more simulations per
            iteration and start.
        rescale_every: ``None`` (default, the paper's algorithm) or ``N``: every ``N``
            iterations each start measures its coordinate curvatures (``2 p`` simulations) and
            shrinks the steps of the stiffest coordinates (:class:`SPSA`'s diagonal curvature
            scaling, a heuristic of this library). Needs blocking.
        rescale_rho: its bound on ``a_k`` times the expected curvature along a perturbation.
        rescale_max: the largest scale of a soft coordinate (>= 1; 1 only shrinks stiff ones).
        channels: measured channels in the cost.
        chunk_size: iterations per compiled chunk (the progress bar's granularity).
        outlier_factor: see :func:`find_outliers`.
        polish_iterations: after SPSA, refine every start by Levenberg-Marquardt for at most
            this many iterations (:func:`polish_study`); 0 (default) keeps SPSA's estimates.
        pool_slots: how SPSA's batches of simulations are integrated (the cost's
            ``pool_slots``): ``None`` (default) a work pool whose lanes take a new simulation as
            soon as theirs ends, sized from the batch; ``N > 0`` that many lanes per device;
            0 plain ``jax.vmap`` (every simulation of a batch waits for the slowest). The
            estimates are the same either way.
    """

    n_starts: int = 40
    n_iterations: int = 100
    seed: int = 0
    a: float = 1.0
    c: float = 0.01
    A: float = 10.0
    alpha: float = 0.602
    gamma: float = 0.101
    blocking: bool = True
    block_tolerance: float = 0.0
    calibrate: bool = False
    target_step: float = 0.05
    averaging: str | None = None
    channels: tuple = PAPER_CHANNELS
    chunk_size: int = 10
    outlier_factor: float = 3.0
    polish_iterations: int = 0
    pool_slots: int | None = None
    gradient_averages: int = 1
    rescale_every: int | None = None
    rescale_rho: float = 1.0
    rescale_max: float = 10.0

    def __post_init__(self):
        if self.n_starts < 1 or self.n_iterations < 0 or self.chunk_size < 1:
            raise ValueError("n_starts >= 1, n_iterations >= 0 and chunk_size >= 1 are required")
        if not all(v > 0 for v in (self.a, self.c, self.alpha, self.gamma)) or self.A < 0:
            raise ValueError("SPSA gains need a, c, alpha, gamma > 0 and A >= 0")
        if not (isinstance(self.polish_iterations, (int, np.integer)) and self.polish_iterations >= 0):
            raise ValueError(f"polish_iterations must be an int >= 0, got {self.polish_iterations!r}")
        check_pool_slots(self.pool_slots)
        self.spsa()  # checks every SPSA option (ValueError naming the field)

    @classmethod
    def paper(cls, **overrides) -> "StudyConfig":
        """The paper's literal settings (Kothandaraman & Rotea 2005): 40 starts x 100 iterations,
        a = 1, c = 0.01, A = 10, alpha = 0.602, gamma = 0.101, blocking, no calibration, no
        polish. With a = 1 in normalised units most steps are blocked, so the starts end far
        above the noise floor (about 14 x on the bundled flight; ``docs/study.md``)."""
        return cls(**overrides)

    @classmethod
    def recommended(cls, **overrides) -> "StudyConfig":
        """The paper's study as this library runs it by default: the same 40 starts x 100 SPSA
        iterations with Spall's gain calibration (``a`` set so the first step is 0.1 long in
        normalised units, :data:`RECOMMENDED`) and then at most 5 Levenberg-Marquardt
        iterations from every SPSA end point (:func:`polish_study`). On the bundled flight the
        median start ends within 2 % of the realised noise floor and the effective C_d within
        1 % of the truth (``benchmarks/results/default_study.md``)."""
        return cls(**{**RECOMMENDED, **overrides})

    def preset(self) -> str:
        """``"paper"`` or ``"recommended"`` when every SPSA and polish setting is that preset's
        (the number of starts, iterations, seed, channels and chunking aside), else ``"custom"``."""
        keep = {"n_starts", "n_iterations", "seed", "channels", "chunk_size", "pool_slots", "outlier_factor"}
        mine = {k: v for k, v in dataclasses.asdict(self).items() if k not in keep}
        for name, ref in (("paper", StudyConfig()), ("recommended", StudyConfig(**RECOMMENDED))):
            if mine == {k: v for k, v in dataclasses.asdict(ref).items() if k not in keep}:
                return name
        return "custom"

    def spsa_options(self) -> dict:
        """SPSA's option objects from this config's flat fields (the old :class:`SPSA` keywords it
        shares, :data:`SPSA_FIELDS`): ``{"blocking", "averaging", "calibration", "scaling"}``,
        each a :class:`~parasim_jax.estimate.Blocking`, ... or ``None`` (off)."""
        return spsa_options(**{k: getattr(self, k) for k in SPSA_FIELDS})

    def spsa(self) -> SPSA:
        """The :class:`SPSA` these settings describe (``ValueError`` for a bad one)."""
        return SPSA(gains=GainSchedule(**{k: getattr(self, k) for k in GAIN_FIELDS}), num_iterations=self.n_iterations,
                    gradient_averages=self.gradient_averages, **self.spsa_options())


#: The :class:`GainSchedule` fields that are StudyConfig fields of the same name.
GAIN_FIELDS = ("a", "c", "A", "alpha", "gamma")
#: The StudyConfig fields that are SPSA's flat option keywords (:data:`~._spsa.FLAT_OPTIONS`);
#: ``n_average``, ``n_calibration`` and ``rescale_step`` are not among them and keep SPSA's
#: defaults.
SPSA_FIELDS = tuple(f.name for f in dataclasses.fields(StudyConfig) if f.name in FLAT_OPTIONS)


#: What :meth:`StudyConfig.recommended` changes from the paper's settings. Measured on the
#: bundled flight, seeds 0-2 (``benchmarks/default_study.py``); the paper's gain a = 1 is kept
#: as the starting value that calibration replaces.
RECOMMENDED = dict(calibrate=True, target_step=0.1, A=100.0, polish_iterations=5)


@dataclasses.dataclass
class StudyResult:
    """Everything the paper reports, per start and summarised (physical units unless noted)."""

    config: StudyConfig
    space: ParameterSpace
    cost: PEMCost
    z0: np.ndarray  # (n_starts, p) normalised initial guesses
    theta0: np.ndarray  # (n_starts, p) physical initial guesses
    theta: np.ndarray  # (n_starts, p) physical estimates
    initial_cost: np.ndarray  # (n_starts,)
    final_cost: np.ndarray  # (n_starts,)
    outlier: np.ndarray  # (n_starts,) bool
    outlier_rule: str
    spsa: SPSAResult  # normalised units, leading start axis
    n_evaluations: int
    wall_s: float
    compile_s: float
    run_s: float
    completed_iterations: int  # config.n_iterations unless the run was interrupted (Ctrl-C)
    spsa_final_cost: np.ndarray  # (n_starts,) SPSA's own final cost (final_cost unless polished)
    polish: FitResult | None = None  # the Levenberg-Marquardt refinement (polish_study), if any
    polish_s: float = 0.0  # its wall time [s] (included in wall_s)

    @property
    def interrupted(self) -> bool:
        """SPSA stopped before ``config.n_iterations``, or the polish before it finished (see
        :class:`~parasim_jax.Interrupted`)."""
        polish_cut = self.polish is not None and bool(np.any(np.asarray(self.polish.stop) == STOP_INTERRUPTED))
        return self.completed_iterations < self.config.n_iterations or polish_cut

    @property
    def inliers(self) -> np.ndarray:
        return ~self.outlier

    def table1(self) -> dict:
        """Mean, median and STD of initial guesses and estimates per model factor (inliers)."""
        return table1(self.space, self.theta0, self.theta, self.outlier)

    def median_theta(self) -> np.ndarray:
        """The single model of the paper: the median of the inlier estimates, per parameter."""
        return np.median(self.theta[self.inliers], axis=0)


def _log_threshold(costs, factor: float) -> tuple[np.ndarray, np.ndarray, float] | None:
    """The outlier rule on log-costs: ``(finite, log10 H of the finite costs, threshold)``,
    or None when no cost is finite and positive (see :func:`find_outliers`)."""
    costs = np.asarray(costs, dtype=float)
    finite = np.isfinite(costs) & (costs > 0)
    if not finite.any():
        return None
    lc = np.log10(costs[finite])
    med = np.median(lc)
    mad = 1.4826 * np.median(np.abs(lc - med))
    return finite, lc, med + max(factor * mad, np.log10(2.0))


def find_outliers(costs: np.ndarray, factor: float = 3.0) -> tuple[np.ndarray, str]:
    """Starts stuck in a local minimum, by an explicit robust rule on log-costs.

    A start is an outlier when its final cost is not finite, or when
    ``log10(H) > median(log10 H) + max(factor * 1.4826 * MAD(log10 H), log10(2))``:
    more than ``factor`` robust standard deviations above the median *and* more than twice
    the median cost. (The paper drops the last two histogram bins; this rule says the same
    thing without depending on the binning, and never flags anything when all starts agree.)
    :func:`outlier_threshold` is the same threshold in cost units (Fig. 9's dashed line).

    Returns:
        ``(mask, description)``.
    """
    costs = np.asarray(costs, dtype=float)
    rule = _log_threshold(costs, factor)
    if rule is None:
        return ~(np.isfinite(costs) & (costs > 0)), "no start reached a finite cost"
    finite, lc, threshold = rule
    mask = ~finite
    mask[finite] = lc > threshold
    rule = (f"outlier if cost is not finite or log10(cost) > median + max({factor:g} x 1.4826 MAD, log10 2) "
            f"= {threshold:.4f} (cost > {10 ** threshold:.6g})")
    return mask, rule


def outlier_threshold(costs, factor: float) -> float | None:
    """The cost above which :func:`find_outliers` flags a start (``10 ** threshold``), or None
    when no cost is finite and positive. (:func:`find_outliers` compares log-costs, so a cost
    within rounding of this value may fall either side.)"""
    rule = _log_threshold(costs, factor)
    return None if rule is None else float(10 ** rule[2])


def table1(space: ParameterSpace, theta0: np.ndarray, theta: np.ndarray, outlier: np.ndarray) -> dict:
    """The paper's Table 1: per model factor, (mean, median, STD) of initial and estimate."""
    keep = ~np.asarray(outlier)
    out = {}
    for n in MODEL_PARAMETER_NAMES:
        if n not in space.names:
            continue
        i = space.index(n)
        a, b = theta0[keep, i], theta[keep, i]
        out[n] = {
            "label": TABLE1_LABELS[n],
            "initial": {"mean": float(np.mean(a)), "median": float(np.median(a)), "std": float(np.std(a, ddof=1)) if a.size > 1 else 0.0},
            "estimate": {"mean": float(np.mean(b)), "median": float(np.median(b)), "std": float(np.std(b, ddof=1)) if b.size > 1 else 0.0},
        }
    return out


def initial_guesses(space: ParameterSpace, n_starts: int, key) -> np.ndarray:
    """Normalised starts: theta_1..7 uniform in their boxes, initial states at nominal."""
    z = np.tile(np.asarray(space.to_normalised(space.nominal)), (n_starts, 1))
    idx = [space.index(n) for n in MODEL_PARAMETER_NAMES if n in space.names]
    z[:, idx] = np.asarray(jax.random.uniform(key, (n_starts, len(idx)), dtype=jnp.float64))
    return z


def first_samples(data):
    """What :func:`paper_parameters` should centre its initial-state box on: each motion
    channel's first *present* sample (``FlightData.first_sample``; on multi-rate data a
    channel's first sample can come after ``t[0]``, where ``channels[c][0]`` is NaN), or
    ``data`` itself when it is not a FlightData (a dict of first samples)."""
    if not hasattr(data, "first_sample"):
        return data
    return data.first_sample(tuple(c for c in PAPER_CHANNELS if c in data.channels))


def study_setup(data, channels, n_starts: int, seed: int, *, space=None, system=None, atmosphere=None, pool_slots=None):
    """What every multistart run on ``data`` starts from: the parameter space (default
    :func:`paper_parameters` of the first sample), the PEM cost (with ``pool_slots``, see
    :class:`StudyConfig`), the normalised starts and one PRNG key per start, all drawn from
    ``seed`` as in the paper's study.

    Returns:
        ``(space, cost, z0 (n_starts, p), keys (n_starts,))``.
    """
    if space is None:
        space = paper_parameters(first_samples(data))
    if atmosphere is None:
        from ..model._spec import data_atmosphere

        atmosphere = data_atmosphere(data)
    cost = make_pem_cost(data, space, system=system, atmosphere=atmosphere, channels=channels, pool_slots=pool_slots)
    key_init, key_runs = jax.random.split(jax.random.PRNGKey(seed))
    z0 = initial_guesses(space, n_starts, key_init)
    keys = jax.random.split(key_runs, n_starts)
    return space, cost, z0, keys


def run_study(
    data,
    config: StudyConfig | None = None,
    *,
    space: ParameterSpace | None = None,
    system: ParachuteSystem | None = None,
    atmosphere=None,
    progress: bool = True,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
) -> StudyResult:
    """Estimate the parachute parameters from ``data`` by multistart constrained SPSA.

    All starts run in one compiled program per chunk of iterations (``vmap`` over the starts'
    PRNG keys); a tqdm bar shows progress across iterations.

    Args:
        data: :class:`~parasim_jax.data.FlightData` with the cost's channels and wind inputs.
        config: :class:`StudyConfig` (default :meth:`StudyConfig.recommended`: calibrated
            SPSA and a short Levenberg-Marquardt polish; :meth:`StudyConfig.paper` for the
            paper's literal settings).
        space: the estimated parameters (default :func:`paper_parameters` from the first sample).
        system: the parachute (default ``G12()``).
        atmosphere: the day's atmosphere (default the dataset's own, :func:`~parasim_jax.data_atmosphere`:
            ``metadata["atmosphere"]`` if recorded, else the ISA with the datum at
            ``metadata["datum_altitude_m"]``).
        progress: show the progress bar.
        checkpoint: a file (``.npz``) to save SPSA's state to after every chunk of
            iterations (written atomically: a kill leaves the previous chunk's); ``None``: none.
        resume: continue from ``checkpoint`` if it exists (it must come from the same
            settings, parameter box, model and data, else ``ValueError`` naming what differs).
            The result is the same, bit for bit, as a run that was never stopped.

    Raises:
        ValueError: ``resume`` without ``checkpoint``, or a checkpoint of another study.
        Interrupted: on Ctrl-C between chunks of iterations, carrying the :class:`StudyResult`
            of the iterations done (``completed_iterations``), outliers and all.
    """
    if config is None:
        config = StudyConfig.recommended()
    if not isinstance(config, StudyConfig):
        raise ValueError(f"config must be a StudyConfig, got {type(config).__name__}")
    t_start = time.perf_counter()
    space, cost, z0, keys = study_setup(data, config.channels, config.n_starts, config.seed, space=space, system=system,
                                        atmosphere=atmosphere, pool_slots=config.pool_slots)
    spsa = config.spsa()
    lower, upper = jnp.zeros(len(space)), jnp.ones(len(space))
    objective = cost.normalised

    t0 = time.perf_counter()
    states, row0 = _init_batch_compiling_chunk(spsa, objective, jnp.asarray(z0), keys, lower, upper,
                                               config.chunk_size)
    jax.block_until_ready(states.z)
    t_init = time.perf_counter() - t0
    chunk_times: list = []
    on_chunk, done = None, 0
    if checkpoint is not None:
        fingerprint = study_fingerprint(config, space, cost, data)
        if resume and Path(checkpoint).is_file():
            states, row0, done = load_checkpoint(checkpoint, fingerprint, states, row0)
        on_chunk = lambda st, hist, n: save_checkpoint(checkpoint, st, hist, n, fingerprint)  # noqa: E731
    elif resume:
        raise ValueError("resume=True needs the checkpoint file to resume from (checkpoint=PATH)")
    states, history, completed = _drive(spsa, objective, states, row0, _chunk_batch, config.chunk_size, progress,
                                        f"SPSA x{config.n_starts}", axis=1, chunk_times=chunk_times,
                                        completed=done, on_chunk=on_chunk)
    t0 = time.perf_counter()
    result = _finalise_batch(spsa, objective, states, history)
    jax.block_until_ready(result.z)
    t_final = time.perf_counter() - t0
    wall = time.perf_counter() - t_start

    # compile time: the first chunk (and init/finalise) minus what they cost once compiled
    per_it = [dt / n for n, dt in chunk_times[1:] if n == chunk_times[0][0]] if len(chunk_times) > 1 else []
    steady_it = float(np.median(per_it)) if per_it else 0.0
    compile_s = (chunk_times[0][1] - steady_it * chunk_times[0][0]) if chunk_times else 0.0
    compile_s += t_init + t_final  # each is dominated by its compile (one batch of evaluations)
    run_s = sum(dt for _, dt in chunk_times) - (chunk_times[0][1] - steady_it * chunk_times[0][0] if chunk_times else 0.0)

    # with iterate averaging the estimate is the averaged iterate (Polyak-Ruppert), else the last
    z_final = result.z if result.z_average is None else result.z_average
    final_cost = np.asarray(result.cost if result.cost_average is None else result.cost_average)
    mask, rule = find_outliers(final_cost, config.outlier_factor)
    theta = np.asarray(space.from_normalised(z_final))
    study = StudyResult(
        config=config, space=space, cost=cost, z0=z0, theta0=np.asarray(space.from_normalised(z0)), theta=theta,
        initial_cost=np.asarray(result.history.cost[:, 0]), final_cost=final_cost, outlier=mask, outlier_rule=rule,
        spsa=result, n_evaluations=int(np.sum(np.asarray(result.n_evaluations))), wall_s=wall,
        compile_s=float(compile_s), run_s=float(run_s), completed_iterations=completed,
        spsa_final_cost=final_cost,
    )
    study = _interrupted_if_short(study, completed, config.n_iterations)
    return polish_study(study, config.polish_iterations, progress=progress) if config.polish_iterations else study


CHECKPOINT_FORMAT = "parasim_jax.study_checkpoint"
CHECKPOINT_VERSION = 1


def study_fingerprint(config: StudyConfig, space: ParameterSpace, cost: PEMCost, data) -> dict:
    """What a checkpoint must match to be resumed: every setting (the chunk size too: the
    iterations are grouped the same way), the parameter box, and SHA-256 hashes of the data's
    arrays and of the model's (system, atmosphere, wind) arrays."""
    import equinox as eqx

    def digest(arrays) -> str:
        h = hashlib.sha256()
        for a in arrays:
            a = np.ascontiguousarray(np.asarray(a))
            h.update(str((a.dtype.str, a.shape)).encode())
            h.update(a.tobytes())
        return h.hexdigest()

    cfg = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(config).items()}
    cfg.pop("polish_iterations")  # the polish runs after SPSA: another value may resume
    return {
        "config": cfg,
        "space": {"names": list(space.names), "lower": np.asarray(space.lower).tolist(),
                  "upper": np.asarray(space.upper).tolist()},
        "data_sha256": digest([data.t, *data.channels.values(), *data.inputs.values()]),
        "model_sha256": digest(jax.tree.leaves(eqx.filter((cost.system, cost.atmosphere, cost.wind), eqx.is_array))),
    }


def save_checkpoint(path, states, history, completed: int, fingerprint: dict) -> None:
    """SPSA's batch state and history after ``completed`` iterations, as ``.npz`` (arrays
    only, no pickle), written to a temporary name and renamed."""
    import equinox as eqx

    path = Path(path)
    arrays = {f"state_{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(eqx.filter(states, eqx.is_array)))}
    arrays.update({f"history_{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(history))})
    meta = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "completed": int(completed),
            "fingerprint": fingerprint}
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:  # an interrupt while writing: the last checkpoint stays, no half file is left
        tmp.unlink(missing_ok=True)
        raise


def load_checkpoint(path, fingerprint: dict, states, history):
    """``(states, history, completed)`` from a :func:`save_checkpoint` file, with ``states``
    and ``history`` (a fresh run's) as the templates of their structure.

    Raises:
        ValueError: not a study checkpoint, or one of another study (naming what differs).
    """
    import equinox as eqx

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            saved = {k: z[k] for k in z.files if k != "meta"}
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{path}: not a readable study checkpoint ({e})") from None
    if meta.get("format") != CHECKPOINT_FORMAT or meta.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} version {CHECKPOINT_VERSION} file")
    old = meta["fingerprint"]
    differ = [k for k in fingerprint if old.get(k) != fingerprint[k]]
    if differ:
        detail = ""
        if "config" in differ:
            keys = sorted(k for k in fingerprint["config"] if old["config"].get(k) != fingerprint["config"][k])
            detail = f" (settings {', '.join(keys)})"
        raise ValueError(f"{path}: the checkpoint is of another study: its {', '.join(differ)} differ{detail}")

    def fill(template, prefix):
        arrays, static = eqx.partition(template, eqx.is_array)
        leaves, treedef = jax.tree.flatten(arrays)
        new = []
        for i, leaf in enumerate(leaves):
            a = saved.get(f"{prefix}_{i}")
            if a is None or a.dtype != np.asarray(leaf).dtype or (prefix == "state" and a.shape != leaf.shape):
                raise ValueError(f"{path}: the checkpoint's {prefix} does not fit this study (array {i})")
            new.append(jnp.asarray(a))
        return eqx.combine(jax.tree.unflatten(treedef, new), static)

    return fill(states, "state"), fill(history, "history"), int(meta["completed"])


#: Polishing starts this far inside the box [normalised units]: Levenberg-Marquardt works on
#: MINUIT's sine transform of the box, whose derivative vanishes exactly on a bound (where SPSA's
#: projection often leaves a parameter), so a start exactly there could not move off it.
POLISH_MARGIN = 1e-3


def polish_study(result: StudyResult, max_iterations: int = 100, *, progress: bool = True) -> StudyResult:
    """Refine every start's estimate by Levenberg-Marquardt with exact Jacobians (autodiff).

    SPSA descends slowly along the cost's ill-conditioned directions (the Gauss-Newton
    Hessian at the truth of the bundled flight has eigenvalues from 1e-5 to 230 in normalised
    units), so after a fixed budget some starts still lag the best fit
    (``benchmarks/results/study_quality.md``). A few Levenberg-Marquardt iterations from each
    end point (``LeastSquaresFit(normal_equations=True)``: forward-mode Jacobians through the
    solver, all starts in one batch split over the local devices) finish the descent. SPSA
    remains the global search: the polish only goes downhill from where each start ended.
    That iteration rather than optimistix's (the default of :class:`~parasim_jax.LeastSquaresFit`):
    on the bundled flight's default study its 5 iterations took the median start to 0.98 x
    the realised noise floor against optimistix's 1.02 x, in 16.9 s from an empty compile
    cache against 29.2 s (its programs compile in about half the time, and its batch runs on
    every core), on the project's 2-core machine.

    Args:
        result: a :class:`StudyResult` (from :func:`run_study`).
        max_iterations: Levenberg-Marquardt iterations per start at most (it stops earlier on
            its tolerances).
        progress: show a progress bar.

    Returns:
        A copy of ``result`` with the polished ``theta`` and ``final_cost``, the outliers
        recomputed from them, ``spsa_final_cost`` kept, ``polish`` (the
        :class:`~parasim_jax.FitResult`) and ``polish_s`` set, ``config.polish_iterations =
        max_iterations``, and ``wall_s`` including the polish.
        A start's polished cost is the best point Levenberg-Marquardt evaluated, never above
        its cost at the start of the polish (SPSA's point, moved at most ``POLISH_MARGIN``
        inside the box).

    Raises:
        ValueError: ``max_iterations < 1``, or ``result`` is not a StudyResult.
        Interrupted: on Ctrl-C between chunks, carrying the study polished so far.
    """
    if not (isinstance(max_iterations, (int, np.integer)) and max_iterations >= 1):
        raise ValueError(f"max_iterations must be an int >= 1, got {max_iterations!r}")
    if not isinstance(result, StudyResult):
        raise ValueError(f"polish_study needs a StudyResult (from run_study), got {type(result).__name__}")
    cost, space = result.cost, result.space
    z0 = jnp.clip(space.to_normalised(jnp.asarray(result.theta)), POLISH_MARGIN, 1.0 - POLISH_MARGIN)
    t0 = time.perf_counter()
    stop = None
    try:
        fit = fit_multistart(LeastSquaresFit(max_iterations=int(max_iterations), normal_equations=True),
                             cost.normalised_residuals, z0,
                             chunk_size=10, progress=progress, desc="LM polish")
    except Interrupted as e:
        fit, stop = e.result, e
    polish_s = time.perf_counter() - t0
    final_cost = np.asarray(fit.cost, dtype=float)
    mask, rule = find_outliers(final_cost, result.config.outlier_factor)
    polished = dataclasses.replace(
        result, config=dataclasses.replace(result.config, polish_iterations=int(max_iterations)),
        theta=np.asarray(space.from_normalised(fit.z)), final_cost=final_cost, outlier=mask, outlier_rule=rule,
        polish=fit, polish_s=float(polish_s), wall_s=result.wall_s + polish_s,
    )
    if stop is not None:
        raise Interrupted(polished, stop.completed, stop.requested)
    return polished
