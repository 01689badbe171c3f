"""The library of candidate physical effects the missing-physics search tries.

Every class is a small :class:`AbstractEffect` whose estimable fields are listed in its
``parameters`` table with units and bounds; the field defaults mean "no effect", so adding
an effect at its defaults leaves every prediction unchanged (tested). Each docstring says
which physics the effect stands for and what signature it leaves in position/velocity data.

The labels of :data:`EFFECT_LIBRARY` (``wind_bias``, ...) become the parameter prefixes
(``wind_bias.north``) of :func:`parasim_jax.effect_parameters`.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float
from ._dynamics import body_to_ned
from ._effects import AbstractEffect


def _scalar(default: float = 0.0):
    return eqx.field(default=default, converter=lambda x: jnp.asarray(x, dtype=float))


def _drag_increment(delta_cd, fc, system):
    """Force and moment about B of a drag-coefficient increment acting at the canopy."""
    F = -0.5 * fc.rho * fc.airspeed * system.S_ref * delta_cd * fc.v_air
    return F, jnp.cross(system.R_CB, F)


class WindBias(AbstractEffect):
    """A constant error of the recorded wind: the air moves at ``recorded + (north, east)``.

    Physics: a biased anemometer, a wind sounding taken away from the drop zone, or a wind
    estimate from a different time. Signature: the horizontal ground velocity is off by a
    constant and the position error grows linearly with time; the equation-error force is a
    constant horizontal drag.
    """

    north: Float[Array, ""] = _scalar()
    east: Float[Array, ""] = _scalar()
    parameters: ClassVar[dict] = {
        "north": ("m/s", -3.0, 3.0, "wind error toward north (true minus recorded)"),
        "east": ("m/s", -3.0, 3.0, "wind error toward east (true minus recorded)"),
    }

    def modify_wind(self, t, state, wind_ned):
        return wind_ned + jnp.stack([self.north, self.east, jnp.zeros_like(self.north)]).astype(wind_ned.dtype)


class WindScale(AbstractEffect):
    """A scale error of the recorded horizontal wind: the air moves at ``factor x recorded``.

    Physics: a mis-calibrated anemometer, or a surface wind measurement used for winds aloft
    (which are stronger). Signature: a velocity error proportional to the recorded wind, so
    it grows where the wind grows.
    """

    factor: Float[Array, ""] = _scalar(1.0)
    parameters: ClassVar[dict] = {"factor": ("-", 0.5, 1.5, "true / recorded horizontal wind")}

    def modify_wind(self, t, state, wind_ned):
        f = self.factor.astype(wind_ned.dtype)
        return wind_ned * jnp.stack([f, f, jnp.ones_like(f)])


class WindShear(AbstractEffect):
    """Horizontal wind that changes linearly with height: ``recorded + s (h - h_ref) / 1000``.

    Physics: the boundary-layer wind profile that a single recorded wind history misses.
    ``h`` is the height above the ``Z = 0`` datum (``-Z``) and ``reference_height`` [m] the
    height at which the recorded wind is right (default 0: a ground station).
    Signature: a horizontal velocity error that shrinks (or grows) steadily as the
    parachute descends.

    Attributes:
        north, east: shear [m/s per km of height].
        reference_height: not estimated [m].
    """

    north: Float[Array, ""] = _scalar()
    east: Float[Array, ""] = _scalar()
    reference_height: Float[Array, ""] = _scalar()
    parameters: ClassVar[dict] = {
        "north": ("m/s/km", -5.0, 5.0, "northward wind gained per km of height"),
        "east": ("m/s/km", -5.0, 5.0, "eastward wind gained per km of height"),
    }

    def modify_wind(self, t, state, wind_ned):
        dh = (-state[11] - self.reference_height) / 1000.0
        return wind_ned + jnp.stack([self.north * dh, self.east * dh, jnp.zeros_like(dh)]).astype(wind_ned.dtype)


class Updraft(AbstractEffect):
    """A uniform vertical wind (positive ``speed`` = rising air).

    Physics: thermals, lee waves, or sinking air over a cool surface. Signature: the
    descent rate is off by the same amount at every height -- in near-steady descent this is
    almost indistinguishable from a different drag coefficient (which changes the descent
    rate by nearly the same amount, only through the slow change of density).
    """

    speed: Float[Array, ""] = _scalar()
    parameters: ClassVar[dict] = {"speed": ("m/s", -3.0, 3.0, "upward air velocity")}

    def modify_wind(self, t, state, wind_ned):
        z = jnp.zeros_like(self.speed)
        return wind_ned + jnp.stack([z, z, -self.speed]).astype(wind_ned.dtype)


class DensityFactor(AbstractEffect):
    """A non-standard atmosphere: the density is ``factor x`` the model's (e.g. ISA).

    Physics: a hot or cold day, humidity, a wrong datum altitude. ``factor = T_ISA / (T_ISA +
    dT)`` for a temperature offset dT at standard pressure (ISA + 15 K: 0.95). It scales the
    drag, the aerodynamic moment and the apparent masses. Signature: in steady descent the
    same as a drag-coefficient scale (the descent speed goes as ``1/sqrt(rho C_d)``), so
    position and velocity data can hardly separate it from ``cd_offset``/``cd_scale``.
    """

    factor: Float[Array, ""] = _scalar(1.0)
    parameters: ClassVar[dict] = {"factor": ("-", 0.8, 1.2, "true / model air density")}

    def modify_density(self, t, state, altitude, rho):
        return rho * self.factor.astype(rho.dtype)


class Glide(AbstractEffect):
    """A lift force in the canopy's body x-y plane: ``qbar S_ref (C_x, C_y, 0)``, acting at the canopy.

    Physics: an asymmetric canopy (a vent, a slot, a damaged or steered panel) glides in the
    direction its asymmetry faces, about ``|C| V / C_d`` through the air. Two components,
    because the heading of an axisymmetric model is not seen by position data: the pair
    covers every glide direction, so the search does not depend on the fitted heading.
    Signature: a horizontal air-relative drift along a body direction; with a steady heading
    it looks much like a wind bias, and only the small vertical and attitude changes of the
    lift acting at the canopy tell them apart.
    """

    x: Float[Array, ""] = _scalar()
    y: Float[Array, ""] = _scalar()
    parameters: ClassVar[dict] = {
        "x": ("-", -0.2, 0.2, "lift coefficient along body x"),
        "y": ("-", -0.2, 0.2, "lift coefficient along body y"),
    }

    def lift_coefficient(self) -> Array:
        """The glide's total lift coefficient ``sqrt(C_x^2 + C_y^2)``."""
        return jnp.hypot(self.x, self.y)

    def force_moment(self, t, state, fc, system):
        k = fc.qbar * system.S_ref
        F = jnp.stack([self.x * k, self.y * k, jnp.zeros_like(k)])
        return F, jnp.cross(system.R_CB, F)


