"""Named, bounded estimation parameters (Eqn 19) and the normalised space optimisers work in.

The paper estimates 19 unknowns: theta_1..theta_7 (C_d offset and scale, C_m scale, four
apparent-mass scales) and the 12 initial states. Optimisers here never see physical units:
each parameter is mapped to ``z = (theta - lower) / (upper - lower)``, so the box becomes
``[0, 1]^p`` and SPSA's gains ``a`` and ``c`` mean the same step for a position in metres as
for a scale factor (``c = 0.01`` perturbs every parameter by 1 % of its bound range).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Iterable, Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..model._dynamics import STATE_UNITS as _STATE_UNITS
from ..model._effects import AbstractEffect
from ..model._names import DESCRIPTIONS as _DESCRIPTIONS
from ..model._names import INITIAL_STATE_NAMES as INITIAL_STATE_NAMES  # the theta table: model/_names.py
from ..model._names import MODEL_PARAMETER_NAMES as MODEL_PARAMETER_NAMES, PAPER_BOUNDS as PAPER_BOUNDS
from ..model._system import ModelParams


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One estimated quantity.

    Attributes:
        name: ``cd_offset`` ... ``a55_scale``, ``u0`` ... ``Z0``, or ``<effect>.<field>``.
        unit: SI unit ("-" for factors).
        nominal: the reference value (for the model factors: the unmodified model; it is used
            for Eqn 22's weights and may lie outside the search box, as the paper's
            ``cd_offset`` box [0.4, 1] excludes the unmodified 0).
        lower, upper: the search box (lower < upper, finite).
        description: plain words.
    """

    name: str
    unit: str
    nominal: float
    lower: float
    upper: float
    description: str = ""

    def __post_init__(self):
        for f in ("nominal", "lower", "upper"):
            if not math.isfinite(float(getattr(self, f))):
                raise ValueError(f"parameter {self.name!r}: {f} must be finite, got {getattr(self, f)}")
        if not float(self.lower) < float(self.upper):
            raise ValueError(f"parameter {self.name!r}: lower bound {self.lower} must be below upper bound {self.upper}")


