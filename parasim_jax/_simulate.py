"""Integration of the 12-state model with diffrax, sampled at measurement times."""

from __future__ import annotations

from typing import Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_increasing, is_concrete, library_checks_as_nan
from ._types import Array, ArrayLike, Float, Int
from .model._atmosphere import AbstractAtmosphere, ISA
from .model._dynamics import STATE_NAMES, body_to_ned, mass_matrix_margin, vector_field_jit
from .model._effects import AbstractEffect
from .model._system import ModelParams, ParachuteSystem
from .model._wind import AbstractWind, ConstantWind

OUTPUT_NAMES = ("X", "Y", "Z", "Xdot", "Ydot", "Zdot", "phi", "theta", "psi", "p", "q", "r")
OUTPUT_UNITS = {
    "X": "m", "Y": "m", "Z": "m", "Xdot": "m/s", "Ydot": "m/s", "Zdot": "m/s",
    "phi": "rad", "theta": "rad", "psi": "rad", "p": "rad/s", "q": "rad/s", "r": "rad/s",
}

# Per-trajectory status codes (an int in Trajectory.status).
SUCCESS = 0
MAX_STEPS_REACHED = 1
SOLVER_FAILED = 2
NONFINITE_STATE = 3
ALTITUDE_OUT_OF_RANGE = 4
MASS_MATRIX_NOT_POSITIVE = 5
INVALID_INPUT = 6
STATUS_MESSAGES = {
    SUCCESS: "success",
    MAX_STEPS_REACHED: "the solver reached max_steps before the last time",
    SOLVER_FAILED: "the solver failed (step size underflow or non-finite step)",
    NONFINITE_STATE: "the state became NaN or inf",
    ALTITUDE_OUT_OF_RANGE: "the trajectory left the atmosphere model's altitude range",
    MASS_MATRIX_NOT_POSITIVE: "the mass matrix of Eqns 1-2 is not positive definite for these parameters "
    "(apparent-mass scales too large for the inertia); the trajectory was not integrated",
    INVALID_INPUT: "an input found bad inside a compiled program (a cost function's): the initial state is NaN or "
    "inf or starts outside the atmosphere model's altitude range, or a mass, inertia, area, length or radius of the "
    "system is not finite and > 0; the trajectory was not integrated (its states are NaN)",
}


class Trajectory(eqx.Module):
    """A simulated flight sampled at the requested times.

    Attributes:
        ts: sample times [s], shape ``(n,)``.
        states: the 12 states at ``ts``, shape ``(n, 12)``, order ``STATE_NAMES``.
        outputs: named output channels (``OUTPUT_NAMES``), each ``(n,)``: NED position of B,
            NED ground velocity (Eqn 7), Euler angles and body rates. Effects may change them.
        status: int status code (``STATUS_MESSAGES``); 0 is success. Under ``vmap`` one per
            trajectory, so a failing member never breaks a batch.
        num_steps: accepted + rejected solver steps.

    ``traj["Z"]`` is ``traj.outputs["Z"]``.
    """

    ts: Float[Array, " n"]
    states: Float[Array, "n 12"]
    outputs: dict
    status: Int[Array, ""]
    num_steps: Int[Array, ""]

    def __getitem__(self, name: str) -> Array:
        try:
            return self.outputs[name]
        except KeyError:
            raise KeyError(f"no output channel {name!r}; available: {sorted(self.outputs)}") from None

    @property
    def success(self) -> Array:
        return self.status == SUCCESS

    def message(self) -> str | list[str]:
        """Plain-words status (a list for a batch)."""
        s = np.asarray(self.status)
        if s.ndim == 0:
            return STATUS_MESSAGES[int(s)]
        return [STATUS_MESSAGES[int(v)] for v in s.ravel()]


