"""Flight angles and aerodynamic forces and moments (Eqns 8-12, 14), safe at zero airspeed.

"Safe" means no NaN values and no NaN derivatives anywhere: every sqrt and atan2 whose
argument can vanish uses the double-``where`` form (the masked branch is fed a harmless
value, so its derivative never multiplies an infinity by a zero).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from .._types import Array, Float
from ._system import ModelParams, ParachuteSystem

_TINY = 1e-30


def safe_hypot(*components: Array) -> Array:
    """Euclidean norm of scalar components with a zero (not NaN) derivative at the origin.

    Written as an explicit sum of squares (no reduction) so that it fuses with its neighbours.
    """
    s = sum(c * c for c in components)
    ok = s > _TINY
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, s, 1.0)), 0.0)


def safe_atan2(y: Array, x: Array) -> Array:
    """``atan2(y, x)`` that is 0 with zero derivative at ``(0, 0)``."""
    ok = (x * x + y * y) > _TINY
    return jnp.where(ok, jnp.arctan2(jnp.where(ok, y, 0.0), jnp.where(ok, x, 1.0)), 0.0)


def flight_angles(v_air: Float[Array, "3"]):
    """Airspeed and flight angles of the body-axis air-relative velocity (Eqns 9-11).

    Returns:
        ``(airspeed [m/s], alpha_T, alpha, beta)`` in rad. ``alpha_T = arccos(w/V)`` is
        computed as ``atan2(sqrt(u^2+v^2), w)``; ``alpha = arctan(u/w)`` keeps the paper's
        principal-value branch (-pi/2, pi/2); ``beta = arctan(v / sqrt(u^2+w^2))``.
        All are 0 at zero airspeed.
    """
    u, v, w = v_air[0], v_air[1], v_air[2]
    airspeed = safe_hypot(u, v, w)
    alpha_T = safe_atan2(safe_hypot(u, v), w)
    alpha = safe_atan2(u * jnp.sign(w + (w == 0)), jnp.abs(w))
    beta = safe_atan2(v, safe_hypot(u, w))
    return airspeed, alpha_T, alpha, beta


class FlightConditions(eqx.Module):
    """Everything an effect may need about the air around the parachute at one instant.

    Attributes:
        t: time [s].
        altitude: altitude above mean sea level [m].
        rho: air density [kg/m^3].
        dcm: body-to-NED rotation matrix (the matrix of Eqn 7), ``ned = dcm @ body``.
        wind_ned: wind velocity in NED [m/s] (after effects' wind changes).
        wind_body: the same in body axes [m/s].
        v_air: parachute velocity relative to the air, body axes [m/s] (Eqn 8).
        airspeed, alpha_T, alpha, beta: Eqns 9-11 [m/s, rad].
        qbar: dynamic pressure 0.5 rho V^2 [Pa].
    """

    t: Float[Array, ""]
    altitude: Float[Array, ""]
    rho: Float[Array, ""]
    dcm: Float[Array, "3 3"]
    wind_ned: Float[Array, "3"]
    wind_body: Float[Array, "3"]
    v_air: Float[Array, "3"]
    airspeed: Float[Array, ""]
    alpha_T: Float[Array, ""]
    alpha: Float[Array, ""]
    beta: Float[Array, ""]
    qbar: Float[Array, ""]


def drag_coefficient(system: ParachuteSystem, params: ModelParams, alpha_T) -> Array:
    """Eqn 16: C_d = theta_1 + theta_2 C_d*(alpha_T)."""
    return params.cd_offset + params.cd_scale * system.cd_table(alpha_T)


def aero_forces_moments(system: ParachuteSystem, params: ModelParams, fc: FlightConditions):
    """Aerodynamic force (Eqn 12) and moment (Eqn 14) in body axes, about the canopy centroid.

    The drag opposes the air-relative velocity, ``F = -1/2 rho V S_ref C_d v_air`` (the
    paper's typeset Eqn 12 omits the minus sign; steady descent needs it). The moment is
    ``M = qbar S_ref c_ref (-C_m(beta), C_m(alpha), 0)``: with the table's convention
    (positive C_m* at positive alpha restores pitch) the minus sign on the roll component
    makes the moment axisymmetric -- a side-slip ``beta`` restores roll the way ``alpha``
    restores pitch -- where the paper's typeset ``(C_m(beta), C_m(alpha), 0)`` would not be.

    Returns:
        ``(F_aero, M_aero)`` [N, N m], body axes.
    """
    cd = drag_coefficient(system, params, fc.alpha_T)
    F = -0.5 * fc.rho * fc.airspeed * system.S_ref * cd * fc.v_air
    k = fc.qbar * system.S_ref * system.c_ref * params.cm_scale
    M = k * jnp.stack([-system.cm_table(fc.beta), system.cm_table(fc.alpha), jnp.zeros_like(fc.beta)])
    return F, M
