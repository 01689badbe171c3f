"""The library of candidate physical effects the missing-physics search tries.

Every class is a small :class:`AbstractEffect` whose estimable fields are listed in its
``parameters`` table with units and bounds; the field defaults mean "no effect", so adding
an effect at its defaults leaves every prediction unchanged (tested). Each docstring says
which physics the effect stands for and what signature it leaves in position/velocity data.

The labels of :data:`EFFECT_CLASSES` (``wind_bias``, ...) become the parameter prefixes
(``wind_bias.north``) of :func:`parasim_jax.effect_parameters`. Two names, two kinds of value:
:data:`EFFECT_CLASSES` maps each label to the effect's *class*; :func:`effect_library` returns
fresh *instances* at their "no effect" defaults (what :func:`parasim_jax.diagnose` takes).
:data:`EFFECT_LIBRARY` is the old name of :data:`EFFECT_CLASSES` (the same dict).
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
    #: channels whose residual spectrum sets the period in :func:`parasim_jax.diagnose`
    period_channels: ClassVar[tuple] = ("Z", "Zdot")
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


class UpdraftLayer(AbstractEffect):
    """A vertical wind confined to a height layer: ``strength x s(h)`` upward (positive = rising air).

    Physics: a thermal, a lee-wave band, a sinking layer under an inversion -- vertical air
    motion that the parachute meets only over part of its descent. ``h = -Z`` is the height
    above the ``Z = 0`` datum [m]; the layer spans ``centre -/+ thickness / 2`` with logistic
    edges of width ``edge_width`` ``d`` [m] (not estimated, default 10 m)::

        s(h) = sigma((h - h_lo) / d) - sigma((h - h_hi) / d),   h_lo/hi = centre -/+ thickness / 2

    (``sigma`` the logistic function): ``s`` rises from 10 % to 90 % over ``2 ln 9 d`` (44 m
    at the default) around each nominal edge, is 1/2 there when ``thickness >> d``, and its
    integral over height is exactly ``thickness`` whatever ``d``. The profile is smooth, so
    the adaptive solver meets no kink and every parameter has a derivative everywhere. A
    layer thinner than about ``4 d`` never reaches full strength (peak ``s`` = 0.46 at
    ``thickness = 2 d``).

    Signature: in near-steady descent the ground descent rate is reduced by ``strength``
    (the air-relative descent is unchanged) while the parachute is inside the layer and not
    elsewhere, with transitions at the layer's edges (lagging by the vertical velocity time
    constant ``(m + A33) V / (2 m g)``, 0.74 s for the G-12, i.e. 5-7 m of height); the
    height error ramps up through the
    layer and then stays constant. A layer covering the whole descent is the uniform
    :class:`Updraft`, which a drag-coefficient change mimics; a layer is told from them by
    its edges. A layer of rising air also looks much like a drag coefficient that changes
    with height there (e.g. :class:`ReynoldsDrag` over a short stretch), only without its
    density dependence.

    At ``strength = 0`` (the "no effect" default) the effect is exactly nothing, and the
    data then carry no information on ``centre`` and ``thickness`` (their derivatives are
    exactly 0): a search that starts there must start ``centre`` (and ``thickness``) at
    several values across the descent's height range.

    Attributes:
        strength: upward air velocity inside the layer [m/s].
        centre: the layer's mid-height above the datum [m].
        thickness: the layer's depth between its half-strength edges [m].
        edge_width: the logistic scale of the edges [m]; not estimated.
    """

    strength: Float[Array, ""] = _scalar()
    centre: Float[Array, ""] = _scalar(1000.0)
    thickness: Float[Array, ""] = _scalar(300.0)
    edge_width: Float[Array, ""] = _scalar(10.0)
    parameters: ClassVar[dict] = {
        "strength": ("m/s", -3.0, 3.0, "upward air velocity inside the layer"),
        "centre": ("m", 0.0, 3000.0, "height of the layer's middle above the datum"),
        "thickness": ("m", 20.0, 1500.0, "depth of the layer between its half-strength edges"),
    }

    def profile(self, height: Array) -> Array:
        """The layer's shape ``s(h)`` (dimensionless, 0 outside, ~1 inside) at ``height`` [m] above the datum."""
        half = 0.5 * self.thickness
        d = self.edge_width
        return jax.nn.sigmoid((height - self.centre + half) / d) - jax.nn.sigmoid((height - self.centre - half) / d)

    @staticmethod
    def refit_starts(heights) -> list[dict]:
        """Starts of a refit from "no effect" (where the centre and thickness are not
        identifiable): centres at the 20, 40, 60 and 80 % quantiles of the data's heights
        [m], each a quarter of the height range thick (used by :func:`parasim_jax.diagnose`)."""
        h = np.asarray(heights, dtype=float)
        span = float(np.max(h) - np.min(h))
        return [{"centre": float(np.quantile(h, q)), "thickness": max(span / 4, 20.0)} for q in (0.2, 0.4, 0.6, 0.8)]

    def modify_wind(self, t, state, wind_ned):
        up = self.strength * self.profile(-state[11])
        return wind_ned + jnp.stack([jnp.zeros_like(up), jnp.zeros_like(up), -up]).astype(wind_ned.dtype)


