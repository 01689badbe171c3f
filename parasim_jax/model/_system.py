"""The parachute system as data: mass, geometry and aerodynamic tables (no code paths)."""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._checks import all_positive, check_positive, is_concrete
from .._types import Array, Float
from ._table import Table1D

STANDARD_GRAVITY = 9.80665  # m/s^2 (ISO 2533 / CGPM 1901)


class ParachuteSystem(eqx.Module):
    """A fully deployed, axisymmetric parachute-payload system (the paper's Eqns 1-15).

    Body axes (Fig. 2 of the paper): origin B on the symmetry axis, z along the axis from the
    canopy towards the payload, x and y completing a right-handed frame. Inertias are about B.

    Attributes:
        mass: total mass m of canopy, lines and payload [kg].
        Ixx, Iyy, Izz: principal moments of inertia about B [kg m^2].
        J1: first mass moment sum(m_i z_i) about B along body z (Eqn 3) [kg m].
        R_p: inflated canopy radius [m] (apparent mass, Eqn 5).
        l_SL: suspension-line length projected on the symmetry axis [m] (Eqn 5b).
        S_ref: aerodynamic reference area [m^2] (Eqns 12, 14).
        c_ref: aerodynamic reference length [m] (Eqn 14).
        R_CB: canopy centroid C relative to B, body axes [m] (Eqn 15).
        R_DB: mass centre D relative to B, body axes [m] (Eqn 15).
        cd_table: C_d*(alpha_T), alpha_T in rad (Fig. 5), an even table.
        cm_table: C_m*(alpha), alpha in rad (Fig. 6), an odd table. Sign convention: positive
            C_m* at positive alpha gives a positive (restoring) pitching moment M_y; see
            :func:`parasim_jax.aero_forces_moments` for the matching roll convention.
        gravity: gravitational acceleration g [m/s^2].

    Raises:
        ValueError: at construction, when a mass, inertia, area, length or radius is not
            finite and positive, or an arm is not a 3-vector. (Traced values are checked
            by :func:`parasim_jax.simulate` with ``eqx.error_if`` in the caller's program, and
            by the cost functions through :meth:`valid`.)
    """

    mass: Float[Array, ""]
    Ixx: Float[Array, ""]
    Iyy: Float[Array, ""]
    Izz: Float[Array, ""]
    J1: Float[Array, ""]
    R_p: Float[Array, ""]
    l_SL: Float[Array, ""]
    S_ref: Float[Array, ""]
    c_ref: Float[Array, ""]
    R_CB: Float[Array, "3"]
    R_DB: Float[Array, "3"]
    cd_table: Table1D
    cm_table: Table1D
    gravity: Float[Array, ""] = eqx.field(default=STANDARD_GRAVITY)

    def __check_init__(self):
        for name in _POSITIVE_FIELDS:
            check_positive(name, getattr(self, name), where="ParachuteSystem")
        for name in ("R_CB", "R_DB"):
            arm = getattr(self, name)
            if jnp.shape(arm) != (3,):
                raise ValueError(f"ParachuteSystem.{name} must be a 3-vector [m], got shape {jnp.shape(arm)}")
            if is_concrete(arm) and not np.all(np.isfinite(np.asarray(arm))):
                raise ValueError(f"ParachuteSystem.{name} must be finite, got {np.asarray(arm)!r}")
        if is_concrete(self.J1) and not np.isfinite(np.asarray(self.J1)):
            raise ValueError(f"ParachuteSystem.J1 must be finite, got {self.J1!r}")

    def checked(self) -> "ParachuteSystem":
        """Return self with value checks attached, for use inside ``jit``.

        Concrete values are checked at once (``ValueError``) and returned as they are; traced
        ones get an ``eqx.error_if`` each, a host callback that keeps the program that holds
        it out of the persistent compilation cache (see :mod:`parasim_jax._checks`).
        """
        values = [getattr(self, name) for name in _POSITIVE_FIELDS]
        if is_concrete(values):  # the fast path (simulate calls this on every call): all good?
            arr = [np.asarray(v) for v in values]
            if all(a.shape == () for a in arr):
                arr = np.array(arr, dtype=float)
                if np.all(np.isfinite(arr) & (arr > 0)):
                    return self
        leaves = {}
        for name in _POSITIVE_FIELDS:
            leaves[name] = check_positive(name, getattr(self, name), where="ParachuteSystem")
        if is_concrete(list(leaves.values())):
            return self
        return eqx.tree_at(lambda s: [getattr(s, n) for n in leaves], self, list(leaves.values()))

    def valid(self) -> Array:
        """A boolean array: every mass, inertia, area, length and radius is finite and > 0.

        The callback-free form of :meth:`checked`, for programs that report a bad traced
        system through a status (the cost functions) rather than by raising.
        """
        return all_positive(*(getattr(self, name) for name in _POSITIVE_FIELDS))


