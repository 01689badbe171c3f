"""Readers of user files that describe the day's atmosphere and the parachute system.

* :func:`read_sounding` -- a radiosonde-like CSV ``altitude_m,temperature_K,pressure_Pa
  [,wind_north_mps,wind_east_mps]``;
* :func:`read_atmosphere` -- a JSON file naming an atmosphere model (``isa``, ``site`` or
  ``sounding``);
* :func:`read_system` -- a JSON file with a canopy's mass, diameter and drag coefficient (or a
  preset) and optional :class:`~parasim_jax.ParachuteSystem` field overrides.

Every error is a ``ValueError`` (``FileNotFoundError`` for a missing file) whose message
names the file and the key, or the column and row (row 1 = first data row = line 2).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ._atmosphere import ISA, AbstractAtmosphere, SiteAtmosphere, SoundingAtmosphere
from ._system import G12, ParachuteSystem, system_from_spec
from ._table import Table1D
from ._wind import AltitudeTableWind

_SOUNDING_REQUIRED = ("altitude_m", "temperature_K", "pressure_Pa")
_SOUNDING_WIND = ("wind_north_mps", "wind_east_mps")


def _row(i: int) -> str:
    """Row name of 0-based data index ``i`` (row 1 = first data row = line 2)."""
    return f"row {i + 1} (line {i + 2})"


def read_sounding(
    path: str | os.PathLike, datum_altitude: float, margin: float = 100.0
) -> tuple[SoundingAtmosphere, AltitudeTableWind | None]:
    """Read a sounding (temperature, pressure and optionally wind against altitude) from CSV.

    The file has a header row with the columns ``altitude_m`` [m MSL], ``temperature_K``
    [K], ``pressure_Pa`` [Pa] and optionally both ``wind_north_mps`` and ``wind_east_mps``
    (the velocity of the air towards north and east [m/s]); other columns are ignored. One
    row per level, altitude strictly increasing.

    Args:
        path: the CSV file.
        datum_altitude: altitude of the simulation's Z = 0 datum [m MSL]; the wind table is
            stored against altitude above it (:class:`~parasim_jax.AltitudeTableWind`).
        margin: how far outside the table the atmosphere stays in range [m]
            (:class:`~parasim_jax.SoundingAtmosphere`).

    Returns:
        ``(atmosphere, wind)``: a :class:`~parasim_jax.SoundingAtmosphere` and an
        :class:`~parasim_jax.AltitudeTableWind` (``None`` when the file has no wind columns).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: missing columns or only one wind column, fewer than 2 rows, a value that
            is not a number or is NaN/inf, altitudes not strictly increasing, a temperature or
            pressure <= 0, a pressure that does not fall with altitude. The message names the
            file, the column and the row.
    """
    from .._csv import read_numeric_csv

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"sounding file {str(path)!r} does not exist")

    def select(header: list[str]) -> list[str]:
        missing = [c for c in _SOUNDING_REQUIRED if c not in header]
        if missing:
            hint = ""
            if "temperature_K" in missing and any(h.lower() in ("temperature_c", "temp_c", "t_c") for h in header):
                hint = "; temperatures must be in kelvin (temperature_K = degrees C + 273.15)"
            raise ValueError(
                f"{path}: missing column(s) {', '.join(repr(c) for c in missing)} in the header "
                f"(found {header}; required {list(_SOUNDING_REQUIRED)}, optional {list(_SOUNDING_WIND)}){hint}"
            )
        winds = [c for c in _SOUNDING_WIND if c in header]
        if len(winds) == 1:
            other = [c for c in _SOUNDING_WIND if c not in header][0]
            raise ValueError(f"{path}: column {winds[0]!r} without {other!r}: give both wind components or neither")
        return list(_SOUNDING_REQUIRED) + winds

    _, v = read_numeric_csv(path, select, what="sounding file")
    h, T, p = v["altitude_m"], v["temperature_K"], v["pressure_Pa"]
    if h.shape[0] < 2:
        raise ValueError(f"{path}: a sounding needs at least 2 data rows, found {h.shape[0]}")
    d = np.diff(h)
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        i = int(bad[0])
        what = "a duplicate altitude" if d[i] == 0 else "the altitude goes down"
        raise ValueError(
            f"{path}: column 'altitude_m' must be strictly increasing: {what} at {_row(i + 1)}: "
            f"{h[i + 1]!r} m after {h[i]!r} m at row {i + 1}"
        )
    for col, x, unit in (("temperature_K", T, "K"), ("pressure_Pa", p, "Pa")):
        bad = np.flatnonzero(x <= 0)
        if bad.size:
            raise ValueError(f"{path}: column {col!r}, {_row(int(bad[0]))}: {x[bad[0]]!r} {unit} must be > 0")
    bad = np.flatnonzero(np.diff(p) >= 0)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{path}: column 'pressure_Pa', {_row(i + 1)}: {p[i + 1]!r} Pa at {h[i + 1]!r} m is not below "
            f"{p[i]!r} Pa at {h[i]!r} m (row {i + 1}); pressure must fall with altitude"
        )
    try:
        atmosphere = SoundingAtmosphere.from_table(h, T, p, datum_altitude, margin=margin, name=str(path))
    except ValueError as e:  # anything the row checks above did not already catch
        raise ValueError(f"{path}: {e}") from None
    wind = None
    if _SOUNDING_WIND[0] in v:
        wind = AltitudeTableWind.from_table(h - float(datum_altitude), np.stack([v[c] for c in _SOUNDING_WIND], axis=1))
    return atmosphere, wind


# --- JSON helpers ------------------------------------------------------------------------


def _load_json_object(path: Path, what: str) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"{what} {str(path)!r} does not exist")
    from .._csv import read_json_text

    text = read_json_text(path, what)  # size, encoding and NUL bytes checked, naming the file
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON: {e}") from None
    except RecursionError:
        raise ValueError(f"{path}: the JSON is nested too deeply") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: the {what} must be a JSON object {{...}}, got {type(obj).__name__}")
    return obj


def _number(path: Path, obj: dict, key: str, default: Any = ..., positive: bool = False) -> float:
    """A finite number ``obj[key]`` (``default`` when absent and one is given)."""
    if key not in obj:
        if default is ...:
            raise ValueError(f"{path}: missing key {key!r}")
        return default
    v = obj[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{path}: key {key!r} must be a number, got {json.dumps(v)}")
    if not math.isfinite(v):
        raise ValueError(f"{path}: key {key!r} must be finite, got {v!r}")
    if positive and v <= 0:
        raise ValueError(f"{path}: key {key!r} must be > 0, got {v!r}")
    return float(v)


def _check_keys(path: Path, obj: dict, allowed, context: str) -> None:
    unknown = sorted(set(obj) - set(allowed))
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {unknown} for {context} (allowed: {sorted(allowed)})")


_ATMOSPHERE_KEYS = {
    "isa": {"model", "temperature_offset_K"},
    "site": {"model", "elevation_m", "temperature_C", "pressure_Pa", "lapse_rate_K_per_m"},
    "sounding": {"model", "file", "margin_m"},
}


def read_atmosphere(path: str | os.PathLike, datum_altitude: float) -> tuple[AbstractAtmosphere, AltitudeTableWind | None]:
    """Read the day's atmosphere from a JSON file.

    One of::

        {"model": "isa", "temperature_offset_K": 0}                  # offset optional, default 0
        {"model": "site", "elevation_m": 1401, "temperature_C": 27,
         "pressure_Pa": 85600, "lapse_rate_K_per_m": -0.0065}       # the last two optional
        {"model": "sounding", "file": "sonde.csv", "margin_m": 100}  # margin optional

    ``isa`` is :class:`~parasim_jax.ISA`; ``site`` is
    :meth:`SiteAtmosphere.from_surface <parasim_jax.SiteAtmosphere.from_surface>` (station
    pressure, default the ISA pressure at the elevation; lapse rate default -0.0065 K/m);
    ``sounding`` reads a CSV with :func:`read_sounding`, a relative ``file`` being relative to
    the JSON file's folder.

    Args:
        path: the JSON file.
        datum_altitude: altitude of the simulation's Z = 0 datum [m MSL].

    Returns:
        ``(atmosphere, wind)``: wind is the sounding's :class:`~parasim_jax.AltitudeTableWind`
        when it has wind columns, else ``None``.

    Raises:
        FileNotFoundError: the JSON file or the sounding file does not exist.
        ValueError: invalid JSON, an unknown model, an unknown or missing key, a value of the
            wrong type or out of range (the message names the file and the key), or an error in
            the sounding file (naming that file, column and row).
    """
    path = Path(path)
    return atmosphere_from_dict(_load_json_object(path, "atmosphere file"), datum_altitude, where=path)


def atmosphere_from_dict(obj: dict, datum_altitude: float, where: str | os.PathLike = "atmosphere") -> tuple[
        AbstractAtmosphere, AltitudeTableWind | None]:
    """:func:`read_atmosphere` of an already-parsed object (e.g. a FlightData's
    ``metadata["atmosphere"]``, which :func:`parasim_jax.read_log` writes); ``where`` names it
    in messages and is the folder a sounding's relative ``file`` is relative to."""
    path = Path(where)
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: the atmosphere must be a JSON object, got {type(obj).__name__}")
    if "model" not in obj:
        raise ValueError(f"{path}: missing key 'model' (one of {sorted(_ATMOSPHERE_KEYS)})")
    model = obj["model"]
    if not isinstance(model, str) or model.lower() not in _ATMOSPHERE_KEYS:
        raise ValueError(f"{path}: key 'model' must be one of {sorted(_ATMOSPHERE_KEYS)}, got {json.dumps(model)}")
    model = model.lower()
    _check_keys(path, obj, _ATMOSPHERE_KEYS[model], f"model {model!r}")
    datum = float(datum_altitude)
    if model == "isa":
        return ISA(datum_altitude=datum, temperature_offset=_number(path, obj, "temperature_offset_K", 0.0)), None
    if model == "site":
        pressure = _number(path, obj, "pressure_Pa", None, positive=True) if "pressure_Pa" in obj else None
        kwargs = dict(
            elevation=_number(path, obj, "elevation_m"),
            temperature_c=_number(path, obj, "temperature_C"),
            pressure_pa=pressure,
            lapse_rate=_number(path, obj, "lapse_rate_K_per_m", -0.0065),
            datum_altitude=datum,
        )
        try:
            return SiteAtmosphere.from_surface(**kwargs), None
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
    if "file" not in obj:
        raise ValueError(f"{path}: missing key 'file' (the sounding CSV) for model 'sounding'")
    file = obj["file"]
    if not isinstance(file, str) or not file.strip():
        raise ValueError(f"{path}: key 'file' must be a file name (a string), got {json.dumps(file)}")
    csv_path = Path(file) if Path(file).is_absolute() else path.parent / file
    margin = _number(path, obj, "margin_m", 100.0)
    if margin < 0:
        raise ValueError(f"{path}: key 'margin_m' must be >= 0, got {margin!r}")
    if not csv_path.is_file():
        raise FileNotFoundError(f"{path}: key 'file': sounding file {str(csv_path)!r} does not exist")
    return read_sounding(csv_path, datum, margin=margin)