@dataclasses.dataclass(frozen=True)
class ParameterSpace:
    """An ordered tuple of :class:`Parameter` with vector helpers (physical <-> normalised).

    The model factors and initial states are found by name (any subset may be estimated; the
    rest take ``fixed`` values). Effect parameters are named ``<label>.<field>`` and are
    written into the effect registered under ``label`` in :meth:`assemble`.
    """

    parameters: tuple[Parameter, ...]

    def __post_init__(self):
        names = [p.name for p in self.parameters]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"duplicate parameter names: {dup}")
        for n in names:
            if n not in MODEL_PARAMETER_NAMES and n not in INITIAL_STATE_NAMES and "." not in n:
                raise ValueError(
                    f"unknown parameter {n!r}: expected one of {MODEL_PARAMETER_NAMES + INITIAL_STATE_NAMES} "
                    "or an effect parameter '<effect>.<field>'"
                )

    # -- vectors -----------------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def units(self) -> tuple[str, ...]:
        return tuple(p.unit for p in self.parameters)

    @property
    def nominal(self) -> np.ndarray:
        return np.array([p.nominal for p in self.parameters])

    @property
    def lower(self) -> np.ndarray:
        return np.array([p.lower for p in self.parameters])

    @property
    def upper(self) -> np.ndarray:
        return np.array([p.upper for p in self.parameters])

    @property
    def span(self) -> np.ndarray:
        return self.upper - self.lower

    def __len__(self) -> int:
        return len(self.parameters)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no parameter {name!r}; parameters are {self.names}") from None

    def __getitem__(self, name: str) -> Parameter:
        return self.parameters[self.index(name)]

    def to_normalised(self, theta):
        """Physical -> normalised: ``(theta - lower) / (upper - lower)`` (box -> [0, 1])."""
        return (jnp.asarray(theta) - self.lower) / self.span

    def from_normalised(self, z):
        """Normalised -> physical: ``lower + z (upper - lower)``."""
        return self.lower + jnp.asarray(z) * self.span

    def as_dict(self, theta) -> dict[str, float]:
        theta = np.asarray(theta)
        if theta.shape != (len(self),):
            raise ValueError(f"theta must have shape ({len(self)},), got {theta.shape}")
        return {n: float(v) for n, v in zip(self.names, theta)}

    def vector(self, values: dict[str, float]) -> np.ndarray:
        """A physical vector from a ``{name: value}`` dict (missing names: the nominal)."""
        unknown = set(values) - set(self.names)
        if unknown:
            raise KeyError(f"unknown parameter(s) {sorted(unknown)}")
        return np.array([float(values.get(p.name, p.nominal)) for p in self.parameters])

    # -- editing -----------------------------------------------------------------------
    def replace(self, name: str, **changes) -> "ParameterSpace":
        """A copy with one parameter's fields changed (e.g. ``lower=..., upper=...``)."""
        i = self.index(name)
        params = list(self.parameters)
        params[i] = dataclasses.replace(params[i], **changes)
        return ParameterSpace(tuple(params))

    def extend(self, extra: Iterable[Parameter]) -> "ParameterSpace":
        """A copy with more parameters (e.g. an effect's) appended."""
        return ParameterSpace(self.parameters + tuple(extra))

    def with_effects(self, effects: dict) -> "ParameterSpace":
        """A copy with the estimable parameters of ``effects`` (``{label: effect}``) appended,
        named ``<label>.<field>`` (see :func:`effect_parameters`)."""
        return self.extend(effect_parameters(effects))

    def select(self, names: Sequence[str]) -> "ParameterSpace":
        """A copy with only ``names`` (in that order); the others become fixed at nominal."""
        return ParameterSpace(tuple(self[n] for n in names))

    # -- the model ---------------------------------------------------------------------
    def assemble(self, theta, fixed: "ParameterSpace | None" = None, effects: dict | None = None):
        """Split a physical vector into ``(ModelParams, y0, effects_tuple)`` for simulate.

        Args:
            theta: physical parameter vector, shape ``(len(self),)`` (may be traced).
            fixed: a space whose *nominal* values fill every model factor / initial state not
                estimated here (default: model factors unmodified, initial states zero).
            effects: ``{label: AbstractEffect}``; parameters named ``label.field`` are written
                into those modules' fields.

        Returns:
            ``(ModelParams, y0 (12,), tuple of effects)``.
        """
        theta = jnp.asarray(theta)
        values = {n: theta[i] for i, n in enumerate(self.names)}
        base = {} if fixed is None else {p.name: p.nominal for p in fixed.parameters}
        defaults = ModelParams()

        def get(name, default):
            if name in values:
                return values[name]
            return jnp.asarray(base.get(name, default), dtype=theta.dtype)

        params = ModelParams(**{n: get(n, getattr(defaults, n)) for n in MODEL_PARAMETER_NAMES})
        y0 = jnp.stack([get(n, 0.0) for n in INITIAL_STATE_NAMES])
        effects = dict(effects or {})
        for n, v in values.items():
            if "." in n:
                label, field = n.split(".", 1)
                if label not in effects:
                    raise ValueError(f"parameter {n!r} names effect {label!r}, but effects are {sorted(effects)}")
                effects[label] = eqx.tree_at(lambda e: getattr(e, field), effects[label], v)
        for label, e in effects.items():
            if not isinstance(e, AbstractEffect):
                raise ValueError(f"effect {label!r} is not an AbstractEffect: {type(e).__name__}")
        return params, y0, tuple(effects.values())

    def table(self, theta=None) -> str:
        """A plain-text table of the parameters (and of ``theta`` if given)."""
        rows = [f"{'name':<12} {'unit':<6} {'nominal':>11} {'lower':>11} {'upper':>11}" + ("  value" if theta is not None else "")]
        for i, p in enumerate(self.parameters):
            row = f"{p.name:<12} {p.unit:<6} {p.nominal:>11.5g} {p.lower:>11.5g} {p.upper:>11.5g}"
            if theta is not None:
                row += f"  {float(np.asarray(theta)[i]):.6g}"
            rows.append(row)
        return "\n".join(rows)


def effect_parameters(effects: dict) -> tuple[Parameter, ...]:
    """Estimation parameters of effects, from each class's ``parameters`` table.

    Args:
        effects: ``{label: AbstractEffect}``. A field listed in the class variable
            ``parameters = {field: (unit, lower, upper, description)}`` becomes the parameter
            ``<label>.<field>``; its current value (the default: "no effect") is the nominal.

    Raises:
        ValueError: a label with a dot, an effect that declares no parameters, a listed
            field it does not have, or a value outside its bounds.
    """
    out = []
    for label, eff in effects.items():
        if not isinstance(eff, AbstractEffect):
            raise ValueError(f"effect {label!r} is not an AbstractEffect: {type(eff).__name__}")
        if "." in label or not label:
            raise ValueError(f"effect label {label!r} must be non-empty and contain no '.'")
        table = type(eff).parameters
        if not table:
            raise ValueError(
                f"effect {label!r} ({type(eff).__name__}) declares no estimable parameters: give its class "
                "`parameters: ClassVar[dict] = {field: (unit, lower, upper, description)}`"
            )
        for field, spec in table.items():
            if not hasattr(eff, field):
                raise ValueError(f"effect {label!r} ({type(eff).__name__}) lists parameter {field!r} but has no such field")
            unit, lower, upper, description = spec
            value = float(np.asarray(getattr(eff, field)))
            if not lower <= value <= upper:
                raise ValueError(f"effect parameter {label}.{field} = {value} lies outside its bounds [{lower}, {upper}]")
            out.append(Parameter(f"{label}.{field}", unit, value, float(lower), float(upper),
                                 description=f"{type(eff).__name__}: {description}"))
    return tuple(out)