class Coning(AbstractEffect):
    """A periodic horizontal force: coning, circling or a sustained swing at period ``T``.

    ``F_NED = qbar S_ref (a_n cos wt + b_n sin wt,  a_e cos wt + b_e sin wt,  0)``, ``w = 2 pi / T``,
    rotated into body axes and acting at the canopy (``R_CB``), with ``t`` the simulation time.

    Physics: a canopy that cones or circles tilts its lift vector round the vertical, and a
    system that keeps swinging along one line (payload oscillation, a pumping canopy)
    pushes back and forth along it. Writing ``F_n + i F_e = c+ e^{iwt} + c- e^{-iwt}``, the
    pair ``c+ = ((a_n + b_e) + i (a_e - b_n)) / 2`` is a force rotating from north to east
    (clockwise seen from above) and ``c- = ((a_n - b_e) + i (a_e + b_n)) / 2`` one rotating
    the other way: ``a_n = b_e, b_n = -a_e`` is a pure circling (north and east forces in
    quadrature), ``b_n = b_e = 0`` a swing along ``(a_n, a_e)`` (in phase), and any ellipse in
    between is a sum of the two. The force is the canopy's aerodynamic lift, so like
    :class:`Glide` it acts at the canopy and also tilts the system a little (a moment
    ``R_CB x F``); horizontal in NED, whatever the attitude, so the four coefficients do not
    depend on the fitted heading. The ``period`` [s] is not estimated (default 12 s): set it
    from the residual spectrum (``eqx.tree_at(lambda e: e.period, effect, T)``), like
    :class:`Breathing`'s.

    Signature: a horizontal ground-velocity oscillation at period ``T``, each component of
    amplitude about ``|C| V / C_d / sqrt(1 + (w tau)^2)`` (``|C| = hypot(a, b)``, ``tau = (m +
    A11) V / (m g)`` the horizontal velocity time constant, 1.2 s for the G-12; see
    :meth:`velocity_amplitude`) lagging the force by ``atan(w tau)``, and a position loop of
    ``T / (2 pi)`` times that. That first-order estimate leaves out the model's own pendulum
    mode (period about 8 s for the G-12, damped), so it holds for ``T`` well above it: in
    still air the G-12's simulated amplitude is up to 1.5 % below it at ``T = 40`` s, 3.5 % at
    30 s, 6 % at 25 s and 27 % at 15 s. The descent rate changes only to second order. It is
    confused with a periodic wind error (gusts at that period give the same ground-velocity
    signature) and, for a record shorter than about a period, with a wind bias or shear; a
    vertical oscillation belongs to :class:`Breathing`.

    Attributes:
        north_cos, north_sin, east_cos, east_sin: ``a_n, b_n, a_e, b_e`` (force / (qbar S_ref)).
        period: ``T`` [s]; not estimated.
    """

    north_cos: Float[Array, ""] = _scalar()
    north_sin: Float[Array, ""] = _scalar()
    east_cos: Float[Array, ""] = _scalar()
    east_sin: Float[Array, ""] = _scalar()
    period: Float[Array, ""] = _scalar(12.0)
    #: channels whose residual spectrum sets the period in :func:`parasim_jax.diagnose`
    period_channels: ClassVar[tuple] = ("X", "Y", "Xdot", "Ydot")
    #: The box, +-2 for each coefficient, is wide on purpose: the force is relative to
    #: ``qbar S_ref``, so the size a motion needs scales with the canopy's ``C_d`` (the velocity
    #: amplitude is about ``|C| V / C_d``). For the G-12 (``C_d`` about 0.8) a coefficient of 0.1
    #: already swings the velocity by about 1 m/s; the bundled real log (a rocket under its main,
    #: ``C_d,eff`` about 2.7) swings by 4 m/s at 25 s, which needs about 1.3. The earlier box of
    #: +-0.2 could not hold it: the diagnosis's coning refit of that log ended on the bound.
    parameters: ClassVar[dict] = {
        "north_cos": ("-", -2.0, 2.0, "northward force coefficient, cosine part"),
        "north_sin": ("-", -2.0, 2.0, "northward force coefficient, sine part"),
        "east_cos": ("-", -2.0, 2.0, "eastward force coefficient, cosine part"),
        "east_sin": ("-", -2.0, 2.0, "eastward force coefficient, sine part"),
    }

    def __check_init__(self):
        try:
            T = float(self.period)
        except Exception:  # traced: not checked
            return
        if not (np.isfinite(T) and T > 0):
            raise ValueError(f"Coning.period must be a positive number of seconds, got {T}")

    def coefficients_ned(self, t) -> Array:
        """The NED force coefficient ``F_NED / (qbar S_ref)`` at time ``t`` [s], shape ``(3,)``."""
        w = 2.0 * jnp.pi * t / self.period
        c, s = jnp.cos(w), jnp.sin(w)
        n = self.north_cos * c + self.north_sin * s
        return jnp.stack([n, self.east_cos * c + self.east_sin * s, jnp.zeros_like(n)])

    def circling(self) -> tuple[Array, Array]:
        """``(|c+|, |c-|)``: the force coefficients rotating north-to-east (clockwise seen from
        above) and east-to-north; equal for a swing along a line, one of them 0 for a circling."""
        cw = 0.5 * jnp.hypot(self.north_cos + self.east_sin, self.east_cos - self.north_sin)
        ccw = 0.5 * jnp.hypot(self.north_cos - self.east_sin, self.east_cos + self.north_sin)
        return cw, ccw

    def velocity_amplitude(self, speed, drag_coefficient, time_constant=0.0) -> tuple[Array, Array]:
        """First-order ``(north, east)`` amplitudes [m/s] of the horizontal velocity oscillation.

        The horizontal force ``C qbar S_ref`` against the horizontal drag of an air-relative
        drift ``dv`` (``qbar S_ref C_d dv / V``) gives ``(m + A11) d(dv)/dt = qbar S_ref (C -
        C_d dv / V)``: a first-order lag with gain ``V / C_d`` and time constant ``tau = (m +
        A11) V / (m g)``, so ``|dv| = hypot(a, b) V / C_d / sqrt(1 + (w tau)^2)``. It leaves
        out the pendulum mode, so it overestimates the amplitude where ``T`` nears the
        pendulum period (see the class docstring).

        Args:
            speed: the descent speed ``V`` [m/s].
            drag_coefficient: ``C_d`` at the trim angle of attack.
            time_constant: ``tau`` [s] (default 0: the quasi-steady amplitude, ``T >> tau``).
        """
        w = 2.0 * jnp.pi / self.period
        gain = speed / drag_coefficient / jnp.sqrt(1.0 + (w * time_constant) ** 2)
        return gain * jnp.hypot(self.north_cos, self.north_sin), gain * jnp.hypot(self.east_cos, self.east_sin)

    def force_moment(self, t, state, fc, system):
        F_ned = fc.qbar * system.S_ref * self.coefficients_ned(t).astype(state.dtype)
        F = fc.dcm[0] * F_ned[0] + fc.dcm[1] * F_ned[1]  # dcm^T F_ned (F_ned has no down component)
        return F, jnp.cross(system.R_CB, F)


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