def output_channels(states: Float[Array, "n 12"]) -> dict:
    """The named output channels of Eqn 7 and the attitude/rate states, from saved states."""
    dcm = jax.vmap(body_to_ned)(states[:, 6], states[:, 7], states[:, 8])
    vel = jnp.einsum("nij,nj->ni", dcm, states[:, 0:3])
    return {
        "X": states[:, 9], "Y": states[:, 10], "Z": states[:, 11],
        "Xdot": vel[:, 0], "Ydot": vel[:, 1], "Zdot": vel[:, 2],
        "phi": states[:, 6], "theta": states[:, 7], "psi": states[:, 8],
        "p": states[:, 3], "q": states[:, 4], "r": states[:, 5],
    }


class _Dynamics(eqx.Module):
    """The vector field as a pytree (so its parameters are traced, not baked in)."""

    system: ParachuteSystem
    params: ModelParams
    wind: AbstractWind
    atmosphere: AbstractAtmosphere
    effects: tuple
    active: Array  # 0.0 freezes the state (used when the mass matrix or an input is invalid)

    def __call__(self, t, y, args):
        dy = vector_field_jit(t, y, self.system, self.params, self.wind, self.atmosphere, self.effects)
        return jnp.where(self.active > 0, dy, jnp.zeros_like(dy))  # exactly dy when active


@eqx.filter_jit
def _solve(system, y0, ts, t0, params, wind, atmosphere, effects, solver, controller, adjoint, max_steps, dt0):
    """The compiled solve. It holds no host callback (so JAX's persistent cache can keep it):
    :func:`simulate` checked its inputs before, and a bad traced input that reaches it (from
    a cost function, which does not raise on traced values) gives status ``INVALID_INPUT``.
    ``t0=None``: the first sample time (taken here, not by an eager op per call)."""
    t0 = ts[0] if t0 is None else t0
    inputs_ok = system.valid() & jnp.all(jnp.isfinite(y0))
    inputs_ok = inputs_ok & atmosphere.in_range(jnp.where(inputs_ok, atmosphere.altitude(y0[11]), 0.0))
    y0_run = jnp.where(inputs_ok, y0, jnp.zeros_like(y0))  # a finite state to freeze
    rho0 = atmosphere.density(atmosphere.altitude(y0_run[11]))
    margin_ok = mass_matrix_margin(system, params, rho0) > 0
    active = jnp.where(margin_ok & inputs_ok, 1.0, 0.0).astype(y0.dtype)
    dyn = _Dynamics(system, params, wind, atmosphere, tuple(effects), active)
    with library_checks_as_nan():  # diffrax's checks of ts and dt0 repeat simulate's
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(dyn), solver, t0=t0, t1=ts[-1], dt0=dt0, y0=y0_run,
            saveat=diffrax.SaveAt(ts=ts), stepsize_controller=controller, adjoint=adjoint,
            max_steps=max_steps, throw=False,
        )
    states = jnp.where(inputs_ok, sol.ys, jnp.nan)
    finite = jnp.all(jnp.isfinite(states))
    altitudes = atmosphere.altitude(states[:, 11])
    in_range = jnp.all(atmosphere.in_range(jnp.where(jnp.isfinite(altitudes), altitudes, 0.0)))
    status = jnp.where(
        ~inputs_ok, INVALID_INPUT,
        jnp.where(~margin_ok, MASS_MATRIX_NOT_POSITIVE,
        jnp.where(sol.result == diffrax.RESULTS.max_steps_reached, MAX_STEPS_REACHED,
        jnp.where(sol.result != diffrax.RESULTS.successful, SOLVER_FAILED,
        jnp.where(~finite, NONFINITE_STATE,
        jnp.where(~in_range, ALTITUDE_OUT_OF_RANGE, SUCCESS))))),
    ).astype(jnp.int32)
    outputs = output_channels(states)
    for eff in effects:
        outputs = eff.modify_outputs(ts, states, outputs)
    num_steps = sol.stats["num_steps"]
    return Trajectory(ts=ts, states=states, outputs=outputs, status=status, num_steps=num_steps)


