"""A campaign of drops fitted jointly: shared aerodynamics, per-flight initial states.

One flight rarely pins down the pitching-moment and apparent-mass factors (theta_3..theta_7):
their standard errors are a large fraction of their ranges. Many drops of the same canopy,
released at different attitudes and rates in different winds, share those factors while each
has its own initial state (and, optionally, its own wind error). :func:`fit_campaign` fits
them all at once by Levenberg-Marquardt on the joint cost ``sum_f H_f(shared, local_f)``.

The joint normal equations have the block-arrow structure of bundle adjustment: the shared
block couples every flight, each flight's local block only itself. Per flight ``f`` (with
``J_s``, ``J_l`` the Jacobians of its weighted residuals ``r_f`` with respect to the shared and
its local normalised parameters)::

    A_f = J_s^T J_s,  B_f = J_s^T J_l,  C_f = J_l^T J_l,  g_f = (J_s^T r_f, J_l^T r_f)

and the damped step solves, with the local blocks eliminated (Schur complement)::

    S = sum_f A~_f - sum_f B_f C~_f^-1 B_f^T,   S ds = -(g_s - sum_f B_f C~_f^-1 g_l,f)
    dl_f = -C~_f^-1 (g_l,f + B_f^T ds)

so the work is linear in the number of flights: each flight's simulation and Jacobian (one
forward-mode pass with ``p_shared + p_local`` tangents), its small solves, and one sum over
flights. The flights are split over devices with ``jax.shard_map`` on a one-axis mesh
(``"flight"``); the sums become one all-reduce. On one process the mesh is
``jax.local_devices()`` (on a CPU, one device per core, see :mod:`parasim_jax._parallel`);
under ``jax.distributed`` it is ``jax.devices()``, every process running the same host loop on
the same replicated scalars (docs: "Fit a campaign of drops").

At the optimum the Gauss-Newton covariance ``s^2 (J^T J)^-1`` has the shared block
``s^2 S_0^-1`` (``S_0`` the undamped Schur complement) and the local blocks
``s^2 (C_f^-1 + C_f^-1 B_f^T S_0^-1 B_f C_f^-1)``, with ``s^2`` the reduced chi-squared over
all flights; these are the (white-residual) standard errors reported.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from .._interrupt import Interrupted
from ..data._flightdata import PAPER_CHANNELS
from ..model._names import INITIAL_STATE_NAMES, MODEL_PARAMETER_NAMES
from ._cost import PEMCost, make_pem_cost
from ._parameters import ParameterSpace, paper_parameters

__all__ = ["Campaign", "CampaignResult", "fit_campaign", "make_campaign"]

_AXIS = "flight"


class Campaign(eqx.Module):
    """Flights stacked for a joint fit (build with :func:`make_campaign`).

    Attributes:
        costs: the flights' :class:`~parasim_jax.PEMCost` array leaves stacked along a leading
            flight axis (``n_flights`` plus any padding to a multiple of the device count).
        static: the costs' static part (one for all flights).
        shared: the shared parameters (one box for all flights).
        local_names: the per-flight parameters, in order.
        local_lower, local_upper, local_nominal: ``(n_total, p_local)`` per-flight boxes and
            nominal values (for the initial states, the first measured sample).
        real: ``(n_total,)`` 1 for a flight, 0 for padding.
        names: the flights' names.
        n_present: present residual entries of each flight.
    """

    costs: PEMCost
    local_lower: jnp.ndarray
    local_upper: jnp.ndarray
    local_nominal: jnp.ndarray
    real: jnp.ndarray
    static: PEMCost = eqx.field(static=True)
    shared: ParameterSpace = eqx.field(static=True)
    local_names: tuple = eqx.field(static=True)
    names: tuple = eqx.field(static=True)
    n_present: tuple = eqx.field(static=True)

    @property
    def n_flights(self) -> int:
        return len(self.names)

    @property
    def p_shared(self) -> int:
        return len(self.shared)

    @property
    def p_local(self) -> int:
        return len(self.local_names)

    def flight_cost(self, f: int) -> PEMCost:
        """Flight ``f``'s own :class:`~parasim_jax.PEMCost` (its parameters: shared, then local)."""
        dyn = jax.tree.map(lambda a: a[f], self.costs)
        return eqx.combine(dyn, self.static)

    def theta(self, z_shared, z_local):
        """Physical ``(theta_shared (p_s,), theta_local (n_flights, p_l))`` from normalised."""
        ts = self.shared.from_normalised(z_shared)
        lo, hi = np.asarray(self.local_lower)[: self.n_flights], np.asarray(self.local_upper)[: self.n_flights]
        return np.asarray(ts), lo + np.asarray(z_local) * (hi - lo)


