"""Hidden physics for the discovery flights, written from first principles.

These effects are written independently of the library's own effect classes (none is
imported or consulted), through the public extension point :class:`parasim_jax.AbstractEffect`
only. Every field's default means "no effect". None declares estimable ``parameters``: they
are the truth, not candidates.

Axes: NED (X north, Y east, Z down); height above the datum ``h = -Z``; body axes with z
along the symmetry axis from the canopy towards the payload (down in descent).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

import parasim_jax as ps


def _f(default):
    return eqx.field(default=default, converter=jnp.asarray)


def cosine_step(x):
    """0 for x <= 0, 1 for x >= 1, a raised-cosine (C1) ramp 0.5 - 0.5 cos(pi x) between."""
    xc = jnp.clip(x, 0.0, 1.0)
    return 0.5 - 0.5 * jnp.cos(jnp.pi * xc)


def window(x, lower, upper, taper):
    """1 inside [lower + taper, upper - taper], 0 outside [lower, upper], raised-cosine edges."""
    return cosine_step((x - lower) / taper) * cosine_step((upper - x) / taper)


class RisingAirLayer(ps.AbstractEffect):
    """A layer of rising air: vertical air velocity ``up`` [m/s, positive upward] between the
    heights ``bottom`` and ``top`` [m above the datum], faded in over ``taper`` [m] inside each
    edge with a raised cosine; still air (vertically) outside."""

    up: jnp.ndarray = _f(0.0)
    bottom: jnp.ndarray = _f(450.0)
    top: jnp.ndarray = _f(700.0)
    taper: jnp.ndarray = _f(50.0)

    def modify_wind(self, t, state, wind_ned):
        h = -state[11]
        w = self.up * window(h, self.bottom, self.top, self.taper)
        return wind_ned + jnp.stack([jnp.zeros_like(w), jnp.zeros_like(w), -w])  # NED: up is -Z


class TimedGust(ps.AbstractEffect):
    """A horizontal wind change ``(north, east)`` [m/s] that ramps in over ``ramp`` [s] from
    ``t_start``, holds, and ramps out to nothing at ``t_end`` [s] (raised-cosine ramps)."""

    north: jnp.ndarray = _f(0.0)
    east: jnp.ndarray = _f(0.0)
    t_start: jnp.ndarray = _f(50.0)
    t_end: jnp.ndarray = _f(70.0)
    ramp: jnp.ndarray = _f(5.0)

    def modify_wind(self, t, state, wind_ned):
        s = window(t, self.t_start, self.t_end, self.ramp)
        return wind_ned + jnp.stack([self.north * s, self.east * s, jnp.zeros_like(s)])


class SpinTorque(ps.AbstractEffect):
    """A yaw torque about the body z axis that drives the yaw rate r towards ``rate`` [rad/s]
    with time constant ``1 / gain`` [s]: ``N = I_zz * gain * (rate - r)`` (vanes or asymmetric
    porosity drive the spin, the air resists it in proportion to the rate)."""

    rate: jnp.ndarray = _f(0.0)
    gain: jnp.ndarray = _f(0.0)

    def force_moment(self, t, state, fc, system):
        N = system.Izz * self.gain * (self.rate - state[5])
        z = jnp.zeros_like(N)
        return jnp.zeros(3, dtype=state.dtype), jnp.stack([z, z, N])


class BodyXLift(ps.AbstractEffect):
    """An asymmetric canopy: a force ``coefficient * qbar * S_ref`` along the body x axis,
    acting at the canopy centroid C (so with the moment ``R_CB x F`` about B)."""

    coefficient: jnp.ndarray = _f(0.0)

    def force_moment(self, t, state, fc, system):
        Fx = self.coefficient * fc.qbar * system.S_ref
        z = jnp.zeros_like(Fx)
        F = jnp.stack([Fx, z, z])
        return F, jnp.cross(system.R_CB, F)


class RotatingSideForce(ps.AbstractEffect):
    """Coning: a horizontal force of ``amplitude`` [N] at the canopy centroid whose NED
    direction turns steadily, ``(cos a, sin a, 0)`` with ``a = 2 pi t / period + phase``
    (north, then east: clockwise seen from above), converted to body axes."""

    amplitude: jnp.ndarray = _f(0.0)
    period: jnp.ndarray = _f(14.0)
    phase: jnp.ndarray = _f(0.0)

    def force_moment(self, t, state, fc, system):
        a = 2.0 * jnp.pi * t / self.period + self.phase
        F_ned = self.amplitude * jnp.stack([jnp.cos(a), jnp.sin(a), jnp.zeros_like(a)])
        F = fc.dcm.T @ F_ned
        return F, jnp.cross(system.R_CB, F)


class ThinAir(ps.AbstractEffect):
    """A non-standard (hot) day: the true air density is ``ratio`` times the model
    atmosphere's at every height."""

    ratio: jnp.ndarray = _f(1.0)

    def modify_density(self, t, state, altitude, rho):
        return rho * self.ratio