_FIRST_SAMPLE = ("X", "Y", "Z", "Xdot", "Ydot", "Zdot")


def paper_parameters(
    first_sample,
    *,
    position_margin: float = 20.0,
    velocity_margin: float = 3.0,
    rate_bound: float = 0.3,
    tilt_bound: float = 0.3,
    heading_bound: float = 0.5,
    yaw_rate_bound: float | None = None,
) -> ParameterSpace:
    """The paper's 19 unknowns (Eqn 19) with its bounds for theta_1..theta_7.

    The initial-condition bounds are derived from the first measured sample, which the
    paper leaves open:

    * ``X0, Y0, Z0``: the measured position +- ``position_margin`` [m];
    * ``u0, v0, w0``: the measured NED velocity (= body velocity at zero attitude) +-
      ``velocity_margin`` [m/s] (velocities from differenced positions if not measured);
    * ``p0, q0``: 0 +- ``rate_bound`` [rad/s]; ``phi0, theta0``: 0 +- ``tilt_bound``
      [rad]; ``psi0``: 0 +- ``heading_bound`` [rad]. The canopy is axisymmetric, so heading
      and body velocity trade off against each other (a flat direction of the cost); the
      narrow heading box keeps that degeneracy small.
    * ``r0``: 0 +- ``yaw_rate_bound`` [rad/s] (default ``rate_bound``). The model has no yaw
      moment and ``Ixx = Iyy``, so ``r`` is conserved: ``r0`` is a spin that lasts the whole
      descent. Positions and velocities constrain it only through the gyroscopic coupling,
      and SPSA iterates that wander to a large spin (every start begins at ``r0 = 0``) tend to
      stall above the noise floor (``benchmarks/results/yaw_rate_box.md``). They are not in
      another minimum (Levenberg-Marquardt from their end points reaches the floor at the same
      spin, :func:`~parasim_jax.polish_study`): SPSA is slow along the directions the spin
      couples. Narrow the box when the canopy's spin is known to be small.

    Args:
        first_sample: ``{"X": ..., "Y": ..., "Z": ..., "Xdot": ..., "Ydot": ..., "Zdot": ...}``
            at the first sample time (SI, NED), or a :class:`~parasim_jax.data.FlightData`
            (its first sample is taken).
    """
    if hasattr(first_sample, "channels"):  # FlightData: each channel's first present sample
        data = first_sample
        first_sample = data.first_sample([k for k in _FIRST_SAMPLE if k in data.channels])
    missing = [k for k in _FIRST_SAMPLE if k not in first_sample]
    if missing:
        raise ValueError(f"paper_parameters needs the first sample of {missing}")
    if yaw_rate_bound is None:
        yaw_rate_bound = rate_bound
    if not all(m > 0 for m in (position_margin, velocity_margin, rate_bound, tilt_bound, heading_bound,
                               yaw_rate_bound)):
        raise ValueError("margins and bounds must be positive")
    defaults = ModelParams()
    params = [
        Parameter(n, "-", float(getattr(defaults, n)), *PAPER_BOUNDS[n], description=_DESCRIPTIONS[n])
        for n in MODEL_PARAMETER_NAMES
    ]
    centre = {
        "u0": first_sample["Xdot"], "v0": first_sample["Ydot"], "w0": first_sample["Zdot"],
        "X0": first_sample["X"], "Y0": first_sample["Y"], "Z0": first_sample["Z"],
    }
    half = {"u0": velocity_margin, "v0": velocity_margin, "w0": velocity_margin,
            "p0": rate_bound, "q0": rate_bound, "r0": yaw_rate_bound,
            "phi0": tilt_bound, "theta0": tilt_bound, "psi0": heading_bound,
            "X0": position_margin, "Y0": position_margin, "Z0": position_margin}
    for n, unit in zip(INITIAL_STATE_NAMES, _STATE_UNITS):
        c = float(centre.get(n, 0.0))
        params.append(Parameter(n, unit, c, c - half[n], c + half[n], description=f"initial {n[:-1]}"))
    return ParameterSpace(tuple(params))