def _as_list(x, n, what):
    if isinstance(x, (list, tuple)):
        if len(x) != n:
            raise ValueError(f"make_campaign: {what} has {len(x)} entries for {n} flights")
        return list(x)
    return [x] * n


def make_campaign(
    flights: Sequence,
    *,
    shared: Sequence[str] = MODEL_PARAMETER_NAMES,
    local: Sequence[str] = INITIAL_STATE_NAMES,
    effects: dict | None = None,
    system=None,
    atmosphere=None,
    channels: Sequence[str] = PAPER_CHANNELS,
    weights="noise",
    space_fn=paper_parameters,
    devices=None,
    rtol: float = 1e-6,
    atol: float = 1e-6,
    max_steps: int = 8192,
) -> Campaign:
    """Stack flights into a :class:`Campaign` for :func:`fit_campaign`.

    Args:
        flights: :class:`~parasim_jax.FlightData`, each with the same number of samples and
            the same channels (so that one compiled program serves all; trim them with
            ``FlightData.subset`` if needed).
        shared: parameters common to all flights (default the seven model factors
            ``cd_offset .. a55_scale``); one box, taken from the first flight's space.
        local: parameters each flight has its own (default the 12 initial states). Effect
            parameters (``label.field``) may be listed in either.
        effects: ``{label: AbstractEffect}`` in every flight's model (e.g. a ``WindBias`` whose
            ``wind.east`` / ``wind.north`` are local: a wind error per flight).
        system, atmosphere: one for all flights or a sequence with one per flight (defaults
            as :func:`~parasim_jax.make_pem_cost`).
        channels, weights: as :func:`~parasim_jax.make_pem_cost`; ``weights="noise"`` (default)
            makes the cost chi-squared, so the reduced chi-squared is the misfit in units of
            the noise and the standard errors mean what they say.
        space_fn: ``space_fn(flight) -> ParameterSpace`` holding every ``shared`` and ``local``
            name, with the flight's boxes (default :func:`~parasim_jax.paper_parameters`,
            extended with the effects' parameters).
        devices: devices to split the flights over (default ``jax.devices()``: every local
            device, and every process's under ``jax.distributed``).
        rtol, atol, max_steps: the solver's tolerances and step budget.

    Raises:
        ValueError: no flights, a name in both ``shared`` and ``local`` or in neither space,
            flights whose samples, channels or wind tables differ in shape (the flight is
            named), or a flight whose model fails to simulate at its nominal parameters.
    """
    flights = list(flights)
    if not flights:
        raise ValueError("make_campaign needs at least one flight")
    shared, local = tuple(shared), tuple(local)
    both = sorted(set(shared) & set(local))
    if both:
        raise ValueError(f"make_campaign: {both} listed as both shared and local")
    if not local:
        raise ValueError("make_campaign: local is empty; a single-flight fit is ps.fit on the flight's cost")
    effects = dict(effects or {})
    n = len(flights)
    systems = _as_list(system, n, "system")
    atmospheres = _as_list(atmosphere, n, "atmosphere")
    names = tuple(str(getattr(fl, "name", f"flight {i}")) for i, fl in enumerate(flights))

    template = None
    dyns, lows, highs, noms, present = [], [], [], [], []
    first_def = first_shapes = None
    for i, fl in enumerate(flights):
        space = space_fn(fl)
        if effects:
            space = space.with_effects(effects)
        missing = [nm for nm in shared + local if nm not in space.names]
        if missing:
            raise ValueError(f"make_campaign: flight {i} ({names[i]}): parameters {missing} are not in its space "
                             f"{space.names}")
        order = space.select(shared + local)
        if template is None:
            template = order
        lows.append(order.lower[len(shared):])
        highs.append(order.upper[len(shared):])
        noms.append(order.nominal[len(shared):])
        cost = make_pem_cost(fl, order, system=systems[i], atmosphere=atmospheres[i], effects=effects,
                             channels=channels, weights=weights, rtol=rtol, atol=atol, max_steps=max_steps,
                             pool_slots=0)
        # every flight's cost is assembled by the first flight's space: assemble uses names only
        cost = dataclasses.replace(cost, space=template)
        h0 = float(cost(jnp.asarray(order.nominal)))
        if not math.isfinite(h0):
            raise ValueError(f"make_campaign: flight {i} ({names[i]}) does not simulate at its nominal parameters "
                             f"(cost {h0})")
        dyn, static = eqx.partition(cost, eqx.is_array)
        leaves, tdef = jax.tree.flatten(dyn)
        shapes = [np.shape(x) for x in leaves]
        if first_def is None:
            first_def, first_shapes, first_static = tdef, shapes, static
        elif tdef != first_def or static != first_static:
            raise ValueError(f"make_campaign: flight {i} ({names[i]}) has a different model structure from flight 0 "
                             f"({names[0]}): same channels, effects, wind and atmosphere types are needed")
        elif shapes != first_shapes:
            bad = [(a, b) for a, b in zip(shapes, first_shapes) if a != b][0]
            raise ValueError(f"make_campaign: flight {i} ({names[i]}) has arrays of shape {bad[0]} where flight 0 "
                             f"({names[0]}) has {bad[1]}: every flight needs the same number of samples "
                             f"({len(flights[0])} in flight 0, {len(fl)} here); trim with FlightData.subset")
        dyns.append(dyn)
        present.append(int(np.asarray(cost.mask).sum()))

    devs = list(devices) if devices is not None else jax.devices()
    pad = (-n) % len(devs)
    dyns += [dyns[-1]] * pad
    lows += [lows[-1]] * pad
    highs += [highs[-1]] * pad
    noms += [noms[-1]] * pad
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *dyns)
    return Campaign(
        costs=stacked, local_lower=jnp.asarray(np.stack(lows)), local_upper=jnp.asarray(np.stack(highs)),
        local_nominal=jnp.asarray(np.stack(noms)),
        real=jnp.asarray(np.r_[np.ones(n), np.zeros(pad)]), static=first_static,
        shared=template.select(shared), local_names=local, names=names, n_present=tuple(present),
    )


