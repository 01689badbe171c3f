"""The prediction-error cost of Eqns 20-22."""

from __future__ import annotations

from typing import Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._simulate import OUTPUT_NAMES, Trajectory, simulate
from ..model._atmosphere import AbstractAtmosphere, ISA
from ..model._system import G12, ParachuteSystem
from ..model._wind import AbstractWind
from ..data._flightdata import PAPER_CHANNELS
from ._parameters import ParameterSpace
from ._pool import can_pool, check_pool_slots, pooled_costs



class PEMCost(eqx.Module):
    """``H(theta) = sum_k e(k)^T P e(k)``, ``e(k) = y(k) - y_hat(k; theta)`` (Eqns 20-21).

    Build with :func:`make_pem_cost`. Calling it with a physical parameter vector returns the
    cost; :meth:`normalised` takes the optimiser's normalised vector. A trajectory that fails
    (any non-zero ``Trajectory.status``) costs ``+inf``, so an optimiser treats it as worse
    than anything and it never poisons a batch.

    Attributes:
        system, wind, atmosphere, effects: the model (effects as a ``{label: module}`` dict).
        ts: sample times [s]; ``ts[0]`` is the time of the initial state.
        y: measured outputs, ``(n, k)`` in ``channels`` order.
        weights: the diagonal of P, ``(k,)`` (Eqn 22 times the channel weights).
        space: the estimated parameters; ``fixed``: nominal values of the others.
        pool_slots: how :meth:`NormalisedCost.evaluate_batch` integrates a batch: ``None``
            (default) a work pool with :func:`~parasim_jax.estimate._pool.default_slots`
            lanes per device, an int ``> 0`` that many lanes, ``0`` plain ``jax.vmap``.
    """

    system: ParachuteSystem
    wind: AbstractWind
    atmosphere: AbstractAtmosphere
    effects: dict
    ts: jnp.ndarray
    y: jnp.ndarray
    weights: jnp.ndarray
    space: ParameterSpace = eqx.field(static=True)
    fixed: ParameterSpace | None = eqx.field(static=True)
    channels: tuple = eqx.field(static=True)
    rtol: float = eqx.field(static=True, default=1e-6)
    atol: float = eqx.field(static=True, default=1e-6)
    max_steps: int = eqx.field(static=True, default=8192)
    solver: diffrax.AbstractSolver = diffrax.Tsit5()
    stepsize_controller: diffrax.AbstractStepSizeController | None = None
    dt0: float | None = eqx.field(static=True, default=None)
    pool_slots: int | None = eqx.field(static=True, default=None)

    def predict(self, theta, adjoint: diffrax.AbstractAdjoint | None = None) -> Trajectory:
        """Simulate the model at physical parameters ``theta`` on the data's time grid.

        ``adjoint`` is diffrax's (default ``RecursiveCheckpointAdjoint``, for reverse mode;
        ``diffrax.ForwardMode()`` for ``jax.jvp`` / ``jax.jacfwd``).
        """
        params, y0, effects = self.space.assemble(theta, self.fixed, self.effects)
        return simulate(
            self.system, y0, self.ts, params=params, wind=self.wind, atmosphere=self.atmosphere,
            effects=effects, rtol=self.rtol, atol=self.atol, max_steps=self.max_steps,
            solver=self.solver, stepsize_controller=self.stepsize_controller, dt0=self.dt0,
            adjoint=adjoint if adjoint is not None else diffrax.RecursiveCheckpointAdjoint(),
        )

    def residuals(self, theta) -> jnp.ndarray:
        """``e(k; theta) = y(k) - y_hat(k; theta)``, shape ``(n, k)`` (Eqn 20)."""
        tr = self.predict(theta)
        yhat = jnp.stack([tr[c] for c in self.channels], axis=1)
        return self.y - yhat

    def value_and_status(self, theta):
        tr = self.predict(theta)
        yhat = jnp.stack([tr[c] for c in self.channels], axis=1)
        e = self.y - yhat
        ok = (tr.status == 0) & jnp.all(jnp.isfinite(e))
        e = jnp.where(ok, e, 0.0)  # keep gradients finite on the failing branch
        H = jnp.sum(e * e * self.weights)
        return jnp.where(ok, H, jnp.inf), tr.status

    def __call__(self, theta) -> jnp.ndarray:
        return self.value_and_status(theta)[0]

    @property
    def normalised(self) -> "NormalisedCost":
        """The cost as a function of normalised parameters ``z`` (box ``[0, 1]^p``):
        ``cost.normalised(z)``; its ``evaluate_batch`` is what SPSA calls for a batch."""
        return NormalisedCost(self)

    # -- derivatives ---------------------------------------------------------------------
    def weighted_residuals(self, theta, adjoint: diffrax.AbstractAdjoint | None = None):
        """``r = sqrt(P) e`` flattened to ``(n k,)``, so that ``H = r . r``; and the status.

        A failed simulation gives ``r = +inf`` everywhere (``H = +inf``) with zero
        derivatives, so least-squares solvers reject the step and nothing NaN propagates.
        """
        tr = self.predict(theta, adjoint)
        yhat = jnp.stack([tr[c] for c in self.channels], axis=1)
        e = self.y - yhat
        ok = (tr.status == 0) & jnp.all(jnp.isfinite(e))
        r = (jnp.where(ok, e, 0.0) * jnp.sqrt(self.weights)).ravel()
        return jnp.where(ok, r, jnp.inf), tr.status

    def normalised_residuals(self, z) -> jnp.ndarray:
        """:meth:`weighted_residuals` at normalised ``z``, forward-mode differentiable (for
        least-squares solvers, which build Jacobians with ``jax.linearize``)."""
        return self.weighted_residuals(self.space.from_normalised(z), diffrax.ForwardMode())[0]

    def value_and_gradient(self, theta):
        """``(H, dH/dtheta)`` by reverse-mode autodiff through the solver (checkpointed
        adjoint). ``H = +inf`` with a zero gradient where the simulation fails."""
        return jax.value_and_grad(self)(jnp.asarray(theta, dtype=float))

    def residual_jacobian(self, theta):
        """``(r, dr/dtheta)``: weighted residuals ``(n k,)`` and their Jacobian ``(n k, p)``
        by forward-mode autodiff (``diffrax.ForwardMode``, one tangent per parameter)."""
        theta = jnp.asarray(theta, dtype=float)
        def fn(th):
            r = self.weighted_residuals(th, diffrax.ForwardMode())[0]
            return r, r

        J, r = jax.jacfwd(fn, has_aux=True)(theta)
        return r, J


