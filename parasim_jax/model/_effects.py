"""The extension point: extra physics added to Eqns 1-2 without editing the core equations.

An effect is an equinox Module whose fields are its parameters (arrays, so they can be
estimated, vmapped and differentiated). Parameter defaults must mean "no effect".
Override any of the four hooks; the defaults do nothing.

An effect that is meant to be estimated declares its estimable fields in the class variable
``parameters`` (``{field: (unit, lower, upper, description)}``); the field's default is the
value that means "no effect", and :func:`parasim_jax.effect_parameters` turns the table into
named estimation parameters ``<label>.<field>``.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from .._types import Array, Float
from ._aero import FlightConditions
from ._system import ParachuteSystem


class AbstractEffect(eqx.Module):
    """Base class of all effects (built-in and user-written).

    Hooks, all pure and jittable:

    * :meth:`force_moment` -- extra force and moment about B in body axes, added to the
      left-hand sides' forcing in Eqns 1-2.
    * :meth:`modify_wind` -- change the NED wind before it enters Eqn 8 (e.g. an updraft,
      a wind-measurement scale error).
    * :meth:`modify_density` -- change the air density (e.g. a non-standard day); it
      enters the drag, the aerodynamic moment and the apparent masses.
    * :meth:`modify_outputs` -- change the predicted output channels (e.g. a GPS lag).

    Class variable ``parameters``: ``{field: (unit, lower, upper, description)}`` of the
    fields that may be estimated (bounds in physical units; the field's default, which must
    lie inside them, means "no effect").

    Example::

        class Glide(AbstractEffect):
            lift_coefficient: Float[Array, ""] = eqx.field(default=0.0, converter=jnp.asarray)

            parameters: ClassVar[dict] = {}

    def force_moment(self, t, state, fc, system):
                # lift perpendicular to the air velocity, in the body x-z plane
                lift_dir = jnp.array([fc.v_air[2], 0.0, -fc.v_air[0]])
                F = self.lift_coefficient * fc.qbar * system.S_ref * lift_dir / (fc.airspeed + 1e-9)
                return F, jnp.zeros(3)
    """

    parameters: ClassVar[dict] = {}

    def force_moment(
        self, t: Array, state: Float[Array, "12"], fc: FlightConditions, system: ParachuteSystem
    ) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
        """Extra body-axis force [N] and moment about B [N m]. Default: none."""
        return jnp.zeros(3, dtype=state.dtype), jnp.zeros(3, dtype=state.dtype)

    def modify_wind(self, t: Array, state: Float[Array, "12"], wind_ned: Float[Array, "3"]) -> Float[Array, "3"]:
        """Return the NED wind the parachute actually meets. Default: unchanged."""
        return wind_ned

    def modify_density(self, t: Array, state: Float[Array, "12"], altitude: Array, rho: Array) -> Array:
        """Return the air density [kg/m^3] the parachute actually meets. Default: unchanged."""
        return rho

    def modify_outputs(self, ts: Array, states: Float[Array, "n 12"], outputs: dict) -> dict:
        """Return the predicted output channels (dict of ``(n,)`` arrays). Default: unchanged."""
        return outputs