#: the fields that must be finite and > 0
_POSITIVE_FIELDS = ("mass", "Ixx", "Iyy", "Izz", "R_p", "l_SL", "S_ref", "c_ref", "gravity")


# --- The G-12 preset -------------------------------------------------------------------
# Body-axis positions of the components along z, measured from B. B is put at the canopy
# (cloth) mass centre: the Doherr-Saliaris couplings A15, A55 of Eqn 5 imply an apparent-mass
# centre about 3 m from B, i.e. near the canopy, and with B there the coupled mass matrix of
# Eqns 1-2 stays positive definite over the paper's whole bound box of theta_4..theta_7.
# All numbers are representative (see data/README.md for each source); none is from the
# NPS thesis, which is not available to us.
_G12_D0 = 64 * 0.3048  # nominal diameter 64 ft [m]
_G12_RP = 6.7  # inflated radius, about 0.69 D0 / 2 (flat circular canopy) [m]
_G12_LSL = 14.0  # 51 ft lines projected on the axis: sqrt(15.54^2 - 6.7^2) [m]
_G12_COMPONENTS = (
    # (mass kg, z from B m, own transverse inertia kg m^2, own axial inertia kg m^2)
    (1000.0, 22.35, 240.0, 240.0),  # payload, a 1.2 m cube 5 m below the confluence point
    (45.0, 0.0, 700.0, 1347.0),  # canopy cloth, hemispherical shell of radius R_p
    (15.0, 10.35, 245.0, 168.0),  # suspension lines, mid-length
)
_G12_ZC = 0.85  # canopy centroid C (enclosed-air centroid, 3/8 R_p above the skirt) [m]

_CD_ALPHA_DEG = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0, 60.0, 90.0)
_CD_VALUES = (0.80, 0.79, 0.76, 0.72, 0.67, 0.62, 0.57, 0.48, 0.40, 0.34, 0.25)
_CM_ALPHA_DEG = (0.0, 5.0, 10.0, 15.0, 20.0, 30.0, 45.0, 60.0, 90.0)
_CM_VALUES = (0.0, -0.020, -0.005, 0.030, 0.070, 0.140, 0.220, 0.260, 0.300)


def rigid_body_from_components(components) -> dict:
    """Mass properties about B from point-like components on the symmetry axis.

    Args:
        components: iterable of ``(mass, z, own_transverse_inertia, own_axial_inertia)``, with
            ``z`` the component's mass centre along body z from B [kg, m, kg m^2, kg m^2].

    Returns:
        dict with ``mass, Ixx, Iyy, Izz, J1, R_DB`` (parallel-axis theorem, Eqns 3-4).
    """
    comps = np.asarray(components, dtype=float)
    m = comps[:, 0].sum()
    J1 = float((comps[:, 0] * comps[:, 1]).sum())
    Ixx = float((comps[:, 0] * comps[:, 1] ** 2 + comps[:, 2]).sum())
    Izz = float(comps[:, 3].sum())
    return dict(mass=float(m), Ixx=Ixx, Iyy=Ixx, Izz=Izz, J1=J1, R_DB=np.array([0.0, 0.0, J1 / m]))


def G12(**overrides) -> ParachuteSystem:
    """A representative 64-ft flat-circular G-12 cargo parachute with a 1,000 kg load.

    Mass properties come from :func:`rigid_body_from_components` applied to a payload
    (1,000 kg), canopy (45 kg) and lines (15 kg); S_ref = pi D0^2/4 with D0 = 64 ft;
    c_ref = D0; C_d*(alpha_T) and C_m*(alpha) are representative flat-circular curves in the
    shape of Knacke's data (C_d*(0) = 0.80, giving about 8.4 m/s descent at sea level), not
    Mosseev's Figs 5-6, which we do not have. See ``data/README.md`` for each number.

    Args:
        **overrides: any :class:`ParachuteSystem` field to replace (e.g. ``mass=900.0``).
    """
    rb = rigid_body_from_components(_G12_COMPONENTS)
    fields = dict(
        mass=rb["mass"],
        Ixx=rb["Ixx"],
        Iyy=rb["Iyy"],
        Izz=rb["Izz"],
        J1=rb["J1"],
        R_p=_G12_RP,
        l_SL=_G12_LSL,
        S_ref=math.pi * _G12_D0**2 / 4,
        c_ref=_G12_D0,
        R_CB=np.array([0.0, 0.0, _G12_ZC]),
        R_DB=rb["R_DB"],
        cd_table=Table1D.from_points(np.deg2rad(_CD_ALPHA_DEG), _CD_VALUES, symmetry="even", name="G12 cd_table"),
        cm_table=Table1D.from_points(np.deg2rad(_CM_ALPHA_DEG), _CM_VALUES, symmetry="odd", name="G12 cm_table"),
    )
    unknown = set(overrides) - set(fields) - {"gravity"}
    if unknown:
        raise ValueError(f"G12(): unknown ParachuteSystem field(s) {sorted(unknown)}")
    fields.update(overrides)
    return ParachuteSystem(**{k: (jnp.asarray(v, dtype=float) if not isinstance(v, Table1D) else v) for k, v in fields.items()})


