"""Air density models (Eqn 12 needs rho(altitude); the paper's Fig. 4 is a standard atmosphere)."""

from __future__ import annotations

import abc
import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_concrete
from .._types import Array, ArrayLike, Float
from ._table import Table1D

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


# --- Atmospheres of the day --------------------------------------------------------------
_T_FLOOR = 150.0  # K: below this the troposphere formulas are no model of real air
_SITE_H_MIN, _SITE_H_MAX = -2000.0, 11000.0  # m MSL: the troposphere the formulas assume
_SERIES_X = 1e-3  # |x| below which log1p(x)/x and expm1(x)/x use their Taylor series


def _log1p_over_x(x, xp):
    """``log1p(x) / x``, equal to 1 at x = 0 and smooth there (value and derivatives).

    The double ``where`` keeps the unused branch's NaN out of gradients; the series is
    truncated after x^5 (error below x^6/7 < 2e-19 for |x| < 1e-3).
    """
    small = xp.abs(x) < _SERIES_X
    xs = xp.where(small, 1.0, x)
    exact = xp.log1p(xs) / xs
    series = 1.0 + x * (-1.0 / 2 + x * (1.0 / 3 + x * (-1.0 / 4 + x * (1.0 / 5 - x / 6))))
    return xp.where(small, series, exact)


def _expm1_over_x(x, xp):
    """``expm1(x) / x``, equal to 1 at x = 0 and smooth there (series error < x^6/5040)."""
    small = xp.abs(x) < _SERIES_X
    xs = xp.where(small, 1.0, x)
    exact = xp.expm1(xs) / xs
    series = 1.0 + x * (1.0 / 2 + x * (1.0 / 6 + x * (1.0 / 24 + x * (1.0 / 120 + x / 720))))
    return xp.where(small, series, exact)


def isa_pressure(altitude: ArrayLike) -> np.ndarray:
    """ISA static pressure [Pa] at geometric ``altitude`` [m MSL] (NumPy, float64).

    Raises:
        ValueError: an altitude outside ISA's range, -2,000 to 20,000 m.
    """
    h = np.asarray(altitude, dtype=float)
    if np.any(~((h >= _H_MIN) & (h <= _H_MAX))):
        raise ValueError(f"isa_pressure: altitude {h.tolist()} m is outside the ISA range [{_H_MIN:.0f}, {_H_MAX:.0f}] m MSL")
    return _P0 * _pressure_ratio_exact(_geopotential(h))


def _as_float(value) -> Array:
    """Field converter: a float array (an integer elevation must not make the field integer,
    which JAX would refuse to differentiate)."""
    return jnp.asarray(value, dtype=float)


def _concrete(value) -> np.ndarray | None:
    """``value`` as a NumPy array when it is known outside a trace, else ``None``."""
    return np.asarray(value, dtype=float) if is_concrete(value) else None


