"""Wind inputs, given in the inertial NED frame (m/s, components toward north, east, down).

Tables are C2 cubic splines (zero end slopes, held constant outside the table) so that an
adaptive step-size controller never meets a kink. The vector field rotates the wind into
body axes (Eqn 8).
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._checks import is_concrete
from .._types import Array, ArrayLike, Float
from ._table import Table1D


class AbstractWind(eqx.Module):
    """Wind velocity of the air mass in NED axes [m/s] at time ``t`` [s] and position ``xyz``."""

    @abc.abstractmethod
    def __call__(self, t: ArrayLike, position_ned: Float[Array, "3"]) -> Float[Array, "3"]:
        """Return ``(wind_x, wind_y, wind_z)``: velocity of the air towards N, E, down [m/s]."""


def _as_velocities(values, n: int, name: str) -> Array:
    xp = np if is_concrete(values) else jnp  # NumPy for concrete tables: no JAX dispatch at construction
    v = xp.asarray(values, dtype=float)
    if v.ndim == 2 and v.shape == (n, 2):
        v = xp.concatenate([v, xp.zeros((n, 1), v.dtype)], axis=1)
    if v.shape != (n, 3):
        raise ValueError(f"{name}: wind values must have shape ({n}, 2) or ({n}, 3) (N, E[, down] m/s), got {v.shape}")
    if is_concrete(v) and not np.all(np.isfinite(np.asarray(v))):
        raise ValueError(f"{name}: wind values contain NaN or inf")
    return v


class ConstantWind(AbstractWind):
    """A uniform, steady wind ``velocity = (north, east, down)`` [m/s] (default: still air)."""

    velocity: Float[Array, "3"] = eqx.field(default=(0.0, 0.0, 0.0), converter=lambda v: jnp.asarray(v, dtype=float))

    def __check_init__(self):
        if jnp.shape(self.velocity) != (3,):
            raise ValueError(f"ConstantWind.velocity must be a 3-vector (N, E, down) [m/s], got shape {jnp.shape(self.velocity)}")

    def __call__(self, t, position_ned):
        return self.velocity


class TimeTableWind(AbstractWind):
    """Wind tabulated against time, as recorded by a ground or drop-sonde station.

    Build with :meth:`from_table`. Outside the table the wind is held at the end values.
    """

    table: Table1D

    @classmethod
    def from_table(cls, times: ArrayLike, velocities: ArrayLike) -> "TimeTableWind":
        """Args: ``times`` [s] strictly increasing, ``velocities`` ``(n, 2|3)`` [m/s] (N, E[, down]).

        Raises:
            ValueError: unsorted or duplicate times, wrong shapes, NaN values.
        """
        times = np.asarray(times, dtype=float) if is_concrete(times) else jnp.asarray(times, dtype=float)
        return cls(Table1D.from_points(times, _as_velocities(velocities, times.shape[0], "TimeTableWind"), name="TimeTableWind times"))

    def __call__(self, t, position_ned):
        return self.table(t)


class AltitudeTableWind(AbstractWind):
    """Wind tabulated against altitude above the Z = 0 datum (``altitude = -Z``), as a wind profile.

    Build with :meth:`from_table`. Outside the table the wind is held at the end values.
    """

    table: Table1D

    @classmethod
    def from_table(cls, altitudes: ArrayLike, velocities: ArrayLike) -> "AltitudeTableWind":
        """Args: ``altitudes`` [m above the datum] strictly increasing, ``velocities`` ``(n, 2|3)``.

        Raises:
            ValueError: unsorted or duplicate altitudes, wrong shapes, NaN values.
        """
        altitudes = np.asarray(altitudes, dtype=float) if is_concrete(altitudes) else jnp.asarray(altitudes, dtype=float)
        return cls(
            Table1D.from_points(
                altitudes, _as_velocities(velocities, altitudes.shape[0], "AltitudeTableWind"), name="AltitudeTableWind altitudes"
            )
        )

    def __call__(self, t, position_ned):
        return self.table(-position_ned[2])