class YawTorque(AbstractEffect):
    """A yaw moment ``C_n qbar S_ref c_ref`` from a canopy asymmetry (turns the parachute).

    Physics: built-in twist or a torn panel makes the canopy spin. The model has no yaw
    damping, so the yaw rate grows steadily. Signature: in an axisymmetric model only the
    attitude channels (psi, r) see it; position and velocity data cannot.
    """

    coefficient: Float[Array, ""] = _scalar()
    parameters: ClassVar[dict] = {"coefficient": ("-", -1e-5, 1e-5, "yaw-moment coefficient C_n")}

    def force_moment(self, t, state, fc, system):
        z = jnp.zeros(3, dtype=state.dtype)
        N = self.coefficient * fc.qbar * system.S_ref * system.c_ref
        return z, jnp.stack([jnp.zeros_like(N), jnp.zeros_like(N), N])


class Breathing(AbstractEffect):
    """Canopy breathing: a periodic drag coefficient ``dC_d = a_sin sin(2 pi t/T) + a_cos cos(2 pi t/T)``.

    Physics: the canopy's mouth opens and closes periodically. The ``period`` [s] is not
    estimated (set it from the residual spectrum; default 4 s). Signature: an oscillation of
    the descent rate at that period.
    """

    sin: Float[Array, ""] = _scalar()
    cos: Float[Array, ""] = _scalar()
    period: Float[Array, ""] = _scalar(4.0)
    parameters: ClassVar[dict] = {
        "sin": ("-", -0.2, 0.2, "drag-coefficient amplitude, sine part"),
        "cos": ("-", -0.2, 0.2, "drag-coefficient amplitude, cosine part"),
    }

    def force_moment(self, t, state, fc, system):
        w = 2.0 * jnp.pi * t / self.period
        return _drag_increment(self.sin * jnp.sin(w) + self.cos * jnp.cos(w), fc, system)


