"""Air density models (Eqn 12 needs rho(altitude); the paper's Fig. 4 is a standard atmosphere)."""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._types import Array, ArrayLike, Float

# ISO 2533:1975 / U.S. Standard Atmosphere 1976 constants
_G0 = 9.80665  # m/s^2
_R_AIR = 287.05287  # J/(kg K), specific gas constant of dry air (R* / M0)
_T0 = 288.15  # K at sea level
_P0 = 101325.0  # Pa at sea level
_LAPSE = -0.0065  # K/m, troposphere (0-11 km geopotential)
_H_TROPOPAUSE = 11000.0  # m
_T_TROPOPAUSE = _T0 + _LAPSE * _H_TROPOPAUSE  # 216.65 K
_P_TROPOPAUSE = _P0 * (_T_TROPOPAUSE / _T0) ** (-_G0 / (_LAPSE * _R_AIR))  # 22632.1 Pa
_H_MIN, _H_MAX = -2000.0, 20000.0  # geometric range of the model as implemented (ISO tables start at -2 km)
_R_EARTH = 6356766.0  # m, effective Earth radius for geopotential altitude (US Std. Atm. 1976)


def _geopotential(h):
    return _R_EARTH * h / (_R_EARTH + h)


_H_GEO_MIN, _H_GEO_MAX = _geopotential(_H_MIN), _geopotential(_H_MAX)
_K_TROP = -_G0 / (_LAPSE * _R_AIR)  # pressure exponent of the troposphere, 5.2559
_K_STRAT = -_G0 / (_R_AIR * _T_TROPOPAUSE)  # 1/m, isothermal layer


def _pressure_ratio_exact(h):
    """p/P0 at geopotential altitude ``h`` [m] by the layer formulas (NumPy, float64)."""
    h = np.asarray(h, dtype=float)
    trop = (1.0 + _LAPSE * np.minimum(h, _H_TROPOPAUSE) / _T0) ** _K_TROP
    strat = (_P_TROPOPAUSE / _P0) * np.exp(_K_STRAT * (np.maximum(h, _H_TROPOPAUSE) - _H_TROPOPAUSE))
    return np.where(h > _H_TROPOPAUSE, strat, trop)


class _Polynomial:
    """A Chebyshev interpolant of ``f`` on ``[a, b]``, evaluated by Horner's rule in JAX.

    ``x ** 5.26`` and ``exp`` cost two transcendental calls per density evaluation, about a
    fifth of the vector field's time on the CPU; both layers' pressure profiles are analytic
    on their intervals, so a degree-``deg`` interpolant reproduces them to rounding.
    """

    def __init__(self, f, a: float, b: float, deg: int):
        cheb = np.polynomial.Chebyshev.interpolate(f, deg, domain=[a, b])
        self.coef = tuple(float(c) for c in cheb.convert(kind=np.polynomial.Polynomial, domain=[a, b]).coef[::-1])
        self.centre, self.half = 0.5 * (a + b), 0.5 * (b - a)

    def __call__(self, x):
        s = (x - self.centre) / self.half
        out = self.coef[0]
        for c in self.coef[1:]:
            out = out * s + c
        return out


# p/P0 of the two layers on their geopotential intervals (relative error < 1e-15, tested)
_TROPOSPHERE = _Polynomial(_pressure_ratio_exact, _H_GEO_MIN, _H_TROPOPAUSE, 10)
_STRATOSPHERE = _Polynomial(_pressure_ratio_exact, _H_TROPOPAUSE, _H_GEO_MAX, 12)


class AbstractAtmosphere(eqx.Module):
    """Air density as a function of geometric altitude above the Z = 0 datum.

    Subclasses implement :meth:`density`. ``datum_altitude`` [m] is the altitude of the NED
    origin (Z = 0) above mean sea level, so ``altitude = datum_altitude - Z``.
    """

    datum_altitude: eqx.AbstractVar[Float[Array, ""]]
    h_min: ClassVar[float] = -float("inf")
    h_max: ClassVar[float] = float("inf")

    @abc.abstractmethod
    def density(self, altitude: ArrayLike) -> Array:
        """Air density [kg/m^3] at ``altitude`` [m above mean sea level]."""

    def altitude(self, Z: ArrayLike) -> Array:
        """Altitude above mean sea level [m] of a point with inertial down-coordinate ``Z``."""
        return self.datum_altitude - Z

    def in_range(self, altitude: ArrayLike) -> Array:
        return (altitude >= self.h_min) & (altitude <= self.h_max)


class ISA(AbstractAtmosphere):
    """International Standard Atmosphere (ISO 2533:1975), troposphere and lower stratosphere.

    Valid from -2,000 m to 20,000 m geometric altitude, converted to geopotential altitude
    ``H = r0 h / (r0 + h)`` (r0 = 6,356,766 m) for the layer formulas. Density is
    rho = p / (R T) with T = T0 + L h below 11 km (L = -6.5 K/km) and isothermal above.
    Outside the range the density is held at the boundary value (so an ODE solve never sees a
    NaN); :func:`parasim_jax.simulate` reports such a trajectory with a status code and
    rejects an initial state outside the range.

    Attributes:
        datum_altitude: altitude of the Z = 0 datum above mean sea level [m].
        temperature_offset: ISA + dT day [K] (pressure profile kept standard, as in
            "ISA+15" performance tables).
    """

    datum_altitude: Float[Array, ""] = eqx.field(default=0.0, converter=jnp.asarray)
    temperature_offset: Float[Array, ""] = eqx.field(default=0.0, converter=jnp.asarray)
    h_min: ClassVar[float] = _H_MIN
    h_max: ClassVar[float] = _H_MAX

    def density(self, altitude: ArrayLike) -> Array:
        h = _geopotential(jnp.clip(altitude, _H_MIN, _H_MAX))
        h_trop = jnp.minimum(h, _H_TROPOPAUSE)
        strat = h > _H_TROPOPAUSE
        # p = P0 (T/T0)^(-g0/(L R)) below the tropopause, P_11 exp(-g0 (h - 11 km)/(R T_11))
        # above: evaluated as polynomials that match the formulas to rounding (see _Polynomial)
        p = _P0 * jnp.where(strat, _STRATOSPHERE(jnp.maximum(h, _H_TROPOPAUSE)), _TROPOSPHERE(h_trop))
        T = jnp.where(strat, _T_TROPOPAUSE, _T0 + _LAPSE * h_trop) + self.temperature_offset
        return p / (_R_AIR * T)

    def temperature(self, altitude: ArrayLike) -> Array:
        """Air temperature [K] at ``altitude`` [m above mean sea level]."""
        h = _geopotential(jnp.clip(altitude, _H_MIN, _H_MAX))
        return jnp.where(h > _H_TROPOPAUSE, _T_TROPOPAUSE, _T0 + _LAPSE * h) + self.temperature_offset


class ConstantDensity(AbstractAtmosphere):
    """A uniform atmosphere of density ``rho`` [kg/m^3] (for tests and wind-tunnel-like cases)."""

    rho: Float[Array, ""] = eqx.field(default=1.225, converter=jnp.asarray)
    datum_altitude: Float[Array, ""] = eqx.field(default=0.0, converter=jnp.asarray)

    def density(self, altitude: ArrayLike) -> Array:
        return jnp.broadcast_to(self.rho, jnp.shape(altitude))