class SiteAtmosphere(AbstractAtmosphere):
    """The atmosphere of the day from surface conditions: a troposphere referenced to the site.

    With ``h_s`` the site elevation, ``T_s`` and ``p_s`` the temperature and pressure measured
    there and ``L`` the lapse rate::

        T(h) = T_s + L (h - h_s)
        p(h) = p_s (T(h) / T_s) ** (-g0 / (L R))        (L != 0)
        p(h) = p_s exp(-g0 (h - h_s) / (R T_s))         (the isothermal limit, L -> 0)
        rho(h) = p(h) / (R T(h))

    with g0 = 9.80665 m/s^2 and R = 287.05287 J/(kg K) (dry air, as :class:`ISA`). Both
    pressure forms are one expression, ``p = p_s exp(-g0 (h - h_s)/(R T_s) * log1p(x)/x)``
    with ``x = L (h - h_s)/T_s``, whose ``log1p(x)/x`` factor is replaced by its Taylor series
    near ``x = 0``: no NaN at ``L = 0`` or at the site, and derivatives with respect to every
    field (``L`` included) are finite and continuous across ``L = 0``.

    Altitude: ``h`` is taken as geometric altitude with constant gravity g0, i.e. the formulas
    treat ``h - h_s`` as a geopotential height difference. The two differ by about
    ``(h^2 - h_s^2)/r0`` (r0 = 6,356,766 m): 0.5 m over the 1 km above a 1.4 km site, a density
    change of 5e-5 relative. :class:`ISA` converts to geopotential altitude, so this model
    with ISA's sea-level values differs from :class:`ISA` by up to 4e-4 relative at 5 km and
    equals it when evaluated at the geopotential altitude (tested).

    Validity: from ``max(-2,000 m, h(T = 150 K))`` to ``min(11,000 m, h(T = 150 K))`` MSL, i.e.
    the ISA troposphere's extent, cut where the linear temperature profile reaches 150 K
    (a negative lapse rate gives an upper 150 K limit, a positive one a lower limit). Outside
    it :meth:`density`, :meth:`temperature_at` and :meth:`pressure_at` are held at the
    boundary values (an ODE solve never sees a NaN) and :meth:`in_range` is false, so
    :func:`parasim_jax.simulate` flags the trajectory. ``h_min`` and ``h_max`` are this
    instance's limits (floats; -inf/inf when the fields are traced).

    Attributes:
        datum_altitude: altitude of the Z = 0 datum above mean sea level [m].
        elevation: site elevation h_s [m MSL].
        temperature: air temperature at the site T_s [K].
        pressure: static (station) pressure at the site p_s [Pa].
        lapse_rate: dT/dh [K/m] (default -0.0065, the ISA troposphere).

    Raises:
        ValueError: at construction with concrete values, when temperature or pressure is not
            finite and > 0, a field is not finite, the temperature is at or below 150 K (e.g.
            degrees Celsius passed as kelvin) or the elevation is outside -2,000..11,000 m.
    """

    datum_altitude: Float[Array, ""] = eqx.field(converter=_as_float)
    elevation: Float[Array, ""] = eqx.field(converter=_as_float)
    temperature: Float[Array, ""] = eqx.field(converter=_as_float)
    pressure: Float[Array, ""] = eqx.field(converter=_as_float)
    lapse_rate: Float[Array, ""] = eqx.field(default=_LAPSE, converter=_as_float)

    def __check_init__(self):
        units = dict(datum_altitude="m", elevation="m", temperature="K", pressure="Pa", lapse_rate="K/m")
        for name, unit in units.items():
            v = _concrete(getattr(self, name))
            if v is None:
                continue
            if not np.all(np.isfinite(v)):
                raise ValueError(f"SiteAtmosphere.{name} must be finite [{unit}], got {v.tolist()}")
            if name in ("temperature", "pressure") and np.any(v <= 0):
                raise ValueError(f"SiteAtmosphere.{name} must be > 0 [{unit}], got {v.tolist()}")
        T, h = _concrete(self.temperature), _concrete(self.elevation)
        if T is not None and np.any(T <= _T_FLOOR):
            raise ValueError(
                f"SiteAtmosphere.temperature = {T.tolist()} K is at or below the model's {_T_FLOOR:.0f} K floor "
                "(degrees Celsius passed as kelvin? SiteAtmosphere.from_surface takes temperature_c)"
            )
        if h is not None and np.any((h < _SITE_H_MIN) | (h > _SITE_H_MAX)):
            raise ValueError(
                f"SiteAtmosphere.elevation = {h.tolist()} m is outside the troposphere model's range "
                f"[{_SITE_H_MIN:.0f}, {_SITE_H_MAX:.0f}] m MSL"
            )

    @classmethod
    def from_surface(
        cls,
        elevation: float,
        temperature_c: float,
        pressure_pa: float | None = None,
        lapse_rate: float = _LAPSE,
        datum_altitude: float | None = None,
    ) -> "SiteAtmosphere":
        """The atmosphere of the day from a ground station's reading.

        Args:
            elevation: site elevation [m MSL].
            temperature_c: air temperature at the site [degrees C].
            pressure_pa: station pressure at the site [Pa] (not reduced to sea level, not an
                altimeter setting); default the ISA pressure at ``elevation``
                (:func:`isa_pressure`).
            lapse_rate: dT/dh [K/m], default -0.0065.
            datum_altitude: altitude of the Z = 0 datum [m MSL]; default ``elevation`` (Z = 0
                on the ground at the site).

        Returns:
            A :class:`SiteAtmosphere` with ``temperature = temperature_c + 273.15``.

        Raises:
            ValueError: as the constructor; also an elevation outside ISA's range when the
                pressure is defaulted.
        """
        if pressure_pa is None:
            pressure_pa = isa_pressure(elevation)
        if datum_altitude is None:
            datum_altitude = elevation
        return cls(
            datum_altitude=datum_altitude,
            elevation=elevation,
            temperature=jnp.asarray(temperature_c, dtype=float) + 273.15,
            pressure=pressure_pa,
            lapse_rate=lapse_rate,
        )

    def _limits(self):
        """The validity range ``(lo, hi)`` [m MSL] as (possibly traced) arrays."""
        L, T_s, h_s = self.lapse_rate, self.temperature, self.elevation
        h_floor = h_s + (_T_FLOOR - T_s) / jnp.where(L == 0, 1.0, L)  # where T = 150 K
        lo = jnp.where(L > 0, jnp.maximum(_SITE_H_MIN, h_floor), _SITE_H_MIN)
        hi = jnp.where(L < 0, jnp.minimum(_SITE_H_MAX, h_floor), _SITE_H_MAX)
        return lo, hi

    @property
    def h_min(self) -> float:
        """Lowest valid altitude [m MSL] (-inf when the fields are traced; the highest of a
        batch's lower limits when the fields are arrays)."""
        return float(np.max(np.asarray(self._limits()[0]))) if is_concrete(self) else -float("inf")

    @property
    def h_max(self) -> float:
        """Highest valid altitude [m MSL] (inf when the fields are traced; the lowest of a
        batch's upper limits when the fields are arrays)."""
        return float(np.min(np.asarray(self._limits()[1]))) if is_concrete(self) else float("inf")

    def in_range(self, altitude: ArrayLike) -> Array:
        """True where ``altitude`` [m MSL] is inside this instance's validity range."""
        lo, hi = self._limits()
        return (altitude >= lo) & (altitude <= hi)

    def _clip(self, altitude):
        lo, hi = self._limits()
        return jnp.clip(altitude, lo, hi)

    def temperature_at(self, altitude: ArrayLike) -> Array:
        """Air temperature [K] at ``altitude`` [m MSL] (held at the range's ends outside it)."""
        return self.temperature + self.lapse_rate * (self._clip(altitude) - self.elevation)

    def pressure_at(self, altitude: ArrayLike) -> Array:
        """Static pressure [Pa] at ``altitude`` [m MSL] (held at the range's ends outside it)."""
        dh = self._clip(altitude) - self.elevation
        x = self.lapse_rate * dh / self.temperature
        return self.pressure * jnp.exp(-_G0 * dh / (_R_AIR * self.temperature) * _log1p_over_x(x, jnp))

    def density(self, altitude: ArrayLike) -> Array:
        """Air density [kg/m^3] at ``altitude`` [m MSL], ``p / (R T)``."""
        return self.pressure_at(altitude) / (_R_AIR * self.temperature_at(altitude))

    def altitude_from_pressure(self, pressure: ArrayLike):
        """The altitude [m MSL] where the static pressure is ``pressure`` [Pa] (a barometric
        altimeter): the exact inverse of :meth:`pressure_at` inside the validity range::

            h = h_s + (T_s / L) ((p / p_s) ** (-L R / g0) - 1)     (L -> 0: h_s - (R T_s / g0) ln(p / p_s))

        evaluated as ``h_s - (R T_s/g0) ln(p/p_s) expm1(z)/z`` with ``z = -L R ln(p/p_s)/g0``,
        so the isothermal limit needs no special case. Not clipped: a pressure outside the
        range maps to the formula's altitude (NaN for ``p <= 0``).

        Args:
            pressure: static pressure(s) [Pa]: a NumPy array or Python number (with concrete
                fields the result is NumPy) or a JAX array (JAX result, differentiable).

        Returns:
            Altitude(s) [m MSL], the shape of ``pressure``.
        """
        xp = np if is_concrete((pressure, self)) and not isinstance(pressure, jax.Array) else jnp
        T_s, p_s, L, h_s = (xp.asarray(v) for v in (self.temperature, self.pressure, self.lapse_rate, self.elevation))
        with np.errstate(invalid="ignore", divide="ignore"):
            y = xp.log(xp.asarray(pressure, dtype=float) / p_s)
            z = -L * _R_AIR * y / _G0
            return h_s - (_R_AIR * T_s / _G0) * y * _expm1_over_x(z, xp)


