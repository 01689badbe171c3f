"""A work pool of solver lanes for a batch of PEM cost evaluations.

``jax.vmap`` of an adaptive ``diffeqsolve`` runs every simulation of a batch in lock step
until the one with the most steps ends: on the CPU each step costs about the same for a lane
that has already finished as for one still integrating. SPSA's batches are lopsided (with the
paper's gains the points sit at box corners where a few simulations need five times the
median number of steps), so most of a vmapped batch's work is spent on finished lanes.

:func:`pooled_costs` instead runs a fixed number of *slots* (lanes), each integrating one
simulation at a time; a slot whose simulation ends takes the next one from the batch. It
steps the same diffrax solver with the same diffrax step-size controller as
:func:`~parasim_jax.simulate` (``solver.step``, ``controller.adapt_step_size``, the same
first step, the same clipping to the last sample and the same dense-output interpolation at
the sample times), so each simulation takes exactly the steps of ``diffeqsolve`` and the
costs agree with ``jax.vmap(cost)`` to rounding (the squared residuals are summed in another
order). As between two compilations of ``diffeqsolve`` itself, rounding can tip one step's
acceptance at a sensitive point, and that simulation then agrees to the solver's tolerance
(seen at a few of the 12,000 points of the paper-gain study, at about 1e-7). The cost is accumulated sample by sample, so nothing of size ``(samples, 12)`` is
stored per simulation.

With a ``threshold`` per point the pool stops a simulation as soon as its partial cost (a
sum of non-negative terms) exceeds the threshold: SPSA's blocking evaluation only asks
whether a candidate is worse than the current iterate, and most rejected candidates are
known to be worse long before the end of the flight.

Only costs whose effects leave the predicted outputs alone (``modify_outputs`` not
overridden: a sample's residual depends on that sample's state alone), with an explicit
solver (diffeqsolve sets an implicit one's root-finder tolerances, the pool does not) and a
plain PID controller (no jump or step times) can be pooled; :func:`can_pool` tells, and callers fall back to
``jax.vmap``.
"""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from .._parallel import fused_loops
from .._simulate import output_channels, step_size_controller
from ..model._dynamics import mass_matrix_margin, vector_field_jit
from ..model._effects import AbstractEffect

try:  # diffrax's own wrapper (private): with it the pool's steps are diffeqsolve's exactly
    from diffrax._term import WrapTerm as _WrapTerm
except ImportError:  # pragma: no cover - another diffrax: the costs then agree to the tolerance
    _WrapTerm = None

__all__ = ["can_pool", "check_pool_slots", "default_slots", "pooled_costs"]


def can_pool(cost) -> bool:
    """Whether :func:`pooled_costs` can evaluate ``cost`` (a :class:`PEMCost`)."""
    if any(type(eff).modify_outputs is not AbstractEffect.modify_outputs for eff in cost.effects.values()):
        return False  # an output model may need the whole trajectory (e.g. a sensor lag)
    if isinstance(cost.solver, diffrax.AbstractImplicitSolver):
        return False
    # a plain PID controller never jumps (diffrax wraps one given step_ts / jump_ts in a
    # ClipStepSizeController, which is not pooled)
    return type(_controller(cost)) is diffrax.PIDController