class NormalisedCost(eqx.Module):
    """``z -> H(space.from_normalised(z))``: a :class:`PEMCost` in the optimiser's units.

    Call it like a function: ``jax.vmap`` and ``jax.grad`` work on it, and ``jax.jit`` of
    either (jit it directly through ``eqx.filter_jit`` or a lambda: as a pytree holding arrays
    it is not hashable). A batch of points is best evaluated by :meth:`evaluate_batch`, which
    SPSA uses.
    """

    cost: PEMCost

    def __call__(self, z) -> jnp.ndarray:
        return self.cost(self.cost.space.from_normalised(z))

    def evaluate_batch(self, z, threshold=None) -> jnp.ndarray:
        """Costs at normalised points ``z`` ``(m, p)``.

        By a work pool of solver lanes (:func:`~parasim_jax.estimate._pool.pooled_costs`:
        the same steps as ``jax.vmap(self)``, the costs equal to rounding, without the
        batch waiting for its slowest simulation), unless ``cost.pool_slots == 0`` or the
        cost cannot be pooled (an effect that modifies the outputs, an implicit solver, a
        controller with jump or step times), when it is ``jax.vmap(self)(z)``.

        Args:
            z: ``(m, p)`` normalised points.
            threshold: optional ``(m,)``. Where the cost exceeds ``threshold_i`` the pool
                may stop early and return any value above ``threshold_i``; NaN or ``inf``
                asks for the exact cost. ``jax.vmap`` always returns the exact cost.
        """
        z = jnp.asarray(z)
        if self.cost.pool_slots == 0 or not can_pool(self.cost):
            return jax.vmap(self)(z)
        theta = jax.vmap(self.cost.space.from_normalised)(z)
        return pooled_costs(self.cost, theta, threshold, slots=self.cost.pool_slots)


