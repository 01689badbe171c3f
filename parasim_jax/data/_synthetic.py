"""Seeded synthetic flight tests in the spirit of the paper's SPSA study (Kothandaraman & Rotea 2005).

:func:`make_synthetic_flight` simulates a "true" G-12 drop (parameters inside the paper's
bounds but away from the nominal model) through a smooth, seeded wind like the paper's
Figs 7-8, samples positions and velocities like a GPS receiver, adds noise
(:class:`GPSNoise`), and returns the measurements (:class:`FlightData`) and, separately, the
truth (a JSON-serialisable dict; :func:`write_truth` / :func:`read_truth`). The clean
trajectory is never stored: rebuild it with ``ps.simulate`` from :func:`true_params`,
:func:`true_y0` and :func:`true_wind` using ``truth["solver"]``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Mapping, Sequence

import jax
import numpy as np

from .._csv import read_json_text
from .._simulate import OUTPUT_NAMES, simulate
from ..model._atmosphere import ISA, AbstractAtmosphere
from ..model._dynamics import STATE_UNITS, body_to_ned
from ..model._names import INITIAL_STATE_NAMES, PAPER_BOUNDS
from ..model._system import G12, ModelParams, ParachuteSystem
from ..model._wind import AbstractWind, TimeTableWind
from ._flightdata import PAPER_CHANNELS, STANDARD_UNITS, FlightData

GENERATOR_VERSION = 1
TRUTH_FORMAT = "parasim_jax.synthetic_truth"
TRUTH_VERSION = 1

#: The "true" parameters of the bundled dataset: inside the paper's bounds, away from the
#: nominal (0, 1, 1, 1, 1, 1, 1). C_d(alpha_T) = 0.5 + 0.3 C_d*(alpha_T), so C_d(0) = 0.74 (the
#: nominal model has 0.80: the truth falls about 4 % faster).
TRUE_PARAMS = ModelParams(
    cd_offset=0.5, cd_scale=0.3, cm_scale=1.2, a11_scale=1.1, a15_scale=0.9, a33_scale=1.2, a55_scale=1.0
)
RELEASE_ALTITUDE = 1200.0  # m above the datum
RELEASE_THETA = math.radians(3.0)  # a small swing, rad
RELEASE_PSI = 0.5  # heading, rad (the system is axisymmetric; only the swing plane depends on it)
TRUTH_SOLVER = {"solver": "Tsit5", "rtol": 1e-9, "atol": 1e-9, "max_steps": 100_000}
WIND_KNOT_SPACING = 5.0  # s


@dataclasses.dataclass(frozen=True)
class GPSNoise:
    """Measurement noise of a GPS-like receiver (and, optionally, an attitude reference).

    White Gaussian noise, independent between channels and samples, with standard
    deviations (defaults typical of a single-frequency GPS receiver):

    Attributes:
        sigma_pos_h: X and Y [m] (1.5).
        sigma_pos_v: Z [m] (3.0).
        sigma_vel_h: Xdot and Ydot [m/s] (0.1).
        sigma_vel_v: Zdot [m/s] (0.2).
        gm_sigma_pos_h, gm_sigma_pos_v: stationary standard deviation of an added first-order
            Gauss-Markov position error on X, Y and on Z [m] (default 0: off, so the default
            noise is white). Each channel's process is independent, started from its
            stationary distribution, ``x_k = a x_{k-1} + sigma sqrt(1 - a^2) w_k`` with
            ``a = exp(-dt / gm_tau)``.
        gm_tau: correlation time of the Gauss-Markov error [s].
        sigma_angle: phi, theta, psi [rad], used only when attitude channels are requested.
        sigma_rate: p, q, r [rad/s], used only when rate channels are requested.

    The total (stationary) standard deviation of a position channel is
    ``sqrt(sigma_white^2 + sigma_gm^2)``; see :meth:`sigmas`.
    """

    sigma_pos_h: float = 1.5
    sigma_pos_v: float = 3.0
    sigma_vel_h: float = 0.1
    sigma_vel_v: float = 0.2
    gm_sigma_pos_h: float = 0.0
    gm_sigma_pos_v: float = 0.0
    gm_tau: float = 60.0
    sigma_angle: float = 0.01
    sigma_rate: float = 0.005

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
                raise ValueError(f"GPSNoise.{f.name} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, f.name, float(v))
        if self.gm_tau <= 0:
            raise ValueError(f"GPSNoise.gm_tau must be > 0 s, got {self.gm_tau!r}")

    def white_sigmas(self) -> dict[str, float]:
        """White-noise standard deviation of every channel (``OUTPUT_NAMES`` order)."""
        h, v, vh, vv, a, r = (self.sigma_pos_h, self.sigma_pos_v, self.sigma_vel_h, self.sigma_vel_v,
                              self.sigma_angle, self.sigma_rate)
        return {"X": h, "Y": h, "Z": v, "Xdot": vh, "Ydot": vh, "Zdot": vv,
                "phi": a, "theta": a, "psi": a, "p": r, "q": r, "r": r}

    def gm_sigmas(self) -> dict[str, float]:
        """Gauss-Markov (stationary) standard deviation of every channel (0 except positions)."""
        out = {c: 0.0 for c in OUTPUT_NAMES}
        out.update(X=self.gm_sigma_pos_h, Y=self.gm_sigma_pos_h, Z=self.gm_sigma_pos_v)
        return out

    def sigmas(self) -> dict[str, float]:
        """Total stationary standard deviation of every channel, ``sqrt(white^2 + gm^2)``."""
        w, g = self.white_sigmas(), self.gm_sigmas()
        return {c: math.hypot(w[c], g[c]) for c in OUTPUT_NAMES}

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def describe(self, channels: Sequence[str] = PAPER_CHANNELS) -> str:
        """One line: the noise model with its sigmas, for metadata and reports."""
        w = self.white_sigmas()
        parts = ", ".join(f"{c} {w[c]:g} {STANDARD_UNITS[c]}" for c in channels)
        gm = (
            f"plus first-order Gauss-Markov position error (X,Y {self.gm_sigma_pos_h:g} m, Z {self.gm_sigma_pos_v:g} m, "
            f"tau {self.gm_tau:g} s)"
            if (self.gm_sigma_pos_h > 0 or self.gm_sigma_pos_v > 0)
            else "no correlated (Gauss-Markov) error"
        )
        return f"white Gaussian, independent per channel and sample (1 sigma): {parts}; {gm}"

    def sample(self, rng: np.random.Generator, ts, channels: Sequence[str] = PAPER_CHANNELS) -> dict[str, np.ndarray]:
        """Draw one noise record ``{channel: (n,)}`` at the times ``ts`` [s].

        Per channel (in ``channels`` order): the white noise, then (position channels with a
        non-zero Gauss-Markov sigma) the correlated error.
        """
        ts = np.asarray(ts, dtype=float)
        w, g = self.white_sigmas(), self.gm_sigmas()
        out = {}
        for c in channels:
            if c not in w:
                raise ValueError(f"GPSNoise.sample: unknown channel {c!r}; allowed: {list(OUTPUT_NAMES)}")
            e = w[c] * rng.standard_normal(ts.shape[0])
            if g[c] > 0:
                e = e + gauss_markov(rng, ts, g[c], self.gm_tau)
            out[c] = e
        return out


def gauss_markov(rng: np.random.Generator, ts, sigma: float, tau: float, size: int | None = None) -> np.ndarray:
    """A stationary first-order Gauss-Markov process sampled at ``ts`` (any spacing).

    ``x(t_0) ~ N(0, sigma^2)``, ``x_k = a_k x_{k-1} + sigma sqrt(1 - a_k^2) w_k`` with
    ``a_k = exp(-(t_k - t_{k-1}) / tau)``: variance ``sigma^2`` at every sample, correlation
    ``exp(-|dt| / tau)``.

    Returns:
        ``(n,)``, or ``(size, n)`` independent realisations.
    """
    ts = np.asarray(ts, dtype=float)
    shape = () if size is None else (size,)
    a = np.exp(-np.diff(ts) / tau)
    b = sigma * np.sqrt(1.0 - a**2)
    w = rng.standard_normal(shape + ts.shape)
    x = np.empty(shape + ts.shape)
    x[..., 0] = sigma * w[..., 0]
    for k in range(1, ts.shape[0]):
        x[..., k] = a[k - 1] * x[..., k - 1] + b[k - 1] * w[..., k]
    return x


def synthetic_wind(rng: np.random.Generator | int, duration: float, spacing: float = WIND_KNOT_SPACING) -> TimeTableWind:
    """A smooth, seeded horizontal wind resembling the paper's Figs 7-8.

    Knots every ``spacing`` s from 0 to ``duration`` (rounded up to a whole knot). Each
    component is a cosine ramp between seeded start and end values (wind_x about 1.5-3 ->
    3.5-5.5 m/s toward north, wind_y about -0.5..-1.5 -> -2..-3.5 m/s toward east) plus three
    seeded low-frequency sinusoids (periods 50-160 s, a few tenths of a m/s) tapered to zero
    at the ends, so the wind varies slowly over the descent. No vertical wind.
    """
    rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    t_end = spacing * math.ceil(duration / spacing - 1e-9)
    t = np.arange(0.0, t_end + spacing / 2, spacing)
    s = t / t_end
    ramp = 0.5 - 0.5 * np.cos(np.pi * s)
    taper = np.sin(np.pi * s)

    def component(start, end, amplitude):
        periods = rng.uniform(50.0, 160.0, size=3)
        phases = rng.uniform(0.0, 2 * np.pi, size=3)
        amps = amplitude * rng.uniform(0.5, 1.0, size=3) / 3
        gust = taper * sum(a * np.sin(2 * np.pi * t / p + ph) for a, p, ph in zip(amps, periods, phases))
        return start + (end - start) * ramp + gust

    wx = component(rng.uniform(1.5, 3.0), rng.uniform(3.5, 5.5), 0.6)
    wy = component(rng.uniform(-1.5, -0.5), rng.uniform(-3.5, -2.0), 0.4)
    return TimeTableWind.from_table(t, np.stack([wx, wy], axis=1))


def _wind_at(wind: AbstractWind, ts: np.ndarray, positions: np.ndarray) -> np.ndarray:
    return np.asarray(jax.vmap(lambda t, x: wind(t, x))(ts, positions))


def release_state(
    system: ParachuteSystem,
    params: ModelParams,
    wind_velocity,
    atmosphere: AbstractAtmosphere | None = None,
    altitude: float = RELEASE_ALTITUDE,
    theta: float = RELEASE_THETA,
    psi: float = RELEASE_PSI,
) -> np.ndarray:
    """A release state near equilibrium: drifting with the wind, descending at the steady rate.

    The NED ground velocity is ``(wind_x, wind_y, V)`` with ``V = sqrt(2 m g / (rho S_ref C_d(0)))``
    the steady descent speed for ``params`` at the release altitude; it is rotated into body
    axes for an attitude ``(phi, theta, psi) = (0, theta, psi)``, with zero body rates,
    ``X = Y = 0`` and ``Z = -altitude`` (``altitude`` [m] above the datum, density from
    ``atmosphere``, default ISA).
    """
    atmosphere = ISA() if atmosphere is None else atmosphere
    rho = float(atmosphere.density(float(atmosphere.datum_altitude) + altitude))
    cd0 = float(params.cd_offset) + float(params.cd_scale) * float(system.cd_table(0.0))
    if cd0 <= 0:
        raise ValueError(f"release_state: C_d(0) = {cd0} must be > 0 for a steady descent")
    v_descent = math.sqrt(2 * float(system.mass) * float(system.gravity) / (rho * float(system.S_ref) * cd0))
    w = np.asarray(wind_velocity, dtype=float)
    v_ned = np.array([w[0], w[1], v_descent])
    R = np.asarray(body_to_ned(0.0, theta, psi))
    uvw = R.T @ v_ned
    return np.array([*uvw, 0.0, 0.0, 0.0, 0.0, theta, psi, 0.0, 0.0, -altitude])


def _params_dict(params: ModelParams) -> dict[str, float]:
    return {n: float(getattr(params, n)) for n in ModelParams.NAMES}


def _sigmas_of(truth_or_sigmas) -> dict[str, float]:
    if isinstance(truth_or_sigmas, GPSNoise):
        return truth_or_sigmas.sigmas()
    if isinstance(truth_or_sigmas, Mapping) and "noise" in truth_or_sigmas:
        return dict(truth_or_sigmas["noise"]["sigmas"])
    if isinstance(truth_or_sigmas, Mapping):
        return {str(k): float(v) for k, v in truth_or_sigmas.items()}
    raise ValueError(
        f"noise_floor: expected a truth dict, a GPSNoise or a mapping channel -> sigma, got {type(truth_or_sigmas).__name__}"
    )


def noise_floor(truth_or_sigmas, weights, n_samples: int | None = None, channels: Sequence[str] = PAPER_CHANNELS) -> float:
    """Expected prediction-error cost (Eqn 21) at the true parameters, i.e. under pure noise.

    With independent zero-mean noise e_k of per-channel variance sigma_i^2 (the same at every
    sample, which holds for white noise and for a stationary Gauss-Markov error alike),
    ``E[sum_k e_k^T P e_k] = N trace(P Sigma) = N sum_i P_ii sigma_i^2`` for any weight P
    (off-diagonal entries do not contribute). For white noise and diagonal P its standard
    deviation is ``sqrt(2 N sum_i P_ii^2 sigma_i^4)``. A fit that also estimates p
    parameters reaches on average about ``(1 - p / (N k))`` of it (k channels).

    Args:
        truth_or_sigmas: a truth dict (uses ``truth["noise"]["sigmas"]``, the total stationary
            sigmas), a :class:`GPSNoise`, or a mapping channel -> sigma.
        weights: a mapping channel -> P_ii, or an array of P_ii (``(k,)``) or P (``(k, k)``)
            with rows in the order of ``channels``.
        n_samples: N, the number of samples (default: ``truth["sampling"]["n_samples"]``).
        channels: the channel order of an array ``weights`` (default ``X, Y, Z, Xdot, Ydot, Zdot``).

    Returns:
        ``N sum_i P_ii sigma_i^2``.

    Raises:
        ValueError: a weighted channel has no noise sigma, wrong weight shape, no N.
    """
    sigmas = _sigmas_of(truth_or_sigmas)
    if n_samples is None:
        try:
            n_samples = int(truth_or_sigmas["sampling"]["n_samples"])
        except (TypeError, KeyError):
            raise ValueError("noise_floor: give n_samples (N) unless passing a truth dict") from None
    if isinstance(weights, Mapping):
        diag = {str(k): float(v) for k, v in weights.items()}
    else:
        P = np.asarray(weights, dtype=float)
        k = len(channels)
        if P.shape == (k, k):
            P = np.diag(P)
        if P.shape != (k,):
            raise ValueError(f"noise_floor: weights must be ({k},) or ({k}, {k}) for channels {list(channels)}, got {P.shape}")
        diag = dict(zip(channels, P.tolist()))
    missing = [c for c in diag if c not in sigmas]
    if missing:
        raise ValueError(f"noise_floor: no noise sigma for channel(s) {missing}; known: {list(sigmas)}")
    return float(n_samples * sum(p * sigmas[c] ** 2 for c, p in diag.items()))


def make_synthetic_flight(
    seed: int = 0,
    true_params: ModelParams = TRUE_PARAMS,
    y0=None,
    duration: float = 120.0,
    rate_hz: float = 1.0,
    noise: GPSNoise = GPSNoise(),
    wind: AbstractWind | None = None,
    system: ParachuteSystem | None = None,
    *,
    channels: Sequence[str] = PAPER_CHANNELS,
    atmosphere: AbstractAtmosphere | None = None,
    effects: Mapping | None = None,
    name: str | None = None,
) -> tuple[FlightData, dict]:
    """Simulate a "true" drop, sample it like a GPS receiver and add noise.

    Args:
        seed: non-negative int; seeds the wind (when ``wind`` is None) and the noise through
            independent ``np.random.SeedSequence(seed).spawn(2)`` streams. Same seed, same data.
        true_params: the true theta_1..theta_7 (default :data:`TRUE_PARAMS`).
        y0: the true release state ``[u, v, w, p, q, r, phi, theta, psi, X, Y, Z]`` (array or
            mapping ``u0 .. Z0``); default :func:`release_state`: 1,200 m above the datum,
            theta = 3 deg, psi = 0.5 rad, drifting with the wind at t = 0, descending at the
            steady rate.
        duration: length of the record [s] (the default release height allows about 125 s).
        rate_hz: sample rate [Hz]; samples at ``k / rate_hz`` for ``k = 0 .. duration*rate_hz``.
        noise: :class:`GPSNoise`.
        wind: the true wind (default :func:`synthetic_wind` with knots every 5 s). It is
            recorded at the sample times (evaluated on the true trajectory) as the inputs.
        system: the parachute (default :func:`parasim_jax.G12`).
        channels: measured channels (default ``X, Y, Z, Xdot, Ydot, Zdot``, as in the paper).
        atmosphere: default ``ISA()`` (datum at sea level).
        effects: ``{label: AbstractEffect}`` hidden in the truth (e.g. a wind bias). The
            recorded wind inputs are the wind *before* the effects change it, as an
            instrument would record it; the truth file lists each effect's class and fields
            (``truth["effects"]``), and its parameters by name (``"label.field"``) in
            ``truth["effect_params"]``.
        name: dataset name for the metadata.

    Returns:
        ``(data, truth)``: the noisy measurements and a JSON-serialisable truth dict (true
        parameters and initial state by name, noise sigmas, seed, generator version, solver
        settings, the true wind table, the noise floor). The clean trajectory is not included.

    Raises:
        ValueError: bad arguments, or the true trajectory reaches the datum (Z >= 0).
        RuntimeError: the truth simulation did not succeed.
    """
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    seed = int(seed)
    if not (duration > 0 and rate_hz > 0 and math.isfinite(duration) and math.isfinite(rate_hz)):
        raise ValueError(f"duration and rate_hz must be finite and > 0, got {duration!r}, {rate_hz!r}")
    if not isinstance(noise, GPSNoise):
        raise ValueError(f"noise must be a GPSNoise, got {type(noise).__name__}")
    unknown = [c for c in channels if c not in OUTPUT_NAMES]
    if unknown or not channels:
        raise ValueError(f"channels must be a non-empty subset of {list(OUTPUT_NAMES)}, got {list(channels)}")
    channels = [c for c in OUTPUT_NAMES if c in channels]
    system_label = "G12()" if system is None else "custom ParachuteSystem"
    system = G12() if system is None else system
    atmosphere = ISA() if atmosphere is None else atmosphere
    wind_ss, noise_ss = np.random.SeedSequence(seed).spawn(2)
    generated_wind = wind is None
    if generated_wind:
        wind = synthetic_wind(np.random.default_rng(wind_ss), duration)

    n = int(math.floor(duration * rate_hz + 1e-9)) + 1
    ts = np.arange(n) / rate_hz
    if y0 is None:
        y0 = release_state(system, true_params, _wind_at(wind, ts[:1], np.array([[0.0, 0.0, -RELEASE_ALTITUDE]]))[0],
                           atmosphere)
    elif isinstance(y0, Mapping):
        missing = [k for k in INITIAL_STATE_NAMES if k not in y0]
        if missing:
            raise ValueError(f"y0 mapping is missing {missing}")
        y0 = np.array([float(y0[k]) for k in INITIAL_STATE_NAMES])
    y0 = np.asarray(y0, dtype=float)

    effects = dict(effects or {})
    opts = {k: v for k, v in TRUTH_SOLVER.items() if k != "solver"}
    traj = simulate(system, y0, ts, params=true_params, wind=wind, atmosphere=atmosphere,
                    effects=tuple(effects.values()), **opts)
    if not bool(traj.success):
        raise RuntimeError(f"make_synthetic_flight: the truth simulation failed: {traj.message()}")
    clean = {c: np.asarray(traj.outputs[c]) for c in OUTPUT_NAMES}
    below = np.flatnonzero(clean["Z"] >= 0.0)
    if below.size:
        raise ValueError(
            f"make_synthetic_flight: the true trajectory reaches the datum (Z = 0) at t = {ts[below[0]]:g} s; "
            f"shorten duration ({duration:g} s) or release higher (y0)"
        )
    positions = np.stack([clean["X"], clean["Y"], clean["Z"]], axis=1)
    wind_rec = _wind_at(wind, ts, positions)
    inputs = {"wind_x": wind_rec[:, 0], "wind_y": wind_rec[:, 1]}
    if np.any(wind_rec[:, 2] != 0.0):
        inputs["wind_z"] = wind_rec[:, 2]

    err = noise.sample(np.random.default_rng(noise_ss), ts, channels)
    measured = {c: clean[c] + err[c] for c in channels}

    sigmas = noise.sigmas()
    name = name or f"synthetic_g12_seed{seed}"
    meta = {
        "name": name,
        "description": (
            "Synthetic G-12 drop test: the parasim_jax 6-DOF model with 'true' parameters away from the nominal "
            "model, flown through a smooth seeded wind, sampled like a GPS receiver with added noise. "
            "Not measured data; the truth is in a separate file."
        ),
        "source": f"synthetic: parasim_jax.data.make_synthetic_flight(seed={seed}), generator version {GENERATOR_VERSION}",
        "rate_hz": float(rate_hz),
        "noise_description": noise.describe(channels),
        "noise_sigmas": {c: sigmas[c] for c in channels},
        "frame": "NED (X north, Y east, Z down); wind is the velocity of the air",
        "datum_altitude_m": float(atmosphere.datum_altitude),
        "atmosphere": type(atmosphere).__name__,
        "system": system_label,
        "seed": seed,
        "generator_version": GENERATOR_VERSION,
    }
    data = FlightData.from_arrays(ts, measured, inputs, meta)

    bounds_ok = all(lo <= float(getattr(true_params, k)) <= hi for k, (lo, hi) in PAPER_BOUNDS.items())
    if isinstance(wind, TimeTableWind):
        tab = wind.table
        x, y = np.asarray(tab.x), np.asarray(tab.y).reshape(tab.x.shape[0], -1)
        wind_entry = {"kind": "TimeTableWind", "t": x.tolist(), "wind_x": y[:, 0].tolist(), "wind_y": y[:, 1].tolist()}
        if y.shape[1] > 2 and np.any(y[:, 2] != 0):
            wind_entry["wind_z"] = y[:, 2].tolist()
    else:
        wind_entry = {"kind": type(wind).__name__, "note": "not serialised; the recorded inputs sample it"}
    wind_entry["generated"] = generated_wind
    from .._version import __version__

    per_channel = {c: n * sigmas[c] ** 2 for c in channels}
    truth = {
        "format": TRUTH_FORMAT,
        "version": TRUTH_VERSION,
        "generator": "parasim_jax.data.make_synthetic_flight",
        "generator_version": GENERATOR_VERSION,
        "parasim_jax_version": __version__,
        "seed": seed,
        "dataset": name,
        "params": _params_dict(true_params),
        "inside_paper_bounds": bounds_ok,
        "y0": dict(zip(INITIAL_STATE_NAMES, y0.tolist())),
        "y0_units": dict(zip(INITIAL_STATE_NAMES, STATE_UNITS)),
        "noise": {"model": "GPSNoise", **noise.to_dict(), "sigmas": {c: sigmas[c] for c in channels}},
        "wind": wind_entry,
        "system": system_label,
        "atmosphere": {"model": type(atmosphere).__name__, "datum_altitude_m": float(atmosphere.datum_altitude)},
        "solver": dict(TRUTH_SOLVER),
        "effects": {label: _effect_entry(e) for label, e in effects.items()},
        "effect_params": {f"{label}.{f}": float(np.asarray(getattr(e, f)))
                          for label, e in effects.items() for f in type(e).parameters},
        "sampling": {"t0": 0.0, "duration": float(ts[-1]), "rate_hz": float(rate_hz), "n_samples": n,
                     "channels": list(channels)},
        "noise_floor": {
            "formula": "E[sum_k e_k^T P e_k] = N * sum_i P_ii * sigma_i^2 (see parasim_jax.data.noise_floor)",
            "n_samples": n,
            "expected_sum_sq": per_channel,
            "unit_weights": float(sum(per_channel.values())),
        },
    }
    return data, truth


def make_synthetic_campaign(n: int = 8, duration: float = 60.0, *, seed: int = 11,
                            true_params: ModelParams = TRUE_PARAMS, **kwargs) -> list[tuple[FlightData, dict]]:
    """``n`` synthetic drops of one canopy for a campaign fit (:func:`parasim_jax.make_campaign`).

    Drop ``s`` is :func:`make_synthetic_flight` with ``seed=s`` (its own wind and noise),
    released from the default state but at its own attitude and body rates: ``phi0, theta0``
    uniform in +-0.2 rad and ``p0, q0`` in +-0.15 rad/s (inside :func:`parasim_jax.paper_parameters`'
    default boxes), drawn from ``seed``. Every drop shares ``true_params``.

    Args:
        n: number of drops (>= 1); duration: each record's length [s] (1 Hz by default).
        seed: seeds the release attitudes and rates.
        true_params, **kwargs: passed to :func:`make_synthetic_flight` (not ``seed``, ``y0``, ``name``).

    Returns:
        ``[(FlightData, truth), ...]``, the drops named ``drop 0``, ``drop 1``, ...
    """
    if int(n) != n or n < 1:
        raise ValueError(f"make_synthetic_campaign: n must be a positive integer, got {n}")
    bad = {"seed", "y0", "name"} & set(kwargs)
    if bad:
        raise TypeError(f"make_synthetic_campaign: {sorted(bad)} are set per drop")
    rng = np.random.default_rng(seed)
    out = []
    for s in range(int(n)):
        _, truth = make_synthetic_flight(seed=s, duration=duration, true_params=true_params, **kwargs)
        y0 = true_y0(truth)
        y0[[3, 4, 6, 7]] = [*rng.uniform(-0.15, 0.15, 2), *rng.uniform(-0.2, 0.2, 2)]
        out.append(make_synthetic_flight(seed=s, duration=duration, true_params=true_params, y0=y0,
                                         name=f"drop {s}", **kwargs))
    return out


def _effect_entry(effect) -> dict:
    fields = {}
    for k, v in vars(effect).items():
        a = np.asarray(v)
        if a.dtype.kind in "fiub":
            fields[k] = a.tolist()
    return {"class": type(effect).__name__, "module": type(effect).__module__, "fields": fields}


# --- truth files -----------------------------------------------------------------------------


_TRUTH_KEYS = ("seed", "generator_version", "params", "y0", "noise", "wind", "solver", "sampling", "noise_floor")


def write_truth(truth: Mapping, path: str | os.PathLike) -> Path:
    """Write a truth dict as JSON (floats at full precision). Returns the path."""
    path = Path(path)
    path.write_text(json.dumps(dict(truth), indent=2, allow_nan=False) + "\n")
    return path


def read_truth(path: str | os.PathLike) -> dict:
    """Read and check a truth file written by :func:`write_truth`.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not JSON, wrong ``format``/``version``, or a missing entry (named).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"truth file {str(path)!r} does not exist")
    try:
        truth = json.loads(read_json_text(path, "truth file"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(truth, dict) or truth.get("format") != TRUTH_FORMAT:
        got = truth.get("format") if isinstance(truth, dict) else type(truth).__name__
        raise ValueError(f"{path}: 'format' is {got!r}, expected {TRUTH_FORMAT!r}")
    if truth.get("version") != TRUTH_VERSION:
        raise ValueError(f"{path}: unsupported truth version {truth.get('version')!r}; this reader reads {TRUTH_VERSION}")
    missing = [k for k in _TRUTH_KEYS if k not in truth]
    if missing:
        raise ValueError(f"{path}: missing entr(y/ies) {missing}")
    for group, names in (("params", ModelParams.NAMES), ("y0", INITIAL_STATE_NAMES)):
        absent = [k for k in names if k not in truth[group]]
        if absent:
            raise ValueError(f"{path}: {group!r} is missing {absent}")
    return truth


def true_params(truth: Mapping) -> ModelParams:
    """The true :class:`parasim_jax.ModelParams` of a truth dict."""
    return ModelParams(**{k: float(truth["params"][k]) for k in ModelParams.NAMES})


def true_y0(truth: Mapping) -> np.ndarray:
    """The true initial state ``(12,)`` in state order."""
    return np.array([float(truth["y0"][k]) for k in INITIAL_STATE_NAMES])


def true_wind(truth: Mapping) -> TimeTableWind:
    """The true wind of a truth dict (the knot table the truth was simulated with).

    Raises:
        ValueError: the truth was made with a wind that is not a serialised TimeTableWind.
    """
    w = truth["wind"]
    if w.get("kind") != "TimeTableWind" or "t" not in w:
        raise ValueError(f"the truth's wind ({w.get('kind')!r}) was not serialised; use the dataset's recorded inputs")
    cols = [w["wind_x"], w["wind_y"], w.get("wind_z", [0.0] * len(w["t"]))]
    return TimeTableWind.from_table(np.asarray(w["t"], float), np.stack([np.asarray(c, float) for c in cols], axis=1))


def true_effects(truth: Mapping) -> dict:
    """The hidden effects of a truth dict as library effects, ``{label: AbstractEffect}``.

    Raises:
        ValueError: an effect whose class is not in :data:`parasim_jax.EFFECT_LIBRARY`
            (a user-written one: rebuild it from ``truth["effects"]`` yourself).
    """
    from ..model._library import EFFECT_LIBRARY

    by_class = {c.__name__: c for c in EFFECT_LIBRARY.values()}
    out = {}
    for label, entry in truth.get("effects", {}).items():
        cls = by_class.get(entry["class"])
        if cls is None:
            raise ValueError(f"hidden effect {label!r} is a {entry['class']}, which is not in the effect library")
        out[label] = cls(**{k: v for k, v in entry["fields"].items()})
    return out