# -- the per-flight pieces, mapped over flights -----------------------------------------


def _residuals(dyn, static, lo_s, span_s, lo_l, span_l, z):
    p_s = lo_s.shape[0]
    theta = jnp.concatenate([lo_s + z[:p_s] * span_s, lo_l + z[p_s:] * span_l])
    cost = eqx.combine(dyn, static)
    return cost.weighted_residuals(theta, diffrax.ForwardMode())[0]


def _pieces_one(dyn, static, lo_s, span_s, lo_l, hi_l, real, z_s, z_l):
    """One flight's ``(H_f, A_f, B_f, C_f, g_s,f, g_l,f)`` at ``(z_s, z_l)`` (normalised)."""
    p_s = z_s.shape[0]
    span_l = hi_l - lo_l
    z = jnp.concatenate([z_s, z_l])

    def fn(zz):
        r = _residuals(dyn, static, lo_s, span_s, lo_l, span_l, zz)
        return r, r

    J, r = jax.jacfwd(fn, has_aux=True)(z)
    ok = jnp.all(jnp.isfinite(r)) & (real > 0)
    r = jnp.where(ok, r, 0.0)
    J = jnp.where(ok, J, 0.0)
    Js, Jl = J[:, :p_s], J[:, p_s:]
    H = jnp.where(ok | (real == 0), jnp.sum(r * r), jnp.inf)
    return H, Js.T @ Js, Js.T @ Jl, Jl.T @ Jl, Js.T @ r, Jl.T @ r