# --- systems -----------------------------------------------------------------------------

_SCALAR_FIELDS = ("mass", "Ixx", "Iyy", "Izz", "J1", "R_p", "l_SL", "S_ref", "c_ref", "gravity")
_VECTOR_FIELDS = ("R_CB", "R_DB")
_TABLE_FIELDS = {"cd_table": "even", "cm_table": "odd"}
_SPEC_KEYS = ("mass_kg", "nominal_diameter_m", "cd")
_PRESETS = {"G12": G12}
_NOTE_KEYS = {"description", "source"}  # free text, kept with the file and ignored


def _override(path: Path, obj: dict, key: str):
    """The value of a :class:`ParachuteSystem` field override ``obj[key]`` from JSON."""
    v = obj[key]
    if key in _SCALAR_FIELDS:
        return _number(path, obj, key)
    if key in _VECTOR_FIELDS:
        if (not isinstance(v, list) or len(v) != 3
                or any(isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c) for c in v)):
            raise ValueError(f"{path}: key {key!r} must be a list of 3 finite numbers [m], got {json.dumps(v)}")
        return np.asarray(v, dtype=float)
    # a table: {"alpha_deg": [...], "values": [...]}, one-sided from alpha = 0
    sym = _TABLE_FIELDS[key]
    if not isinstance(v, dict) or set(v) != {"alpha_deg", "values"}:
        raise ValueError(
            f"{path}: key {key!r} must be an object {{\"alpha_deg\": [...], \"values\": [...]}} "
            f"(one-sided from 0 deg, {sym} symmetry), got {json.dumps(v)}"
        )
    cols = {}
    for sub in ("alpha_deg", "values"):
        c = v[sub]
        if not isinstance(c, list) or any(isinstance(e, bool) or not isinstance(e, (int, float)) for e in c):
            raise ValueError(f"{path}: key {key!r}.{sub} must be a list of numbers, got {json.dumps(c)}")
        cols[sub] = c
    try:
        return Table1D.from_points(np.deg2rad(cols["alpha_deg"]), cols["values"], symmetry=sym, name=f"{path}: key {key!r}")
    except ValueError as e:
        raise ValueError(str(e) if str(e).startswith(str(path)) else f"{path}: key {key!r}: {e}") from None