# --- Other canopies, scaled from the G-12 -----------------------------------------------
_G12_CD0 = _CD_VALUES[0]


def _g12_scaled_fields(mass_kg: float, nominal_diameter_m: float, cd: float) -> dict:
    """The fields of :func:`system_from_spec` before overrides (see its docstring)."""
    s = nominal_diameter_m / _G12_D0  # length scale
    m_g12 = sum(c[0] for c in _G12_COMPONENTS)
    components = []
    for m_i, z_i, it_i, ia_i in _G12_COMPONENTS:
        k = mass_kg / m_g12  # every component keeps its share of the mass
        components.append((m_i * k, z_i * s, it_i * k * s**2, ia_i * k * s**2))
    rb = rigid_body_from_components(components)
    cd_values = np.asarray(_CD_VALUES) * (cd / _G12_CD0)
    return dict(
        mass=rb["mass"],
        Ixx=rb["Ixx"],
        Iyy=rb["Iyy"],
        Izz=rb["Izz"],
        J1=rb["J1"],
        R_p=_G12_RP * s,  # = (R_p / D0)_G12 * D0, written so that D0 = D_G12 gives the G-12 exactly
        l_SL=_G12_LSL * s,
        S_ref=math.pi * nominal_diameter_m**2 / 4,
        c_ref=nominal_diameter_m,
        R_CB=np.array([0.0, 0.0, _G12_ZC * s]),
        R_DB=rb["R_DB"],
        cd_table=Table1D.from_points(np.deg2rad(_CD_ALPHA_DEG), cd_values, symmetry="even", name="system_from_spec cd_table"),
        cm_table=Table1D.from_points(np.deg2rad(_CM_ALPHA_DEG), _CM_VALUES, symmetry="odd", name="system_from_spec cm_table"),
    )