class ReynoldsDrag(AbstractEffect):
    """A drag coefficient that depends on the Reynolds number: ``dC_d = k (rho V / ref - 1)``.

    Physics: the canopy's porosity and shape change with the flow. ``rho V`` is proportional
    to the Reynolds number at a fixed size and viscosity; ``reference`` [kg/(m^2 s)] is not
    estimated (default 10, about the G-12's at 1 km). Signature: the descent rate changes
    with height a little differently from the density's own effect.
    """

    slope: Float[Array, ""] = _scalar()
    reference: Float[Array, ""] = _scalar(10.0)
    parameters: ClassVar[dict] = {"slope": ("-", -0.5, 0.5, "dC_d per unit relative change of rho V")}

    def force_moment(self, t, state, fc, system):
        return _drag_increment(self.slope * (fc.rho * fc.airspeed / self.reference - 1.0), fc, system)


class MeasurementLag(AbstractEffect):
    """The measurements are ``delay`` seconds late: ``y_meas(t) = y(t - delay)`` (to first order).

    Physics: a GPS receiver's latency or a clock offset between the logger and the wind
    record. Applied as ``y - delay dy/dt``, with the NED velocity for positions and a
    central difference on the sample grid for the other channels. Signature: position errors
    along the velocity (mostly absorbed by the fitted initial position), and velocity errors
    where the velocity changes.
    """

    delay: Float[Array, ""] = _scalar()
    parameters: ClassVar[dict] = {"delay": ("s", -1.0, 2.0, "measurement latency")}

    def modify_outputs(self, ts, states, outputs):
        out = dict(outputs)
        rates = {"X": "Xdot", "Y": "Ydot", "Z": "Zdot"}
        for c, y in outputs.items():
            dy = outputs[rates[c]] if c in rates else jnp.gradient(y, ts)
            out[c] = y - self.delay * dy
        return out


class AntennaOffset(AbstractEffect):
    """The GPS antenna sits ``distance`` metres down the symmetry axis from B (on the payload).

    Physics: the receiver rides on the payload, about 20 m below the canopy, while the model
    tracks B; a tilted or swinging system moves the antenna relative to B. Measured position
    ``X_B + C e_z d`` and velocity ``v_B + C (omega x d e_z)``. Signature: position and
    velocity errors that follow the tilt and the swing.
    """

    distance: Float[Array, ""] = _scalar()
    parameters: ClassVar[dict] = {"distance": ("m", -5.0, 30.0, "antenna position along body z from B")}

    def modify_outputs(self, ts, states, outputs):
        dcm = jax.vmap(body_to_ned)(states[:, 6], states[:, 7], states[:, 8])
        d = self.distance.astype(states.dtype)
        arm = dcm[:, :, 2] * d
        p, q = states[:, 3], states[:, 4]
        rel_b = jnp.stack([q * d, -p * d, jnp.zeros_like(p)], axis=1)  # omega x (0, 0, d)
        rel = jnp.einsum("nij,nj->ni", dcm, rel_b)
        out = dict(outputs)
        for i, c in enumerate(("X", "Y", "Z")):
            out[c] = outputs[c] + arm[:, i]
            out[c + "dot"] = outputs[c + "dot"] + rel[:, i]
        return out


#: The candidate effects by label (the parameter prefix), in the order they are reported.