def read_system(path: str | os.PathLike) -> ParachuteSystem:
    """Read a parachute system from a JSON file.

    Either a canopy scaled from the G-12 by :func:`~parasim_jax.system_from_spec`::

        {"mass_kg": 16.9, "nominal_diameter_m": 1.8288, "cd": 2.2}

    or a preset::

        {"preset": "G12"}

    each with optional ``description`` and ``source`` texts (ignored) and optional
    :class:`~parasim_jax.ParachuteSystem` field overrides under their
    field names (SI units): numbers for ``mass`` (preset only; give ``mass_kg`` otherwise),
    ``Ixx, Iyy, Izz`` [kg m^2], ``J1`` [kg m], ``R_p, l_SL, c_ref`` [m], ``S_ref`` [m^2],
    ``gravity`` [m/s^2]; lists of 3 numbers for ``R_CB, R_DB`` [m]; and
    ``{"alpha_deg": [0, ...], "values": [...]}`` for ``cd_table`` (even) and ``cm_table``
    (odd), one-sided from 0 deg.

    Args:
        path: the JSON file.

    Returns:
        The :class:`~parasim_jax.ParachuteSystem`.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: invalid JSON, both or neither of ``preset`` and the spec keys, an unknown
            preset, a missing, unknown or wrongly typed key, or a value the system rejects;
            the message names the file and the key.
    """
    path = Path(path)
    obj = _load_json_object(path, "system file")
    fields = set(_SCALAR_FIELDS) | set(_VECTOR_FIELDS) | set(_TABLE_FIELDS)
    has_spec = [k for k in _SPEC_KEYS if k in obj]
    if "preset" in obj:
        if has_spec:
            raise ValueError(f"{path}: key 'preset' cannot be combined with {has_spec} (a preset or a spec, not both)")
        name = obj["preset"]
        presets = {k.lower(): k for k in _PRESETS}
        if not isinstance(name, str) or name.replace("-", "").lower() not in presets:
            raise ValueError(f"{path}: key 'preset' must be one of {sorted(_PRESETS)}, got {json.dumps(name)}")
        _check_keys(path, obj, fields | {"preset"} | _NOTE_KEYS, f"preset {name!r}")
        build, fixed = _PRESETS[presets[name.replace("-", "").lower()]], {}
    else:
        missing = [k for k in _SPEC_KEYS if k not in obj]
        if missing:
            raise ValueError(
                f"{path}: missing key(s) {missing}: give 'mass_kg', 'nominal_diameter_m' and 'cd', "
                f"or a 'preset' (one of {sorted(_PRESETS)})"
            )
        if "mass" in obj:
            raise ValueError(f"{path}: key 'mass' is given by 'mass_kg' in a spec (a 'mass' override is for presets)")
        _check_keys(path, obj, (fields - {"mass"}) | set(_SPEC_KEYS) | _NOTE_KEYS, "a system spec")
        fixed = {k: _number(path, obj, k, positive=True) for k in _SPEC_KEYS}
        build = system_from_spec
    overrides = {k: _override(path, obj, k) for k in obj if k in fields}
    try:
        if build is system_from_spec:
            return system_from_spec(fixed["mass_kg"], fixed["nominal_diameter_m"], fixed["cd"], **overrides)
        return build(**overrides)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def data_atmosphere(data, override: str | os.PathLike | None = None) -> AbstractAtmosphere:
    """The atmosphere a dataset was flown in.

    ``override`` (a JSON file, :func:`read_atmosphere`) if given; else the dataset's
    ``metadata["atmosphere"]`` (what :func:`parasim_jax.read_log` records: the day's
    atmosphere at the site); else the ISA. The datum is ``metadata["datum_altitude_m"]``
    (default 0: sea level), so the field elevation is never silently dropped.
    """
    meta = getattr(data, "metadata", {}) or {}
    datum = float(meta.get("datum_altitude_m", 0.0))
    if override is not None:
        return read_atmosphere(override, datum)[0]
    if isinstance(meta.get("atmosphere"), dict):
        return atmosphere_from_dict(meta["atmosphere"], datum, where=f"{getattr(data, 'name', 'data')} metadata")[0]
    return ISA(datum_altitude=datum)