def step_size_controller(solver, stepsize_controller, rtol, atol):
    """The controller :func:`simulate` uses: the one given, else ``PIDController(rtol, atol)``
    for an adaptive solver and constant steps for the others."""
    if stepsize_controller is not None:
        return stepsize_controller
    if isinstance(solver, diffrax.AbstractAdaptiveSolver):
        return diffrax.PIDController(rtol=rtol, atol=atol)
    return diffrax.ConstantStepSize()


def _check_inputs(y0, ts, t0, atmosphere, raise_traced=True):
    """Shape checks; value checks of concrete inputs (``ValueError``); with ``raise_traced``,
    ``eqx.error_if`` on traced ones (in the caller's program)."""
    if jnp.shape(y0) != (12,):
        raise ValueError(f"y0 must have shape (12,) = [u, v, w, p, q, r, phi, theta, psi, X, Y, Z], got {jnp.shape(y0)}")
    if jnp.ndim(ts) != 1 or jnp.shape(ts)[0] < 1:
        raise ValueError(f"ts must be a 1-D array of at least one sample time, got shape {jnp.shape(ts)}")
    if raise_traced or is_concrete(ts):
        ts = check_increasing("ts (sample times)", ts)
    if is_concrete((y0, atmosphere.datum_altitude)):
        y = np.asarray(y0)
        bad = np.flatnonzero(~np.isfinite(y))
        if bad.size:
            raise ValueError(f"y0 has a non-finite value in {', '.join(f'{STATE_NAMES[i]}={y[i]}' for i in bad)}")
        h0 = float(np.asarray(atmosphere.datum_altitude)) - float(y[11])
        if not (atmosphere.h_min <= h0 <= atmosphere.h_max):
            raise ValueError(
                f"initial altitude {h0:.1f} m (Z0 = {y[11]:.1f} m) is outside the atmosphere model's range "
                f"[{atmosphere.h_min:.0f}, {atmosphere.h_max:.0f}] m"
            )
    elif raise_traced:
        y0 = eqx.error_if(y0, ~jnp.all(jnp.isfinite(y0)), "y0 (initial state) contains NaN or inf")
        h0 = atmosphere.altitude(y0[11])
        y0 = eqx.error_if(y0, ~atmosphere.in_range(h0), "initial altitude is outside the atmosphere model's range")
    if t0 is not None:
        if is_concrete(t0) and is_concrete(ts):
            if float(t0) > float(np.asarray(ts)[0]):
                raise ValueError(f"t0 = {float(t0)} s is after the first sample time ts[0] = {float(np.asarray(ts)[0])} s")
        elif raise_traced:
            ts = eqx.error_if(ts, jnp.asarray(t0) > ts[0], "t0 is after the first sample time ts[0]")
    return y0, ts