class SoundingAtmosphere(AbstractAtmosphere):
    """Temperature and pressure tabulated against altitude, as from a radiosonde.

    Interpolation: ``T(h)`` and ``ln p(h)`` are each a straight line through the table's end
    values plus a :class:`Table1D` spline of the remainder, and ``rho = p / (R T)``.
    ``ln p`` rather than ``p`` or ``rho`` because it is nearly linear in altitude
    (``d ln p/dh = -g/(R T)``), so the spline has little to bend, and because density from the
    interpolated ``p`` and ``T`` stays consistent with the gas law and with the tabulated
    pressure and temperature at every row; density interpolated directly would not. The line
    is taken out because :class:`Table1D` splines have zero end slopes (for a C1 hold outside
    the table): a plain spline of ``ln p`` would bend to zero slope in the first and last
    interval and miss the density there by about ``0.15 h g/(R T)`` (0.5 % at 300 m spacing),
    where the remainder's spline misses by a small fraction of that (see
    ``tests/test_site_atmosphere.py``). The price: the density is continuous at the table's
    ends but its slope jumps there, from the data's to zero.

    Outside the table ``T`` and ``p`` (so ``rho``) are held at the end values; :meth:`in_range`
    is true within ``margin`` of the table (``h_min = altitude[0] - margin``, ``h_max =
    altitude[-1] + margin``), so :func:`parasim_jax.simulate` flags a trajectory that goes
    further.

    Build with :meth:`from_table` (or :func:`parasim_jax.read_sounding`).

    Attributes:
        datum_altitude: altitude of the Z = 0 datum above mean sea level [m].
        temperature_ends: ``(T[0], T[-1])`` [K], the line's end values.
        log_pressure_ends: ``(ln p[0], ln p[-1])`` [ln Pa].
        temperature_rest: spline of ``T - line`` [K] against altitude [m MSL].
        log_pressure_rest: spline of ``ln p - line`` [-] against altitude [m MSL].
        margin: how far outside the table the model is still in range [m] (static).
    """

    datum_altitude: Float[Array, ""] = eqx.field(converter=_as_float)
    temperature_ends: Float[Array, "2"]
    log_pressure_ends: Float[Array, "2"]
    temperature_rest: Table1D
    log_pressure_rest: Table1D
    margin: float = eqx.field(static=True, default=100.0)

    @classmethod
    def from_table(
        cls,
        altitude: ArrayLike,
        temperature: ArrayLike,
        pressure: ArrayLike,
        datum_altitude: float,
        margin: float = 100.0,
        name: str = "sounding",
    ) -> "SoundingAtmosphere":
        """Build from table columns.

        Args:
            altitude: altitudes [m MSL], strictly increasing, at least 2.
            temperature: air temperatures [K], > 0.
            pressure: static pressures [Pa], > 0 and strictly decreasing with altitude.
            datum_altitude: altitude of the Z = 0 datum [m MSL].
            margin: in-range distance outside the table [m], >= 0.
            name: used in error messages.

        Raises:
            ValueError: mismatched lengths, fewer than 2 rows, unsorted or duplicate
                altitudes, a non-finite value, a temperature or pressure <= 0 or a pressure that
                does not fall with altitude (naming the 0-based index), a negative margin.
        """
        concrete = is_concrete((altitude, temperature, pressure))
        xp = np if concrete else jnp
        h, T, p = (xp.asarray(v, dtype=float) for v in (altitude, temperature, pressure))
        if h.ndim != 1 or h.shape[0] < 2 or T.shape != h.shape or p.shape != h.shape:
            raise ValueError(
                f"{name}: altitude, temperature and pressure must be 1-D of one length >= 2, "
                f"got shapes {h.shape}, {T.shape}, {p.shape}"
            )
        if not (margin >= 0 and math.isfinite(margin)):
            raise ValueError(f"{name}: margin must be finite and >= 0 [m], got {margin}")
        if concrete:
            for label, v, unit in (("temperature", T, "K"), ("pressure", p, "Pa")):
                bad = np.flatnonzero(~(np.isfinite(v) & (v > 0)))
                if bad.size:
                    raise ValueError(f"{name}: {label} must be finite and > 0 [{unit}], got {v[bad[0]]} at index {bad[0]}")
            bad = np.flatnonzero(np.diff(p) >= 0)
            if bad.size:
                i = int(bad[0])
                raise ValueError(
                    f"{name}: pressure must fall with altitude, got {p[i]} Pa at {h[i]} m and {p[i + 1]} Pa at "
                    f"{h[i + 1]} m (indices {i}, {i + 1})"
                )
        logp = xp.log(p)
        frac = (h - h[0]) / (h[-1] - h[0])
        T_rest = T - (T[0] + (T[-1] - T[0]) * frac)
        logp_rest = logp - (logp[0] + (logp[-1] - logp[0]) * frac)
        return cls(
            datum_altitude=datum_altitude,
            temperature_ends=jnp.asarray(xp.stack([T[0], T[-1]])),
            log_pressure_ends=jnp.asarray(xp.stack([logp[0], logp[-1]])),
            temperature_rest=Table1D.from_points(h, T_rest, name=f"{name} altitudes"),
            log_pressure_rest=Table1D.from_points(h, logp_rest, name=f"{name} altitudes"),
            margin=float(margin),
        )

    @property
    def altitudes(self) -> Array:
        """The table's altitudes [m MSL]."""
        return self.temperature_rest.x

    @property
    def h_min(self) -> float:
        """Lowest in-range altitude [m MSL]: the table's first altitude less the margin."""
        x = self.altitudes
        return float(np.asarray(x[0])) - self.margin if is_concrete(x) else -float("inf")

    @property
    def h_max(self) -> float:
        """Highest in-range altitude [m MSL]: the table's last altitude plus the margin."""
        x = self.altitudes
        return float(np.asarray(x[-1])) + self.margin if is_concrete(x) else float("inf")

    def in_range(self, altitude: ArrayLike) -> Array:
        """True where ``altitude`` [m MSL] is within ``margin`` of the table."""
        x = self.altitudes
        return (altitude >= x[0] - self.margin) & (altitude <= x[-1] + self.margin)

    def _line(self, ends, altitude):
        x = self.altitudes
        hc = jnp.clip(altitude, x[0], x[-1])
        return ends[0] + (ends[1] - ends[0]) * (hc - x[0]) / (x[-1] - x[0])

    def temperature_at(self, altitude: ArrayLike) -> Array:
        """Air temperature [K] at a scalar ``altitude`` [m MSL] (vmap for arrays)."""
        return self._line(self.temperature_ends, altitude) + self.temperature_rest(altitude)

    def pressure_at(self, altitude: ArrayLike) -> Array:
        """Static pressure [Pa] at a scalar ``altitude`` [m MSL] (vmap for arrays)."""
        return jnp.exp(self._line(self.log_pressure_ends, altitude) + self.log_pressure_rest(altitude))

    def density(self, altitude: ArrayLike) -> Array:
        """Air density [kg/m^3] at a scalar ``altitude`` [m MSL], ``p / (R T)`` (vmap for arrays)."""
        return self.pressure_at(altitude) / (_R_AIR * self.temperature_at(altitude))
