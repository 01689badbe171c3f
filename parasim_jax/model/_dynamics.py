"""The 12-state vector field of the NPS G-12 model (Eqns 1-18) as a pure function.

State order (DESIGN.md): ``[u, v, w, p, q, r, phi, theta, psi, X, Y, Z]`` -- body-axis ground
velocity [m/s], body rates [rad/s], 3-2-1 Euler angles [rad], NED position of B [m].
"""

from __future__ import annotations

from typing import Sequence

import equinox as eqx
import jax.numpy as jnp

from .._types import Array, Float
from ._aero import FlightConditions, aero_forces_moments, flight_angles
from ._atmosphere import AbstractAtmosphere, ISA
from ._effects import AbstractEffect
from ._system import ModelParams, ParachuteSystem
from ._wind import AbstractWind, ConstantWind

STATE_NAMES = ("u", "v", "w", "p", "q", "r", "phi", "theta", "psi", "X", "Y", "Z")
STATE_UNITS = ("m/s", "m/s", "m/s", "rad/s", "rad/s", "rad/s", "rad", "rad", "rad", "m", "m", "m")


def body_to_ned(phi, theta, psi) -> Float[Array, "3 3"]:
    """Rotation matrix of Eqn 7 (3-2-1 Euler angles): ``v_ned = C @ v_body``."""
    cph, sph = jnp.cos(phi), jnp.sin(phi)
    cth, sth = jnp.cos(theta), jnp.sin(theta)
    cps, sps = jnp.cos(psi), jnp.sin(psi)
    return jnp.stack(
        [
            jnp.stack([cps * cth, cps * sth * sph - sps * cph, cps * sth * cph + sps * sph]),
            jnp.stack([sps * cth, sps * sth * sph + cps * cph, sps * sth * cph - cps * sph]),
            jnp.stack([-sth, cth * sph, cth * cph]),
        ]
    )


def _matvec(A: Float[Array, "3 3"], x: Float[Array, "3"]) -> Float[Array, "3"]:
    # elementwise form of A @ x: fuses with the surrounding arithmetic (a dot does not on CPU)
    return A[:, 0] * x[0] + A[:, 1] * x[1] + A[:, 2] * x[2]


class ApparentMass(eqx.Module):
    """Apparent-mass terms of Eqn 18 [kg, kg m, kg, kg m^2]."""

    A11: Float[Array, ""]
    A15: Float[Array, ""]
    A33: Float[Array, ""]
    A55: Float[Array, ""]


def apparent_mass(system: ParachuteSystem, params: ModelParams, rho) -> ApparentMass:
    """Eqn 18 (Eqn 5 with the scale factors theta_4..theta_7) at air density ``rho``."""
    A11 = params.a11_scale * (jnp.pi / 3.0) * rho * system.R_p**3
    A15 = 0.2 * params.a15_scale * A11 * jnp.sqrt(system.R_p**2 + system.l_SL**2)
    A33 = 2.0 * params.a33_scale * A11
    A55 = 0.192 * params.a55_scale * system.R_p**2 * A11
    return ApparentMass(A11, A15, A33, A55)


def mass_matrix_margin(system: ParachuteSystem, params: ModelParams, rho) -> Array:
    """Smallest leading determinant of the coupled mass matrix of Eqns 1-2, normalised.

    The u-q and v-p blocks are ``[[m + A11, J1 + A15], [J1 + A15, I + A55]]``; the w and r
    equations are scalar. A positive return value means the matrix is positive definite and
    the accelerations are well defined; <= 0 means the parameters describe no physical body.
    """
    am = apparent_mass(system, params, rho)
    mx = system.mass + am.A11
    c = system.J1 + am.A15
    det_q = mx * (system.Iyy + am.A55) - c * c
    det_p = mx * (system.Ixx + am.A55) - c * c
    scale = mx * (jnp.maximum(system.Ixx, system.Iyy) + jnp.abs(am.A55))
    return jnp.minimum(jnp.minimum(det_q, det_p) / scale, jnp.minimum(mx, system.mass + am.A33) / system.mass)


def flight_conditions(
    t, state: Float[Array, "12"], system: ParachuteSystem, wind: AbstractWind, atmosphere: AbstractAtmosphere,
    effects: Sequence[AbstractEffect] = (),
) -> FlightConditions:
    """The air-relative quantities at one instant (Eqns 8-11), after effects' wind changes."""
    u, v, w = state[0], state[1], state[2]
    phi, theta, psi = state[6], state[7], state[8]
    dcm = body_to_ned(phi, theta, psi)
    altitude = atmosphere.altitude(state[11])
    rho = atmosphere.density(altitude)
    wind_ned = wind(t, state[9:12])
    for eff in effects:
        wind_ned = eff.modify_wind(t, state, wind_ned)
        rho = eff.modify_density(t, state, altitude, rho)
    wind_body = _matvec(dcm.T, wind_ned)
    v_air = jnp.stack([u, v, w]) - wind_body
    airspeed, alpha_T, alpha, beta = flight_angles(v_air)
    qbar = 0.5 * rho * airspeed**2
    return FlightConditions(
        t=jnp.asarray(t, dtype=state.dtype), altitude=altitude, rho=rho, dcm=dcm, wind_ned=wind_ned,
        wind_body=wind_body, v_air=v_air, airspeed=airspeed, alpha_T=alpha_T, alpha=alpha, beta=beta, qbar=qbar,
    )