def _cost_one(dyn, static, lo_s, span_s, lo_l, hi_l, real, z_s, z_l):
    r = _residuals(dyn, static, lo_s, span_s, lo_l, hi_l - lo_l, jnp.concatenate([z_s, z_l]))
    H = jnp.sum(jnp.where(jnp.isfinite(r), r * r, jnp.inf))
    return jnp.where(real > 0, H, 0.0)


def _flight_map(fn, campaign: Campaign, mesh: Mesh):
    """``fn(dyn, static, lo_s, span_s, lo_l, hi_l, real, z_s, z_l)`` mapped over flights, the
    flights split over ``mesh``'s devices (``z_s`` replicated)."""
    static = campaign.static
    lo_s = jnp.asarray(campaign.shared.lower)
    span_s = jnp.asarray(campaign.shared.span)

    def body(costs, lo_l, hi_l, real, z_s, z_l):
        return jax.vmap(lambda d, lo, hi, re, zl: fn(d, static, lo_s, span_s, lo, hi, re, z_s, zl))(
            costs, lo_l, hi_l, real, z_l)

    f = P(_AXIS)
    return jax.shard_map(body, mesh=mesh, in_specs=(f, f, f, f, P(), f), out_specs=f, check_vma=False)


def _damped(M, lam, floor):
    d = jnp.maximum(jnp.diagonal(M, axis1=-2, axis2=-1), floor)
    return M + lam * d[..., None] * jnp.eye(M.shape[-1])


def _step(A, B, C, g_s, g_l, real, lam, z_s, z_l):
    """The damped joint step (Schur complement over the flights' local blocks), projected on
    the box ``[0, 1]``. Padding flights (``real == 0``) have zero pieces and an identity block.

    A parameter on a bound whose gradient points out of the box is held there (active set):
    its rows and columns leave the system and its step is 0, so the clipped step of the others
    is the step of the problem with it fixed, not of one where it would have moved."""
    p_l = C.shape[-1]
    eye_l = jnp.eye(p_l)
    gs_tot = jnp.sum(g_s, axis=0)
    free_s = 1.0 - (((z_s <= 0.0) & (gs_tot > 0)) | ((z_s >= 1.0) & (gs_tot < 0))).astype(A.dtype)
    free_l = 1.0 - (((z_l <= 0.0) & (g_l > 0)) | ((z_l >= 1.0) & (g_l < 0))).astype(C.dtype)
    As = jnp.sum(A, axis=0) * free_s[:, None] * free_s[None, :] + jnp.diag(1.0 - free_s)
    B = B * free_s[None, :, None] * free_l[:, None, :]
    C = C * free_l[:, :, None] * free_l[:, None, :] + jax.vmap(jnp.diag)(1.0 - free_l)
    gs_tot = gs_tot * free_s
    g_l = g_l * free_l
    floor = 1e-12 * jnp.maximum(jnp.max(jnp.diagonal(C, axis1=-2, axis2=-1)), 1.0)
    Ct = _damped(C, lam, floor) + (1.0 - real)[:, None, None] * eye_l
    CiBt = jnp.linalg.solve(Ct, jnp.swapaxes(B, -1, -2))            # (F, p_l, p_s)
    Cig = jnp.linalg.solve(Ct, g_l[..., None])[..., 0]              # (F, p_l)
    S = _damped(As, lam, 1e-12 * jnp.maximum(jnp.max(jnp.diagonal(As)), 1.0)) - jnp.einsum("fsl,flt->st", B, CiBt)
    rhs = -(gs_tot - jnp.einsum("fsl,fl->s", B, Cig))
    ds = jnp.linalg.solve(S, rhs) * free_s
    dl = -(Cig + jnp.einsum("fls,s->fl", CiBt, ds)) * free_l
    return jnp.clip(z_s + ds, 0.0, 1.0), jnp.clip(z_l + dl * real[:, None], 0.0, 1.0)