def default_slots(n: int, backend: str | None = None, fused: bool | None = None) -> int:
    """Slots for a batch of ``n`` simulations on one device.

    On a CPU whose XLA compiles the pool's loop into one function (:func:`fused_loops`,
    parasim_jax's default), 2: a lane then costs about 3 us a step and the loop's fixed cost
    is small, so a third lane adds more work than it saves in waiting for the longest
    simulation. Measured on the bundled flight (the paper's 40 x 100 study, 40 simulations
    per core per iteration, warm): 9.0-10.5 s with 2 slots, 9.8-10.4 s with 3, 10.6 with
    4, 12.3-13.4 with 8 and 14-15 with 1; the calibrated study 7.0-7.7, 6.7-6.8 and 7.1-7.3 s
    with 2, 3 and 8 slots.

    On a CPU that runs the loop kernel by kernel (``PARASIM_JAX_CPU_FUSED_LOOPS=0``), a fifth
    of the batch, 2 to 8: every lane costs about 6 us a step on top of the loop's fixed
    20 us, while the longest simulation bounds the loop from below.

    On an accelerator, where lanes cost next to nothing and every loop iteration pays for its
    kernel launches, all ``n`` (the pool then saves only the early stops; not measured here,
    as no GPU was available).

    ``backend`` defaults to JAX's, ``fused`` to :func:`fused_loops` of this process.
    """
    backend = jax.default_backend() if backend is None else backend
    if backend != "cpu":
        return int(max(1, n))
    if fused_loops() if fused is None else fused:
        return int(max(1, min(n, 2)))
    return int(max(1, min(n, 8, max(2, -(-n // 5)))))


def _controller(cost):
    return step_size_controller(cost.solver, cost.stepsize_controller, cost.rtol, cost.atol)


def check_pool_slots(pool_slots) -> None:
    """Raise ``ValueError`` unless ``pool_slots`` is ``None`` or an int ``>= 0``."""
    if pool_slots is not None and (isinstance(pool_slots, bool) or not isinstance(pool_slots, (int, np.integer))
                                   or pool_slots < 0):
        raise ValueError(f"pool_slots must be None or an int >= 0 (0: plain vmap), got {pool_slots!r}")


def pooled_costs(cost, theta, threshold=None, *, slots: int | None = None, return_steps: bool = False):
    """PEM costs ``H(theta_i)`` of a batch of physical parameter vectors by a work pool.

    Args:
        cost: a :class:`PEMCost` with ``can_pool(cost)``.
        theta: physical parameter vectors ``(n, p)``.
        threshold: optional ``(n,)``; where ``H(theta_i) > threshold_i`` the result is some
            value greater than ``threshold_i`` (a partial sum), not necessarily ``H``.
            NaN or ``+inf`` asks for the exact cost.
        slots: simulations integrated side by side (default :func:`default_slots`).
        return_steps: also return each simulation's solver steps (accepted and rejected,
            as ``Trajectory.num_steps``; up to the early stop where one was made).

    Returns:
        ``(n,)`` costs; ``+inf`` wherever ``cost(theta_i)`` is ``+inf`` (a failed or
        non-finite simulation, an invalid mass matrix, an altitude outside the atmosphere).
        With ``return_steps``, ``(costs, steps)``.
    """
    theta = jnp.asarray(theta)
    n = theta.shape[0]
    w = default_slots(n) if slots is None else int(min(max(1, slots), n))
    if n == 0:
        empty = jnp.zeros((0,), theta.dtype)
        return (empty, jnp.zeros((0,), jnp.int32)) if return_steps else empty
    thr = jnp.full((n,), jnp.inf, theta.dtype) if threshold is None else jnp.asarray(threshold, theta.dtype)
    thr = jnp.where(jnp.isnan(thr), jnp.inf, thr)

    # No eqx.error_if here (a host callback keeps a program out of the persistent compilation
    # cache): the cost checked its system when it was built, and a traced system or initial
    # state that is bad makes the simulation fail (cost +inf), as in PEMCost.predict.
    system, wind, atm = cost.system, cost.wind, cost.atmosphere
    system_ok = system.valid()
    ts, y_meas, weights, channels = cost.ts, cost.y, cost.weights, cost.channels
    mask = cost.mask  # (n, k): 0 where a sample is missing (multi-rate data), so it adds nothing
    n_ts = ts.shape[0]
    t0, t1 = ts[0], ts[-1]
    t1_clip_floor = t1
    for _ in range(100):  # diffrax's end clipping: within ~100 ULP of t1 a step ends at t1
        t1_clip_floor = jnp.nextafter(t1_clip_floor, -jnp.inf)
    solver, controller = cost.solver, _controller(cost)
    term = diffrax.ODETerm(lambda t, y, args: vector_field_jit(t, y, system, args[0], wind, atm, args[1]))
    # diffeqsolve wraps every term for the direction of time (here +1); so does the pool, so
    # that both take the same steps (the wrapper changes e.g. the automatic first step)
    term = _WrapTerm(term, jnp.asarray(1)) if _WrapTerm is not None else term
    error_order = solver.error_order(term)

    def initial(th, threshold_i):
        """A simulation's state before its first step (as ``diffeqsolve`` sets it up)."""
        params, y0, effects = cost.space.assemble(th, cost.fixed, cost.effects)
        margin = mass_matrix_margin(system, params, atm.density(atm.altitude(y0[11])))
        args = (params, effects)
        tnext, cstate = controller.init(term, t0, t1, y0, cost.dt0, args, solver.func, error_order)
        tnext = jnp.minimum(tnext, t1)
        return margin, dict(
            args=args, tprev=t0, tnext=tnext, y=y0, sstate=solver.init(term, t0, tnext, y0, args), cstate=cstate,
            j=jnp.zeros((), jnp.int32), acc=jnp.zeros((), theta.dtype),
            ok=(margin > 0) & system_ok & jnp.all(jnp.isfinite(y0)), thr=threshold_i,
            steps=jnp.zeros((), jnp.int32),
        )

    margin, queued = jax.vmap(initial)(theta, thr)
    # Longest first: the simulations are queued by their mass-matrix margin, smallest first.
    # A small margin (apparent mass close to cancelling the physical mass) makes the ODE stiff:
    # on SPSA's points of the bundled flight the margin's rank correlation with the step
    # count is -0.76, and a long simulation started last would hold up the whole batch.
    queue = jnp.argsort(margin)
    queued = jax.tree.map(lambda a: a[queue], queued)

    def sample_cost(j, y):
        out = output_channels(y[None])
        m = mask[j]
        e = m * jnp.where(m > 0, y_meas[j] - jnp.stack([out[c][0] for c in channels]), 0.0)
        h = atm.altitude(y[11])
        ok = jnp.all(jnp.isfinite(e)) & atm.in_range(jnp.where(jnp.isfinite(h), h, 0.0))
        return jnp.sum(e * e * weights), ok

    def start(q):
        """A slot's state at the start of the ``q``-th simulation of the queue (``q >= n``:
        an idle slot)."""
        return dict(jax.tree.map(lambda a: a[jnp.minimum(q, n - 1)], queued), q=q)

    def step(s):
        """One diffrax step of a slot, then the samples it passed (as ``diffeqsolve``)."""
        y1, y_error, dense, sstate, sresult = solver.step(term, s["tprev"], s["tnext"], s["y"], s["args"],
                                                          s["sstate"], False)
        y_error = jax.tree.map(lambda x: jnp.where(jnp.isnan(x), jnp.inf, x), y_error)
        keep, tprev, tnext, made_jump, cstate, cresult = controller.adapt_step_size(
            s["tprev"], s["tnext"], s["y"], y1, s["args"], y_error, error_order, s["cstate"])
        if made_jump is not False:  # pragma: no cover - can_pool excludes jump times
            raise NotImplementedError("pooled_costs: the step-size controller makes jumps")
        tprev = jnp.minimum(tprev, t1)
        tnext = jnp.where(tnext > t1_clip_floor, jnp.where(keep, t1, tprev + 0.5 * (t1 - tprev)), tnext)
        interp = solver.interpolation_cls(t0=s["tprev"], t1=s["tnext"], **dense)

        def save_cond(c):
            j, _, _ = c
            return keep & (j < n_ts) & (ts[jnp.minimum(j, n_ts - 1)] <= s["tnext"])

        def save_body(c):
            j, acc, ok = c
            h, ok_j = sample_cost(j, interp.evaluate(ts[j]))
            return j + 1, acc + h, ok & ok_j

        j, acc, ok = jax.lax.while_loop(save_cond, save_body, (s["j"], s["acc"], s["ok"]))
        solver_ok = (sresult == diffrax.RESULTS.successful) & (cresult == diffrax.RESULTS.successful)
        ok = ok & (solver_ok | ~keep) & jnp.all(jnp.isfinite(jnp.where(keep, y1, s["y"])))
        keep_ = lambda a, b: jnp.where(keep, a, b)
        return dict(
            s, tprev=tprev, tnext=tnext, y=keep_(y1, s["y"]), sstate=jax.tree.map(keep_, sstate, s["sstate"]),
            cstate=cstate, j=j, acc=acc, ok=ok, steps=s["steps"] + 1,
        )

    def body(carry):
        slots_, next_q, out, steps = carry
        slots_ = jax.vmap(step)(slots_)
        failed = ~slots_["ok"] | ((slots_["steps"] >= cost.max_steps) & (slots_["j"] < n_ts))
        done = (slots_["q"] < n) & (failed | (slots_["j"] >= n_ts) | (slots_["acc"] > slots_["thr"]))

        def finish(c):
            """Record the finished simulations and give their slots the next ones."""
            slots_, next_q, out, steps = c
            where = jnp.where(done, slots_["q"], n)  # n: out of range, dropped
            out = out.at[where].set(jnp.where(failed, jnp.inf, slots_["acc"]), mode="drop")
            steps = steps.at[where].set(slots_["steps"], mode="drop")
            fresh = jax.vmap(start)(jnp.where(done, next_q + jnp.cumsum(done) - 1, n))
            pick = lambda a, b: jnp.where(done.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
            return jax.tree.map(pick, fresh, slots_), next_q + jnp.sum(done), out, steps

        return jax.lax.cond(jnp.any(done), finish, lambda c: c, (slots_, next_q, out, steps))

    slots0 = jax.vmap(start)(jnp.arange(w))
    carry = (slots0, jnp.asarray(w, slots0["q"].dtype), jnp.full((n,), jnp.inf, theta.dtype),
             jnp.zeros((n,), jnp.int32))
    _, _, out, steps = jax.lax.while_loop(lambda c: jnp.any(c[0]["q"] < n), body, carry)
    # back from queue order to the caller's
    out, steps = out.at[queue].set(out), steps.at[queue].set(steps)
    return (out, steps) if return_steps else out