def make_pem_cost(
    data,
    space: ParameterSpace,
    *,
    system: ParachuteSystem | None = None,
    atmosphere: AbstractAtmosphere | None = None,
    wind: AbstractWind | None = None,
    effects: dict | None = None,
    channels: Sequence[str] = PAPER_CHANNELS,
    channel_weights: dict[str, float] | None = None,
    fixed: ParameterSpace | None = None,
    rtol: float = 1e-6,
    atol: float = 1e-6,
    max_steps: int = 8192,
    solver: diffrax.AbstractSolver | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    dt0: float | None = None,
    pool_slots: int | None = None,
) -> PEMCost:
    """The PEM cost of a flight-test dataset, with P from the nominal prediction (Eqn 22).

    ``P_ii = w_i / ||y_hat_i(theta_0)||_inf^2`` with ``theta_0 = space.nominal`` and channel
    weights ``w_i`` (default 1): every channel is normalised and non-dimensional.

    Args:
        data: a :class:`~parasim_jax.data.FlightData` (measured channels, wind inputs).
        space: the estimated parameters (e.g. :func:`paper_parameters`).
        system: parachute (default ``G12()``); atmosphere default ``ISA()``.
        wind: wind input (default: the data's recorded wind, ``data.wind()``).
        effects: ``{label: AbstractEffect}`` whose ``label.field`` parameters may be in ``space``.
        channels: measured channels used (default the paper's positions and velocities).
        channel_weights: optional extra weight per channel.
        fixed: nominal values for model factors / initial states not in ``space``.
        rtol, atol, max_steps: the adaptive solver's tolerances and step budget.
        solver, stepsize_controller, dt0: as :func:`simulate` (default adaptive Tsit5);
            e.g. ``diffrax.ConstantStepSize()`` with ``dt0`` gives a cost that is a smooth
            function of the parameters, for finite-difference checks of the derivatives.
        pool_slots: lanes of the work pool that evaluates SPSA's batches (``None``: chosen
            from the batch size; ``0``: plain ``jax.vmap``), see :class:`PEMCost`.

    Raises:
        ValueError: a channel missing from the data or unknown, a bad weight, or a nominal
            prediction that fails (so Eqn 22 cannot be formed).
    """
    channels = tuple(channels)
    unknown = [c for c in channels if c not in OUTPUT_NAMES]
    if unknown:
        raise ValueError(f"unknown output channel(s) {unknown}; choose from {OUTPUT_NAMES}")
    missing = [c for c in channels if c not in data.channels]
    if missing:
        raise ValueError(f"the data has no channel(s) {missing}; it has {sorted(data.channels)}")
    check_pool_slots(pool_slots)
    channel_weights = dict(channel_weights or {})
    bad = {k: v for k, v in channel_weights.items() if k not in channels or not (np.isfinite(v) and v >= 0)}
    if bad:
        raise ValueError(f"channel weights must be >= 0 and name used channels {channels}; bad: {bad}")
    cost = PEMCost(
        system=system if system is not None else G12(),
        wind=wind if wind is not None else data.wind(),
        atmosphere=atmosphere if atmosphere is not None else ISA(),
        effects=dict(effects or {}),
        ts=jnp.asarray(data.t, dtype=float),
        y=jnp.asarray(np.stack([np.asarray(data.channels[c], dtype=float) for c in channels], axis=1)),
        weights=jnp.ones(len(channels)),
        space=space, fixed=fixed, channels=channels, rtol=rtol, atol=atol, max_steps=max_steps,
        solver=solver if solver is not None else diffrax.Tsit5(), stepsize_controller=stepsize_controller, dt0=dt0,
        pool_slots=pool_slots,
    )
    tr = cost.predict(jnp.asarray(space.nominal))
    if int(tr.status) != 0:
        raise ValueError(f"the nominal prediction fails ({tr.message()}); Eqn 22's weights need it")
    inf_norm = np.array([float(jnp.max(jnp.abs(tr[c]))) for c in channels])
    if np.any(inf_norm <= 0):
        raise ValueError(f"nominal prediction is identically zero in {[c for c, n in zip(channels, inf_norm) if n <= 0]}")
    w = np.array([channel_weights.get(c, 1.0) for c in channels]) / inf_norm**2
    return eqx.tree_at(lambda c: c.weights, cost, jnp.asarray(w))