def forces_moments(
    t, state, system: ParachuteSystem, params: ModelParams, fc: FlightConditions, effects: Sequence[AbstractEffect] = ()
):
    """Net body-axis force and moment about B: aero + gravity (Eqns 12-15) + effects."""
    theta, phi = state[7], state[6]
    F_aero, M_aero = aero_forces_moments(system, params, fc)
    mg = system.mass * system.gravity
    F_grav = mg * jnp.stack([-jnp.sin(theta), jnp.cos(theta) * jnp.sin(phi), jnp.cos(theta) * jnp.cos(phi)])
    F = F_aero + F_grav
    M = M_aero + jnp.cross(system.R_CB, F_aero) + jnp.cross(system.R_DB, F_grav)
    for eff in effects:
        dF, dM = eff.force_moment(t, state, fc, system)
        F = F + dF
        M = M + dM
    return F, M


def vector_field(
    t,
    state: Float[Array, "12"],
    system: ParachuteSystem,
    params: ModelParams = ModelParams(),
    wind: AbstractWind = ConstantWind(),
    atmosphere: AbstractAtmosphere = ISA(),
    effects: Sequence[AbstractEffect] = (),
) -> Float[Array, "12"]:
    """d(state)/dt of the NPS 6-DOF parachute model (Eqns 1-18), pure and jittable.

    The coupled mass matrix of Eqns 1-2 is solved in closed form: u-dot/q-dot and
    v-dot/p-dot are 2x2 blocks (Cramer's rule), w-dot and r-dot are scalar.

    Args:
        t: time [s].
        state: ``[u, v, w, p, q, r, phi, theta, psi, X, Y, Z]``.
        system: the parachute (mass, geometry, tables).
        params: theta_1..theta_7 (Eqns 16-18).
        wind: NED wind model.
        atmosphere: density model.
        effects: extra physics (see :class:`AbstractEffect`).

    Returns:
        The 12 state derivatives (SI units, rad).
    """
    u, v, w, p, q, r = (state[i] for i in range(6))
    phi, theta = state[6], state[7]
    fc = flight_conditions(t, state, system, wind, atmosphere, effects)
    F, M = forces_moments(t, state, system, params, fc, effects)
    am = apparent_mass(system, params, fc.rho)

    m = system.mass
    mx = m + am.A11  # m + A11
    mz = m + am.A33  # m + A33
    c = system.J1 + am.A15  # J1 + A15
    Ixa = system.Ixx + am.A55
    Iya = system.Iyy + am.A55
    dA = am.A33 - am.A11

    # Eqn 1a / 2b: [mx c; c Iya] [udot; qdot] = [b1; b2]
    b1 = F[0] + mx * v * r - mz * q * w - c * r * p
    b2 = M[1] - c * (q * w - r * v) - (system.Ixx + am.A55 - system.Izz) * p * r + dA * u * w
    det_uq = mx * Iya - c * c
    udot = (Iya * b1 - c * b2) / det_uq
    qdot = (mx * b2 - c * b1) / det_uq
    # Eqn 1b / 2a: [mx -c; -c Ixa] [vdot; pdot] = [b3; b4]
    b3 = F[1] - mx * u * r + mz * p * w - c * q * r
    b4 = M[0] + c * (u * r - p * w) + (system.Iyy + am.A55 - system.Izz) * q * r - dA * v * w
    det_vp = mx * Ixa - c * c
    vdot = (Ixa * b3 + c * b4) / det_vp
    pdot = (mx * b4 + c * b3) / det_vp
    # Eqn 1c, 2c
    wdot = (F[2] + mx * (u * q - v * p) + c * (p * p + q * q)) / mz
    rdot = (M[2] - (system.Iyy - system.Ixx) * p * q) / system.Izz

    # Eqn 6 (3-2-1 Euler kinematics; singular at theta = +-90 deg, never reached in descent)
    sph, cph = jnp.sin(phi), jnp.cos(phi)
    tth, secth = jnp.tan(theta), 1.0 / jnp.cos(theta)
    phidot = p + (q * sph + r * cph) * tth
    thetadot = q * cph - r * sph
    psidot = (q * sph + r * cph) * secth
    # Eqn 7
    pos_dot = _matvec(fc.dcm, jnp.stack([u, v, w]))
    return jnp.stack([udot, vdot, wdot, pdot, qdot, rdot, phidot, thetadot, psidot, pos_dot[0], pos_dot[1], pos_dot[2]])


#: :func:`vector_field` under its own ``jit``, for the solvers' inner loops (``simulate``'s
#: diffeqsolve and the work pool's Tsit5 steps). Inside another jit it is a call that XLA
#: inlines, so the compiled program computes the same thing; what it saves is tracing. The
#: solvers trace the vector field several times (each Runge-Kutta stage, and again for every
#: forward- or reverse-mode pass over the loop); under its own jit, the Python of the model
#: and its effects runs once per set of input shapes and the passes reuse its jaxpr. Measured
#: on the 30 s PEM cost of the bundled flight (2026-12-25): lowering jax.grad of the cost 3.2-3.4
#: s against 5.7-8.1 s, jax.jacfwd of the states 1.2-1.7 s against 2.1-2.4 s.
vector_field_jit = eqx.filter_jit(vector_field)