def _covariance(A, B, C, real):
    """Undamped Gauss-Newton ``(J^T J)^-1`` blocks: shared ``(p_s, p_s)`` and the local
    diagonals ``(F, p_l)`` (normalised units)."""
    eye_l = jnp.eye(C.shape[-1])
    Ct = C + (1.0 - real)[:, None, None] * eye_l
    Ci = jnp.linalg.pinv(Ct, hermitian=True)
    CiBt = Ci @ jnp.swapaxes(B, -1, -2)
    S0 = jnp.sum(A, axis=0) - jnp.einsum("fsl,flt->st", B, CiBt)
    Si = jnp.linalg.pinv(S0, hermitian=True)
    local = jnp.diagonal(Ci, axis1=-2, axis2=-1) + jnp.einsum("fls,st,flt->fl", CiBt, Si, CiBt)
    return Si, local


@dataclasses.dataclass(frozen=True)
class CampaignResult:
    """What :func:`fit_campaign` returns (physical units unless named ``z``).

    Attributes:
        shared_names, local_names, flight_names: what the rows and columns are.
        theta_shared: ``(p_s,)``; se_shared: its Gauss-Newton standard errors, scaled by the
            reduced chi-squared (white residuals).
        theta_local, se_local: ``(n_flights, p_l)``.
        z_shared, z_local: the same, normalised.
        cost: the joint cost; flight_costs: ``(n_flights,)``.
        reduced_chi2: ``cost / (n_residuals - n_params)``; n_residuals, n_params.
        iterations: accepted + rejected Levenberg-Marquardt steps; history: the joint cost
            after each iteration (the start first).
        converged: the relative cost decrease fell below ``ftol``; message: why it stopped.
        seconds: wall time; at_bound: shared names whose estimate is on its box.
    """

    shared_names: tuple
    local_names: tuple
    flight_names: tuple
    theta_shared: np.ndarray
    se_shared: np.ndarray
    theta_local: np.ndarray
    se_local: np.ndarray
    z_shared: np.ndarray
    z_local: np.ndarray
    cost: float
    flight_costs: np.ndarray
    reduced_chi2: float
    n_residuals: int
    n_params: int
    iterations: int
    history: np.ndarray
    converged: bool
    message: str
    seconds: float
    at_bound: tuple

    def table(self) -> str:
        """The shared estimates and their standard errors, as text."""
        rows = [f"{'parameter':<12} {'estimate':>12} {'SE':>10}"]
        for nm, v, s in zip(self.shared_names, self.theta_shared, self.se_shared):
            rows.append(f"{nm:<12} {v:>12.5g} {s:>10.3g}" + ("  ON ITS BOUND" if nm in self.at_bound else ""))
        rows.append(f"{len(self.flight_names)} flights, reduced chi-squared {self.reduced_chi2:.4g} over "
                    f"{self.n_residuals} residuals and {self.n_params} parameters; {self.message}")
        return "\n".join(rows)

    def to_dict(self) -> dict:
        return {
            "shared": {n: {"value": float(v), "se": float(s), "at_bound": n in self.at_bound}
                       for n, v, s in zip(self.shared_names, self.theta_shared, self.se_shared)},
            "local": {fl: {n: {"value": float(v), "se": float(s)} for n, v, s in zip(self.local_names, tv, sv)}
                      for fl, tv, sv in zip(self.flight_names, self.theta_local, self.se_local)},
            "cost": self.cost, "reduced_chi2": self.reduced_chi2, "n_residuals": self.n_residuals,
            "n_params": self.n_params, "iterations": self.iterations, "converged": self.converged,
            "message": self.message, "seconds": self.seconds,
            "se_rule": "Gauss-Newton, scaled by the reduced chi-squared (white residuals)",
        }


def _mesh(devices) -> Mesh:
    devs = list(devices) if devices is not None else jax.devices()
    return Mesh(np.array(devs), (_AXIS,))


@eqx.filter_jit
def _pieces_program(campaign, mesh_holder, z_s, z_l):
    mesh = mesh_holder.mesh
    outs = _flight_map(_pieces_one, campaign, mesh)(campaign.costs, campaign.local_lower, campaign.local_upper,
                                                    campaign.real, z_s, z_l)
    H, A, B, C, g_s, g_l = outs
    return jnp.sum(H), H, A, B, C, g_s, g_l