def system_from_spec(mass_kg: float, nominal_diameter_m: float, cd: float, **overrides) -> ParachuteSystem:
    """A parachute system other than the G-12, from its mass, canopy size and drag coefficient.

    Everything not given is scaled from the :func:`G12` preset, a flat circular canopy of
    nominal diameter D_G12 = 64 ft = 19.507 m carrying 1,060 kg in all. With ``D0 =
    nominal_diameter_m``, length scale ``s = D0 / D_G12`` and mass scale ``k = mass_kg /
    1060 kg``:

    * ``S_ref = pi D0^2 / 4`` (nominal area), ``c_ref = D0``;
    * ``R_p = (6.7 m / D_G12) D0 = 0.3435 D0`` (inflated radius) and ``l_SL = (14.0 m / D_G12)
      D0 = 0.7177 D0`` (lines projected on the axis): the G-12's proportions;
    * ``C_d*(alpha_T)``: the G-12 table times ``cd / 0.80``, so ``C_d*(0) = cd`` and the
      fall-off with angle of attack keeps the G-12's shape;
    * ``C_m*(alpha)``: the G-12 table unchanged (a dimensionless coefficient of the same
      canopy shape);
    * mass properties: :func:`rigid_body_from_components` of the G-12's three components
      (payload 94.3 %, canopy 4.25 %, lines 1.42 % of the mass), each with mass ``k m_i``,
      position ``s z_i`` along the axis from B and own inertias ``k s^2 I_i`` (a body scaled
      by ``s`` in every length and by ``k`` in mass); ``R_CB = (0, 0, 0.85 s)`` m, ``R_DB`` from
      the components;
    * ``gravity`` = standard gravity.

    The rules are geometric similarity, not a design method: a rocket's recovery canopy
    (lighter cloth, heavier payload for its size) has a different mass split and apparent
    mass to mass ratio; override what you know. With the G-12's own mass, diameter and
    C_d*(0) the result equals :func:`G12` (tested).

    Args:
        mass_kg: total mass of payload, canopy and lines [kg], > 0.
        nominal_diameter_m: nominal (flat, constructed) canopy diameter D0 [m], > 0.
        cd: drag coefficient C_d*(0) on S_ref at zero angle of attack [-], > 0.
        **overrides: any :class:`ParachuteSystem` field except ``mass`` (given by
            ``mass_kg``), replacing the scaled value (e.g. ``R_p=0.7``, ``cm_table=...``).

    Returns:
        The :class:`ParachuteSystem`.

    Raises:
        ValueError: a non-finite or non-positive argument, an unknown field or ``mass`` among
            the overrides, or (from :class:`ParachuteSystem`) an invalid overridden value.
    """
    for name, v in (("mass_kg", mass_kg), ("nominal_diameter_m", nominal_diameter_m), ("cd", cd)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not (math.isfinite(v) and v > 0):
            raise ValueError(f"system_from_spec: {name} must be a finite number > 0, got {v!r}")
    fields = _g12_scaled_fields(float(mass_kg), float(nominal_diameter_m), float(cd))
    if "mass" in overrides:
        raise ValueError("system_from_spec: give the mass as mass_kg, not as an override 'mass'")
    unknown = set(overrides) - set(fields) - {"gravity"}
    if unknown:
        raise ValueError(f"system_from_spec: unknown ParachuteSystem field(s) {sorted(unknown)}")
    fields.update(overrides)
    return ParachuteSystem(**{k: (jnp.asarray(v, dtype=float) if not isinstance(v, Table1D) else v) for k, v in fields.items()})


def expected_descent_rate(system: ParachuteSystem, atmosphere, altitude_msl, params: "ModelParams | None" = None) -> Array:
    """Steady vertical descent speed in still air, where drag balances weight.

    ``v = sqrt(2 m g / (rho(h) S_ref C_d))`` with ``C_d = theta_1 + theta_2 C_d*(0)`` (the
    model's drag at zero angle of attack, Eqn 16; ``params=None``: ``C_d*(0)``). Apparent
    mass does not enter (no acceleration). A coning or gliding canopy flies at an angle of
    attack with less drag and falls faster than this.

    Args:
        system: the parachute system.
        atmosphere: an :class:`~parasim_jax.AbstractAtmosphere` (density at ``altitude_msl``).
        altitude_msl: altitude(s) above mean sea level [m] (JAX-vmappable scalar).
        params: optional :class:`ModelParams` (the drag offset and scale are used).

    Returns:
        Descent speed [m/s], positive.
    """
    cd = system.cd_table(0.0)
    if params is not None:
        cd = params.cd_offset + params.cd_scale * cd
    rho = atmosphere.density(jnp.asarray(altitude_msl, dtype=float))
    return jnp.sqrt(2.0 * system.mass * system.gravity / (rho * system.S_ref * cd))


class ModelParams(eqx.Module):
    """The model modification factors theta_1..theta_7 of Eqns 16-18 (defaults = paper's model).

    Attributes:
        cd_offset: theta_1, C_d = theta_1 + theta_2 C_d*(alpha_T) [-].
        cd_scale: theta_2 [-].
        cm_scale: theta_3, C_m = theta_3 C_m*(.) [-].
        a11_scale, a15_scale, a33_scale, a55_scale: theta_4..theta_7 on the apparent masses [-].
    """

    cd_offset: Float[Array, ""] = eqx.field(default=0.0, converter=jnp.asarray)
    cd_scale: Float[Array, ""] = eqx.field(default=1.0, converter=jnp.asarray)
    cm_scale: Float[Array, ""] = eqx.field(default=1.0, converter=jnp.asarray)
    a11_scale: Float[Array, ""] = eqx.field(default=1.0, converter=jnp.asarray)
    a15_scale: Float[Array, ""] = eqx.field(default=1.0, converter=jnp.asarray)
    a33_scale: Float[Array, ""] = eqx.field(default=1.0, converter=jnp.asarray)
    a55_scale: Float[Array, ""] = eqx.field(default=1.0, converter=jnp.asarray)

    NAMES = ("cd_offset", "cd_scale", "cm_scale", "a11_scale", "a15_scale", "a33_scale", "a55_scale")

    def to_array(self) -> Float[Array, "7"]:
        return jnp.stack([jnp.asarray(getattr(self, n), dtype=float) for n in self.NAMES], axis=-1)

    @classmethod
    def from_array(cls, theta) -> "ModelParams":
        theta = jnp.asarray(theta)
        if theta.shape[-1] != 7:
            raise ValueError(f"ModelParams.from_array needs 7 values (theta_1..theta_7), got shape {theta.shape}")
        return cls(**{n: theta[..., i] for i, n in enumerate(cls.NAMES)})