def simulate(
    system: ParachuteSystem,
    y0: ArrayLike,
    ts: ArrayLike,
    *,
    params: ModelParams = ModelParams(),
    wind: AbstractWind = ConstantWind(),
    atmosphere: AbstractAtmosphere = ISA(),
    effects: Sequence[AbstractEffect] = (),
    t0: ArrayLike | None = None,
    solver: diffrax.AbstractSolver = diffrax.Tsit5(),
    rtol: float = 1e-6,
    atol: float = 1e-6,
    max_steps: int = 8192,
    dt0: float | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    adjoint: diffrax.AbstractAdjoint = diffrax.RecursiveCheckpointAdjoint(),
) -> Trajectory:
    """Simulate a parachute flight and sample it at the measurement times ``ts``.

    Compiled once per shape and configuration (``eqx.filter_jit``); vmappable over any
    array argument (parameters, initial states, wind tables). Failures are reported per
    trajectory in ``Trajectory.status`` and never raise inside a batch.

    Args:
        system: the parachute, e.g. :func:`G12`.
        y0: initial state at ``t0``, ``[u, v, w, p, q, r, phi, theta, psi, X, Y, Z]``
            (m/s, rad/s, rad, m; NED, Z down so altitude = datum - Z).
        ts: strictly increasing sample times [s].
        params: model modification factors theta_1..theta_7 (Eqns 16-18).
        wind: NED wind input (:class:`ConstantWind`, :class:`TimeTableWind`,
            :class:`AltitudeTableWind` or your own :class:`AbstractWind`).
        atmosphere: density model (default ISA at sea-level datum).
        effects: extra physics modules (:class:`AbstractEffect`).
        t0: initial time (default ``ts[0]``).
        solver: a diffrax solver (default adaptive ``Tsit5``).
        rtol, atol: tolerances of the default PID step-size controller.
        max_steps: solver step budget; beyond it the status is ``MAX_STEPS_REACHED``.
        dt0: initial (or fixed) step [s]. ``None``: the step controller's own start; with
            diffrax 0.7 that is 0.01 s, since ``diffeqsolve`` wraps the term and
            ``PIDController`` runs its automatic initial-step selection only on a bare
            ``ODETerm`` (``benchmarks/_numba_reference.py`` takes the same first step).
        stepsize_controller: a diffrax controller to use instead of
            ``PIDController(rtol, atol)``, e.g. ``diffrax.ConstantStepSize()`` with ``dt0``
            for fixed steps. Solvers without an error estimate default to constant steps.
        adjoint: diffrax adjoint for reverse-mode derivatives; use
            ``diffrax.ForwardMode()`` with ``jax.jacfwd``.

    Returns:
        :class:`Trajectory`.

    Raises:
        ValueError: wrong shapes, a non-increasing time grid, NaN in ``y0``, an initial
            altitude outside the atmosphere model, ``t0 > ts[0]``, a bad system value, a
            ``dt0`` that is not > 0 (concrete inputs, checked in Python before the compiled
            solve, which itself holds no host callback and so is kept by the persistent
            compilation cache). For traced inputs (``simulate`` inside your ``jit`` or
            ``vmap``) the same checks raise at run time through ``eqx.error_if``, whose host
            callbacks keep *your* program out of that cache.
    """
    return _simulate(system, y0, ts, params=params, wind=wind, atmosphere=atmosphere, effects=effects, t0=t0,
                     solver=solver, rtol=rtol, atol=atol, max_steps=max_steps, dt0=dt0,
                     stepsize_controller=stepsize_controller, adjoint=adjoint, raise_traced=True)


def _simulate(system, y0, ts, *, params, wind, atmosphere, effects, t0, solver, rtol, atol, max_steps, dt0,
              stepsize_controller, adjoint, raise_traced):
    """:func:`simulate`; ``raise_traced=False`` (the cost functions, whose fixed inputs were
    checked when the cost was built) adds no ``eqx.error_if`` for traced values: a bad one
    gives status ``INVALID_INPUT`` (or another non-zero status), never a host callback."""
    y0 = jnp.asarray(y0, dtype=float)
    ts = jnp.asarray(ts, dtype=float)
    if not isinstance(system, ParachuteSystem):
        raise ValueError(f"system must be a ParachuteSystem (e.g. G12()), got {type(system).__name__}")
    for eff in effects:
        if not isinstance(eff, AbstractEffect):
            raise ValueError(f"every effect must be an AbstractEffect, got {type(eff).__name__}")
    if raise_traced or is_concrete(system):
        system = system.checked()  # concrete: ValueError now; traced: error_if in the caller's program
    y0, ts = _check_inputs(y0, ts, t0, atmosphere, raise_traced)
    t0 = None if t0 is None else jnp.asarray(t0, dtype=ts.dtype)
    controller = step_size_controller(solver, stepsize_controller, rtol, atol)
    if isinstance(controller, diffrax.ConstantStepSize) and dt0 is None:
        raise ValueError(f"constant steps (solver {type(solver).__name__}) need a step: give dt0 [s]")
    if dt0 is not None and is_concrete(dt0) and not (np.isfinite(float(dt0)) and float(dt0) > 0):
        raise ValueError(f"dt0 must be finite and > 0 [s], got {float(dt0)}")
    return _solve(system, y0, ts, t0, params, wind, atmosphere, tuple(effects), solver, controller, adjoint, max_steps, dt0)