@eqx.filter_jit
def _trial_program(campaign, mesh_holder, A, B, C, g_s, g_l, lam, z_s, z_l):
    z_s_new, z_l_new = _step(A, B, C, g_s, g_l, campaign.real, lam, z_s, z_l)
    H = _flight_map(_cost_one, campaign, mesh_holder.mesh)(campaign.costs, campaign.local_lower,
                                                          campaign.local_upper, campaign.real, z_s_new, z_l_new)
    return jnp.sum(H), z_s_new, z_l_new


@eqx.filter_jit
def _covariance_program(A, B, C, real):
    return _covariance(A, B, C, real)


class _MeshHolder(eqx.Module):
    mesh: Mesh = eqx.field(static=True)


def _place(campaign: Campaign, mesh: Mesh):
    """The campaign's flight-axis arrays placed on the mesh, split over flights (every process
    holds the whole campaign on the host; each device gets its share)."""
    sharding = NamedSharding(mesh, P(_AXIS))

    def put(a):
        a = np.asarray(a)
        return jax.make_array_from_callback(a.shape, sharding, lambda idx: a[idx])

    fields = lambda c: (c.costs, c.local_lower, c.local_upper, c.local_nominal, c.real)  # noqa: E731
    return eqx.tree_at(fields, campaign, jax.tree.map(put, fields(campaign)))


def _replicated(mesh, a):
    a = np.asarray(a)
    return jax.make_array_from_callback(a.shape, NamedSharding(mesh, P()), lambda idx: a[idx])


def _host(a) -> np.ndarray:
    """A result on the host: replicated arrays directly; flight-split ones gathered from all
    processes."""
    if getattr(a, "is_fully_addressable", True):
        return np.asarray(a)
    if a.is_fully_replicated:
        return np.asarray(a.addressable_data(0))
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(a, tiled=True))