#: The candidate effects' CLASSES by label (the parameter prefix), in the order they are
#: reported: ``{label: class}``. :func:`effect_library` gives instances instead.
EFFECT_CLASSES: dict[str, type[AbstractEffect]] = {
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
    "updraft_layer": UpdraftLayer,
    "coning": Coning,
}

#: The old name of :data:`EFFECT_CLASSES`, kept for compatibility: the same dict object
#: (``{label: class}``, classes not instances; :func:`effect_library` gives instances).
EFFECT_LIBRARY: dict[str, type[AbstractEffect]] = EFFECT_CLASSES


def effect_library(labels=None) -> dict[str, AbstractEffect]:
    """Fresh library effects, INSTANCES at their "no effect" defaults: ``{label: effect}``.

    The instances of the classes in :data:`EFFECT_CLASSES` (``{label: class}``; its old name
    :data:`EFFECT_LIBRARY`), e.g. for :func:`parasim_jax.diagnose`'s candidates.

    Args:
        labels: a subset of :data:`EFFECT_CLASSES`' labels (default all, in library order).

    Raises:
        KeyError: an unknown label (the message lists the library).
    """
    labels = list(EFFECT_CLASSES) if labels is None else list(labels)
    unknown = [k for k in labels if k not in EFFECT_CLASSES]
    if unknown:
        raise KeyError(f"unknown effect(s) {unknown}; the library has {list(EFFECT_CLASSES)}")
    return {k: EFFECT_CLASSES[k]() for k in labels}