class WindProfile(AbstractEffect):
    """A horizontal wind that varies smoothly with height: the quadratic through three knots.

    ``north(h)`` and ``east(h)`` are the quadratics through ``(h_i, north_i)`` and
    ``(h_i, east_i)`` at the three knot heights ``heights`` [m above the ``Z = 0`` datum]
    (``h = -Z``), held at the end knots' values outside ``[h_0, h_2]``; they are added to the
    recorded wind. It is what :func:`parasim_jax.fit_descent` estimates with
    ``wind="profile"`` when a flight has no wind record (knots at the bottom, middle and top
    of the descent): a low-order profile, smooth in height (a quadratic has no kinks for the
    adaptive solver), with no prior, so its knots carry standard errors like any parameter.
    Not in :data:`EFFECT_LIBRARY` (a profile is a wind model, not a candidate missing effect).

    Attributes:
        heights: the three knot heights [m], increasing; not estimated.
        north_0..north_2, east_0..east_2: the wind at the knots [m/s] (added to the recorded wind).
    """

    heights: Float[Array, "3"] = eqx.field(default=(0.0, 500.0, 1000.0), converter=lambda x: jnp.asarray(x, dtype=float))
    north_0: Float[Array, ""] = _scalar()
    north_1: Float[Array, ""] = _scalar()
    north_2: Float[Array, ""] = _scalar()
    east_0: Float[Array, ""] = _scalar()
    east_1: Float[Array, ""] = _scalar()
    east_2: Float[Array, ""] = _scalar()
    parameters: ClassVar[dict] = {
        f"{c}_{i}": ("m/s", -15.0, 15.0, f"wind toward {c} at knot {i}") for c in ("north", "east") for i in range(3)
    }

    def __check_init__(self):
        h = self.heights
        if jnp.shape(h) != (3,):
            raise ValueError(f"WindProfile.heights must be 3 knot heights [m], got shape {jnp.shape(h)}")
        try:
            hv = np.asarray(h)
        except Exception:  # traced: checked where concrete
            return
        if not (np.all(np.isfinite(hv)) and hv[0] < hv[1] < hv[2]):
            raise ValueError(f"WindProfile.heights must be finite and increasing, got {hv}")

    def _at(self, h, v0, v1, v2):
        h0, h1, h2 = self.heights[0], self.heights[1], self.heights[2]
        x = jnp.clip(h, h0, h2)
        l0 = (x - h1) * (x - h2) / ((h0 - h1) * (h0 - h2))
        l1 = (x - h0) * (x - h2) / ((h1 - h0) * (h1 - h2))
        l2 = (x - h0) * (x - h1) / ((h2 - h0) * (h2 - h1))
        return v0 * l0 + v1 * l1 + v2 * l2

    def modify_wind(self, t, state, wind_ned):
        h = -state[11]
        n = self._at(h, self.north_0, self.north_1, self.north_2)
        e = self._at(h, self.east_0, self.east_1, self.east_2)
        return wind_ned + jnp.stack([n, e, jnp.zeros_like(n)]).astype(wind_ned.dtype)


EFFECT_LIBRARY: dict[str, type[AbstractEffect]] = {
    "wind_bias": WindBias,
    "wind_scale": WindScale,
    "wind_shear": WindShear,
    "updraft": Updraft,
    "density": DensityFactor,
    "glide": Glide,
    "yaw_torque": YawTorque,
    "breathing": Breathing,
    "reynolds_drag": ReynoldsDrag,
    "gps_lag": MeasurementLag,
    "antenna_offset": AntennaOffset,
}


def effect_library(labels=None) -> dict[str, AbstractEffect]:
    """Fresh library effects at their "no effect" defaults, ``{label: effect}``.

    Args:
        labels: a subset of :data:`EFFECT_LIBRARY`'s labels (default all, in library order).

    Raises:
        KeyError: an unknown label (the message lists the library).
    """
    labels = list(EFFECT_LIBRARY) if labels is None else list(labels)
    unknown = [k for k in labels if k not in EFFECT_LIBRARY]
    if unknown:
        raise KeyError(f"unknown effect(s) {unknown}; the library has {list(EFFECT_LIBRARY)}")
    return {k: EFFECT_LIBRARY[k]() for k in labels}