def fit_campaign(
    campaign: Campaign,
    z_shared=None,
    z_local=None,
    *,
    max_iterations: int = 50,
    ftol: float = 1e-10,
    lam0: float = 1e-3,
    devices=None,
    progress: bool = True,
) -> CampaignResult:
    """Fit a :class:`Campaign` jointly by Levenberg-Marquardt (bounded, Schur complement).

    Args:
        campaign: from :func:`make_campaign` (with the same ``devices``).
        z_shared: normalised start of the shared parameters (default their nominal, clipped
            into the box); z_local: ``(n_flights, p_l)`` (default each flight's nominal: for
            the initial states, the first measured sample).
        max_iterations: Levenberg-Marquardt steps (accepted or not).
        ftol: stop when an accepted step lowers the cost by less than ``ftol`` relative.
        lam0: the first damping (Marquardt's, relative to each diagonal).
        devices: the mesh (default ``jax.devices()``); its size must divide the stacked
            flight count (``make_campaign`` pads to it).
        progress: a tqdm bar over iterations.

    Returns:
        :class:`CampaignResult`. On Ctrl-C it raises :class:`~parasim_jax.Interrupted` carrying
        the result at the last accepted step (its standard errors at that point).

    Raises:
        ValueError: starts of the wrong shape, or the joint cost is not finite at the start.
    """
    t_start = time.perf_counter()
    mesh = _mesh(devices)
    n_total = int(campaign.real.shape[0])
    if n_total % mesh.size:
        raise ValueError(f"fit_campaign: {n_total} stacked flights do not split over {mesh.size} devices; "
                         "build the campaign with the same devices=")
    nf, ps_, pl = campaign.n_flights, campaign.p_shared, campaign.p_local
    shared = campaign.shared
    if z_shared is None:
        z_shared = np.clip(np.asarray(shared.to_normalised(shared.nominal)), 0.0, 1.0)
    z_shared = np.asarray(z_shared, dtype=float)
    if z_shared.shape != (ps_,):
        raise ValueError(f"fit_campaign: z_shared must have shape ({ps_},), got {z_shared.shape}")
    if z_local is None:
        lo, hi = np.asarray(campaign.local_lower)[:nf], np.asarray(campaign.local_upper)[:nf]
        z_local = np.clip((np.asarray(campaign.local_nominal)[:nf] - lo) / (hi - lo), 0.0, 1.0)
    z_local = np.asarray(z_local, dtype=float)
    if z_local.shape != (nf, pl):
        raise ValueError(f"fit_campaign: z_local must have shape ({nf}, {pl}), got {z_local.shape}")
    z_local = np.concatenate([z_local, np.repeat(z_local[-1:], n_total - nf, axis=0)])

    placed = _place(campaign, mesh)
    holder = _MeshHolder(mesh)
    sharding_f = NamedSharding(mesh, P(_AXIS))
    zs = _replicated(mesh, z_shared)
    zl = jax.make_array_from_callback(z_local.shape, sharding_f, lambda idx: z_local[idx])

    def pieces(zs, zl):
        return _pieces_program(placed, holder, zs, zl)

    H, Hf, A, B, C, gs, gl = pieces(zs, zl)
    H = float(_host(H))
    if not math.isfinite(H):
        bad = [campaign.names[i] for i in np.flatnonzero(~np.isfinite(_host(Hf)[:nf]))]
        raise ValueError(f"fit_campaign: the joint cost is not finite at the start; flights that fail: {bad}")
    history = [H]
    lam = float(lam0)
    iterations = 0
    converged = False
    message = f"stopped after {max_iterations} iterations"
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=max_iterations, desc=f"campaign LM ({nf} flights)", leave=False)
    interrupted = False
    try:
        while iterations < max_iterations:
            Ht, zs_t, zl_t = _trial_program(placed, holder, A, B, C, gs, gl, _replicated(mesh, lam), zs, zl)
            Ht = float(_host(Ht))
            iterations += 1
            if math.isfinite(Ht) and Ht < H:
                rel = (H - Ht) / max(H, 1e-300)
                zs, zl = zs_t, zl_t
                H_new, Hf, A, B, C, gs, gl = pieces(zs, zl)  # the Jacobian pieces at the accepted point
                H = float(_host(H_new))
                lam = max(lam / 3.0, 1e-12)
                history.append(H)
                if rel < ftol:
                    converged, message = True, f"converged: relative decrease {rel:.2g} < ftol {ftol:g}"
                    break
            else:
                lam *= 4.0
                history.append(H)
                if lam > 1e12:
                    converged, message = True, "converged: no step lowers the cost (damping above 1e12)"
                    break
            if bar is not None:
                bar.update(1)
                bar.set_postfix(cost=f"{H:.6g}", lam=f"{lam:.1g}")
    except KeyboardInterrupt:
        interrupted = True
        message = f"interrupted after {iterations} iterations"
    finally:
        if bar is not None:
            bar.close()

    Si, loc = _covariance_program(A, B, C, placed.real)
    n_res = int(sum(campaign.n_present))
    n_par = ps_ + nf * pl
    chi2 = H / max(n_res - n_par, 1)
    zs_h, zl_h = _host(zs), _host(zl)[:nf]
    span_s = shared.span
    lo, hi = np.asarray(campaign.local_lower)[:nf], np.asarray(campaign.local_upper)[:nf]
    se_s = span_s * np.sqrt(np.maximum(np.diagonal(_host(Si)), 0.0) * chi2)
    se_l = (hi - lo) * np.sqrt(np.maximum(_host(loc)[:nf], 0.0) * chi2)
    th_s, th_l = campaign.theta(zs_h, zl_h)
    at_bound = tuple(nm for nm, z in zip(shared.names, zs_h) if min(z, 1.0 - z) < 1e-3)
    result = CampaignResult(
        shared_names=shared.names, local_names=campaign.local_names, flight_names=campaign.names,
        theta_shared=th_s, se_shared=se_s, theta_local=th_l, se_local=se_l, z_shared=zs_h, z_local=zl_h,
        cost=H, flight_costs=_host(Hf)[:nf], reduced_chi2=float(chi2), n_residuals=n_res, n_params=n_par,
        iterations=iterations, history=np.asarray(history), converged=converged, message=message,
        seconds=time.perf_counter() - t_start, at_bound=at_bound,
    )
    if interrupted:
        raise Interrupted(result, iterations, max_iterations)
    return result
