"""Readers of flight-logger files: AltOS (TeleMetrum, TeleMega) CSV exports and generic CSVs.

A reader returns a :class:`RawLog`: each sensor with its **own time stamps** (a barometer at
10-100 Hz, a GPS at 1 Hz), values in SI units, the source row of every sample (for messages),
and the logger's own flight-state record when it has one. Nothing is interpolated, smoothed or
dropped silently here: what a reader removes (exact repeated rows, "no value" sentinels,
repeated GPS fixes) is listed in :attr:`RawLog.removed` with its reason and count.

Rows in messages are counted like a person reads the file: row 1 is the first data row
(line 2 of a file whose header is line 1).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
from pathlib import Path
from typing import Mapping

import numpy as np

from .._csv import read_json_text, read_text

#: The highest air pressure a logger can read [Pa] (twice sea level's; the record is 108.5 kPa):
#: a barometer value above it (one 1e308 cell) is refused with its row, like one <= 0.
MAX_PRESSURE_PA = 2e5
#: AltOS writes this integer (2^31 - 1) where a GPS value is not available.
ALTOS_NO_VALUE = 2147483647.0
#: AltOS flight states by number (ao_flight_state), for logs without a state_name column.
ALTOS_STATES = {0: "startup", 1: "idle", 2: "pad", 3: "boost", 4: "fast", 5: "coast", 6: "drogue",
                7: "main", 8: "landed", 9: "invalid", 10: "stateless"}
#: The columns an AltOS export must have to be read as one.
_ALTOS_REQUIRED = ("version", "serial", "flight", "time", "state", "pressure")
#: GPS fixes with fewer satellites are dropped (a 3-D fix needs four).
MIN_SATELLITES = 4


@dataclasses.dataclass(frozen=True, eq=False)
class Sensor:
    """One sensor's samples, at its own time stamps.

    Attributes:
        name: ``"baro"`` or ``"gps"`` (or a generic mapping's sensor name).
        t: sample times [s], shape ``(n,)``, strictly increasing.
        values: ``{quantity: (n,) array}`` in SI units: ``pressure`` [Pa], ``baro_altitude``
            [m MSL], ``baro_height`` [m above the pad], ``latitude``/``longitude`` [deg],
            ``gps_altitude`` [m MSL], ``nsat`` [-], ``hdop``/``vdop``/``pdop`` [-], or local
            ``north``/``east``/``up`` [m]. NaN means "no value at this sample".
        rows: the file row (1 = first data row) each sample came from, ``(n,)`` int.
    """

    name: str
    t: np.ndarray
    values: Mapping[str, np.ndarray]
    rows: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def take(self, keep: np.ndarray) -> "Sensor":
        """The samples where the boolean or index array ``keep`` selects."""
        return Sensor(self.name, self.t[keep], {k: v[keep] for k, v in self.values.items()}, self.rows[keep])


@dataclasses.dataclass(frozen=True, eq=False)
class RawLog:
    """A logger's file as read: sensors at their own times, the logger's states, what was removed.

    Attributes:
        path: the file read.
        format: ``"altos"`` or ``"generic"``.
        sensors: ``{"baro": Sensor, "gps": Sensor}`` (either may be missing).
        logger_states: ``[(t, state name), ...]`` at every change of the logger's own flight
            state (AltOS: pad, boost, coast, drogue, main, landed ...), or ``[]``.
        removed: ``[{"what", "count", "reason"[, "rows"]}]`` -- everything the reader dropped.
        info: facts from the file (serial number, flight number, GPS date ...).
    """

    path: Path
    format: str
    sensors: Mapping[str, Sensor]
    logger_states: list
    removed: list
    info: Mapping

    def __repr__(self) -> str:
        parts = ", ".join(f"{k}: {len(s)} samples, {s.t[0]:.2f}..{s.t[-1]:.2f} s" for k, s in self.sensors.items())
        return f"RawLog({self.path.name!r}, {self.format}; {parts})"


# --- the table parser ------------------------------------------------------------------------


def _open_text(path: Path) -> str:
    """The file's text through the shared reader (:func:`parasim_jax._csv.read_text`):
    a UTF-8 BOM (Excel's "CSV UTF-8") is accepted; UTF-16/UTF-32, other bytes that are not
    UTF-8 and NUL bytes are refused with a ValueError naming the file."""
    return read_text(path, "file")


def _header(path: Path, first_line: str, delimiter: str = ",") -> list[str]:
    names = [h.strip() for h in next(csv.reader([first_line], delimiter=delimiter))]
    if names and names[0].startswith("#"):  # AltOS: "#version,serial,..."
        names[0] = names[0][1:].strip()
    if not any(names):
        raise ValueError(f"{path}: line 1 (the header) is empty")
    return names


def _locate_error(path: Path, lines: list[str], header: list[str], usecols: dict[str, int], missing: set,
                  delimiter: str) -> None:
    """Find the first bad cell by a slow pass and raise a ValueError naming row and column."""
    reader = csv.reader(lines[1:], delimiter=delimiter)
    for row, fields in enumerate(reader, start=1):
        if not fields or all(not f.strip() for f in fields):
            raise ValueError(f"{path}: row {row} (line {row + 1}) is empty")
        if len(fields) != len(header):
            raise ValueError(f"{path}: row {row} (line {row + 1}) has {len(fields)} fields, the header has "
                             f"{len(header)} -- a ragged or truncated row")
        for name, j in usecols.items():
            text = fields[j].strip()
            if text in missing:
                continue
            try:
                v = float(text)
            except ValueError:
                raise ValueError(f"{path}: column {name!r}, row {row} (line {row + 1}): {text!r} is not a number") from None
            if not math.isfinite(v):
                raise ValueError(f"{path}: column {name!r}, row {row} (line {row + 1}): {text!r} (NaN/inf; leave the "
                                 "cell empty for a missing value)")


def read_columns(path: Path, text: str, usecols: Mapping[str, int], *, delimiter: str = ",",
                 missing: tuple[str, ...] = ("",)) -> dict[str, np.ndarray]:
    """Parse the numeric columns ``{name: index}`` of a delimited text with a header line.

    A fast path (NumPy's C parser) reads files without missing cells; a file with empty
    cells, or a bad one, is read by the ``csv`` module, which names the file, column and row
    of the first bad value. Missing cells become NaN.
    """
    lines = text.splitlines()
    if len(lines) < 2:
        raise ValueError(f"{path}: the file has a header but no data rows")
    names = list(usecols)
    cols = [usecols[n] for n in names]
    try:
        arr = np.loadtxt(io.StringIO(text), delimiter=delimiter, skiprows=1, usecols=cols, ndmin=2,
                         dtype=float, comments=None)
        if arr.shape[0] != len(lines) - 1 or not np.all(np.isfinite(arr)):
            raise ValueError("fall back")
        return {n: arr[:, i] for i, n in enumerate(names)}
    except ValueError:
        pass
    header = _header(path, lines[0], delimiter)
    out = {n: np.empty(len(lines) - 1) for n in names}
    miss = set(missing)
    reader = csv.reader(lines[1:], delimiter=delimiter)
    for row, fields in enumerate(reader, start=1):
        if len(fields) != len(header) or not fields:
            _locate_error(path, lines, header, dict(usecols), miss, delimiter)
        for n, j in usecols.items():
            cell = fields[j].strip()
            if cell in miss:
                out[n][row - 1] = np.nan
                continue
            try:
                v = float(cell)
            except ValueError:
                _locate_error(path, lines, header, dict(usecols), miss, delimiter)
                raise  # pragma: no cover - _locate_error raised
            if not math.isfinite(v):
                _locate_error(path, lines, header, dict(usecols), miss, delimiter)
            out[n][row - 1] = v
    return out


# --- AltOS -----------------------------------------------------------------------------------


def _altos_columns(header: list[str]) -> dict[str, int]:
    """Column indices by name; AltOS names two columns ``altitude``: the first is the
    barometric altitude, the second (after ``longitude``) the GPS altitude."""
    idx: dict[str, int] = {}
    for j, h in enumerate(header):
        if h == "altitude" and "altitude" in idx:
            idx["gps_altitude"] = j
        elif h not in idx:
            idx[h] = j
    return idx


def is_altos(header: list[str]) -> bool:
    return all(c in header for c in _ALTOS_REQUIRED)


def _repeated_rows(t: np.ndarray, block: np.ndarray) -> np.ndarray:
    """Rows that repeat the previous row exactly (same time and values): a logger's double
    write. Returns a boolean 'keep' mask."""
    same = np.all(block[1:] == block[:-1], axis=1) & (t[1:] == t[:-1])
    return np.concatenate([[True], ~same])


def read_altos(path: str | os.PathLike) -> RawLog:
    """Read an AltOS CSV export (TeleMetrum, TeleMega, EasyMega ...: "Export data" in AltosUI).

    Quirks handled: the header starts with ``#``; two columns are named ``altitude``
    (barometric, then GPS); GPS values are repeated on every row between fixes (a new fix is
    a row whose GPS clock or position changed); ``2147483647`` means "no value"; rows written
    twice (identical time and values) are dropped; baro samples that share a time stamp but
    differ are replaced by their median (reported).

    Returns:
        :class:`RawLog` with a ``baro`` sensor (``pressure`` [Pa], ``baro_altitude`` [m MSL,
        the logger's standard-atmosphere conversion, kept for comparison only]) and, if the
        logger had GPS, a ``gps`` sensor (``latitude``, ``longitude`` [deg], ``gps_altitude``
        [m MSL], ``nsat``, ``hdop``, ``vdop``, ``pdop``), one sample per fix with at least
        :data:`MIN_SATELLITES` satellites.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not an AltOS export (names the missing columns), a bad cell (file, column,
            row), time going backwards, or no data.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"log file {str(path)!r} does not exist")
    text = _open_text(path)
    first = text.split("\n", 1)[0]
    header = _header(path, first)
    if not is_altos(header):
        missing = [c for c in _ALTOS_REQUIRED if c not in header]
        raise ValueError(f"{path}: not an AltOS export: the header (line 1) has no column(s) {missing}. For "
                         "another logger, describe its columns in a mapping file (see read_generic)")
    idx = _altos_columns(header)
    want = [c for c in ("time", "state", "pressure", "altitude", "height", "latitude", "longitude", "gps_altitude",
                        "nsat", "hdop", "vdop", "pdop", "hour", "minute", "second", "year", "month", "day", "serial",
                        "flight") if c in idx]
    cols = read_columns(path, text, {c: idx[c] for c in want})
    n = cols["time"].shape[0]
    rows = np.arange(1, n + 1)
    removed = []
    t = cols["time"]
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        i = int(back[0]) + 1
        raise ValueError(f"{path}: column 'time', row {i + 1} (line {i + 2}): time goes backwards "
                         f"({t[i]!r} s after {t[i - 1]!r} s at row {i})")
    block = np.stack([cols[c] for c in want], axis=1)
    keep = _repeated_rows(t, block)
    if not keep.all():
        removed.append({"what": "repeated rows", "count": int((~keep).sum()),
                        "reason": "identical time and values as the row before (a double write)"})
    t, rows = t[keep], rows[keep]
    c = {k: v[keep] for k, v in cols.items()}
    # -- barometer: one sample per time stamp
    ut, first_i, counts = np.unique(t, return_index=True, return_counts=True)
    p = c["pressure"]
    if np.any(counts > 1):
        multi = np.flatnonzero(counts > 1)
        p_med = p[first_i].copy()
        for j in multi:  # few: only where a time stamp was shared by rows that differ
            p_med[j] = float(np.median(p[first_i[j]:first_i[j] + counts[j]]))
        removed.append({"what": "shared baro time stamps", "count": int((counts[multi] - 1).sum()),
                        "reason": "rows with the same time but different values: the pressure is their median"})
        p_b = p_med
    else:
        p_b = p[first_i]
    baro_vals = {"pressure": p_b}
    if "altitude" in c:
        baro_vals["baro_altitude"] = c["altitude"][first_i]
    impossible = (p_b <= 0) | (p_b > MAX_PRESSURE_PA)
    if np.any(impossible):
        j = int(np.flatnonzero(impossible)[0])
        raise ValueError(f"{path}: column 'pressure', row {int(rows[first_i[j]])}: {float(p_b[j]):g} Pa is not an air "
                         f"pressure (0 to {MAX_PRESSURE_PA:g} Pa)")
    sensors = {"baro": Sensor("baro", ut, baro_vals, rows[first_i])}
    # -- logger states
    states = []
    if "state" in c:
        s = c["state"].astype(int)
        change = np.flatnonzero(np.concatenate([[True], s[1:] != s[:-1]]))
        states = [(float(t[i]), ALTOS_STATES.get(int(s[i]), f"state {int(s[i])}")) for i in change]
    # -- GPS: one sample per fix
    if all(k in c for k in ("latitude", "longitude", "gps_altitude")):
        lat, lon, alt = c["latitude"], c["longitude"], c["gps_altitude"]
        clock = np.stack([c.get(k, np.zeros_like(lat)) for k in ("hour", "minute", "second")], axis=1)
        key = np.concatenate([np.stack([lat, lon, alt], axis=1), clock], axis=1)
        new = np.concatenate([[True], np.any(key[1:] != key[:-1], axis=1)])
        repeats = int((~new).sum())
        nsat = c.get("nsat", np.full_like(lat, MIN_SATELLITES))
        bad = (lat == ALTOS_NO_VALUE) | (lon == ALTOS_NO_VALUE) | (alt == ALTOS_NO_VALUE)
        bad |= (lat == 0) & (lon == 0)
        few = nsat < MIN_SATELLITES
        fix = new & ~bad & ~few
        if repeats:
            removed.append({"what": "repeated GPS values", "count": repeats,
                            "reason": "AltOS repeats the last fix on every row until the next one"})
        if int((new & (bad | few)).sum()):
            removed.append({"what": "GPS fixes without a position", "count": int((new & (bad | few)).sum()),
                            "reason": f"no value (2147483647), lat = lon = 0 or fewer than {MIN_SATELLITES} satellites"})
        if fix.any():
            vals = {"latitude": lat[fix], "longitude": lon[fix], "gps_altitude": alt[fix]}
            for k in ("nsat", "hdop", "vdop", "pdop"):
                if k in c:
                    v = c[k][fix].copy()
                    v[v == ALTOS_NO_VALUE] = np.nan
                    vals[k] = v
            tg = t[fix]
            ok = np.concatenate([[True], np.diff(tg) > 0])
            sensors["gps"] = Sensor("gps", tg[ok], {k: v[ok] for k, v in vals.items()}, rows[fix][ok])
    info = {"logger": "AltOS", "columns": len(header)}
    for k in ("serial", "flight"):
        if k in c:
            info[k] = int(c[k][0])
    if all(k in c for k in ("year", "month", "day")):
        y, m, d = (int(c[k][np.flatnonzero(c[k] > 0)[0]]) if np.any(c[k] > 0) else 0 for k in ("year", "month", "day"))
        if y:
            info["gps_date"] = f"{2000 + y if y < 100 else y:04d}-{m:02d}-{d:02d}"
    return RawLog(path=path, format="altos", sensors=sensors, logger_states=states, removed=removed, info=info)


# --- generic CSV through a mapping --------------------------------------------------------------

MAPPING_FORMAT = "parasim_jax.logmap"
#: Unit conversions to SI: factor (and offset) per accepted unit, by kind of quantity.
UNITS = {
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "min": 60.0},
    "pressure": {"Pa": 1.0, "hPa": 100.0, "mbar": 100.0, "kPa": 1000.0, "bar": 1e5, "psi": 6894.757293168,
                 "inHg": 3386.389},
    "length": {"m": 1.0, "ft": 0.3048, "km": 1000.0},
    "angle": {"deg": 1.0},
    "count": {"-": 1.0},
}
#: The quantities a mapping may name, the sensor each belongs to and its kind of unit.
QUANTITIES = {
    "pressure": ("baro", "pressure"), "baro_altitude": ("baro", "length"), "baro_height": ("baro", "length"),
    "latitude": ("gps", "angle"), "longitude": ("gps", "angle"), "gps_altitude": ("gps", "length"),
    "nsat": ("gps", "count"), "hdop": ("gps", "count"),
    "north": ("gps", "length"), "east": ("gps", "length"), "up": ("gps", "length"),
}


def _mapping_error(path, msg):
    return ValueError(f"{path}: {msg}")


def read_mapping(path: str | os.PathLike) -> dict:
    """Read and check a column mapping for :func:`read_generic`.

    The file is JSON::

        {"format": "parasim_jax.logmap",
         "delimiter": ",",                      # optional
         "missing": ["", "NaN", "-9999"],       # optional: texts meaning "no value"
         "time": {"column": "t_ms", "unit": "ms"},
         "pressure": {"column": "press", "unit": "hPa"},
         "latitude": {"column": "lat", "unit": "deg"}, "longitude": {...},
         "gps_altitude": {"column": "alt_gps", "unit": "ft"}}

    Quantities: ``pressure``, ``baro_altitude`` (m MSL), ``baro_height`` (above the pad) for
    the barometer; ``latitude``, ``longitude``, ``gps_altitude``, ``nsat``, ``hdop`` or local
    ``north``, ``east``, ``up`` for the position sensor. Units: see :data:`UNITS`.

    Raises:
        ValueError: naming the file and the key.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mapping file {str(path)!r} does not exist")
    try:
        spec = json.loads(read_json_text(path, "mapping file"))  # BOM accepted; UTF-16 etc. named with the file
    except json.JSONDecodeError as e:
        raise _mapping_error(path, f"not valid JSON ({e})") from None
    except RecursionError:
        raise _mapping_error(path, "the JSON is nested too deeply to be a mapping") from None
    if not isinstance(spec, dict) or spec.get("format") != MAPPING_FORMAT:
        raise _mapping_error(path, f"a mapping is a JSON object with \"format\": \"{MAPPING_FORMAT}\"")
    allowed = {"format", "delimiter", "missing", "time", "description", *QUANTITIES}
    unknown = sorted(set(spec) - allowed)
    if unknown:
        raise _mapping_error(path, f"unknown key(s) {unknown}; allowed: {sorted(allowed)}")
    if "time" not in spec:
        raise _mapping_error(path, "no 'time' entry (which column holds the time stamps)")
    for q, entry in spec.items():
        if q in ("format", "delimiter", "missing", "description"):
            continue
        kind = "time" if q == "time" else QUANTITIES[q][1]
        if not isinstance(entry, dict) or not isinstance(entry.get("column"), str):
            raise _mapping_error(path, f"{q!r} must be {{\"column\": NAME, \"unit\": UNIT}}, got {entry!r}")
        unit = entry.get("unit", "-" if kind == "count" else None)
        if unit not in UNITS[kind]:
            raise _mapping_error(path, f"{q!r}: unit {unit!r} is not one of {list(UNITS[kind])}")
        extra = sorted(set(entry) - {"column", "unit"})
        if extra:
            raise _mapping_error(path, f"{q!r}: unknown key(s) {extra}")
    if not any(q in spec for q in ("pressure", "baro_altitude", "baro_height")):
        raise _mapping_error(path, "the mapping names no barometric quantity (pressure, baro_altitude or baro_height)")
    pos = [q in spec for q in ("latitude", "longitude")]
    if any(pos) and not all(pos):
        raise _mapping_error(path, "give both 'latitude' and 'longitude'")
    if not isinstance(spec.get("missing", []), list):
        raise _mapping_error(path, "'missing' must be a list of texts")
    return spec


def read_generic(path: str | os.PathLike, mapping: str | os.PathLike | Mapping) -> RawLog:
    """Read any logger's CSV through a column/unit mapping (:func:`read_mapping`).

    Each quantity is sampled where its cell is not missing, so a barometer and a GPS logged
    at different rates in one file keep their own time stamps.

    Raises:
        ValueError: a mapped column absent from the header, a bad cell (file, column, row),
            time not increasing, a sensor with fewer than 2 samples.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"log file {str(path)!r} does not exist")
    spec = read_mapping(mapping) if not isinstance(mapping, Mapping) else dict(mapping)
    delimiter = spec.get("delimiter", ",")
    text = _open_text(path)
    header = _header(path, text.split("\n", 1)[0], delimiter)
    usecols = {}
    for q, entry in spec.items():
        if q in ("format", "delimiter", "missing", "description"):
            continue
        col = entry["column"]
        if col not in header:
            raise ValueError(f"{path}: column {col!r} (mapped to {q!r}) is not in the header (line 1): {header}")
        if header.count(col) > 1:
            raise ValueError(f"{path}: column {col!r} appears more than once in the header; rename it")
        usecols[q] = header.index(col)
    missing = tuple(["", *[str(m) for m in spec.get("missing", [])]])
    cols = read_columns(path, text, usecols, delimiter=delimiter, missing=missing)
    for m in spec.get("missing", []):  # numeric sentinels given as numbers
        try:
            mv = float(m)
        except (TypeError, ValueError):
            continue
        for v in cols.values():
            v[v == mv] = np.nan
    n = cols["time"].shape[0]
    rows = np.arange(1, n + 1)
    t = cols.pop("time") * UNITS["time"][spec["time"]["unit"]]
    if np.any(np.isnan(t)):
        i = int(np.flatnonzero(np.isnan(t))[0]) + 1
        raise ValueError(f"{path}: column {spec['time']['column']!r}, row {i} (line {i + 1}): the time is missing")
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        i = int(back[0]) + 2
        raise ValueError(f"{path}: column {spec['time']['column']!r}, row {i} (line {i + 1}): time goes backwards")
    by_sensor: dict[str, dict[str, np.ndarray]] = {}
    for q, v in cols.items():
        sensor, kind = QUANTITIES[q]
        by_sensor.setdefault(sensor, {})[q] = v * UNITS[kind][spec[q].get("unit", "-")]
    sensors = {}
    removed = []
    for name, vals in by_sensor.items():
        present = np.any(np.stack([np.isfinite(v) for v in vals.values()]), axis=0)
        keep = present & np.concatenate([[True], np.diff(t) > 0])
        if int((present & ~keep).sum()):
            removed.append({"what": f"{name} samples at a repeated time", "count": int((present & ~keep).sum()),
                            "reason": "a time stamp equal to the previous row's: the first is kept"})
        if keep.sum() < 2:
            raise ValueError(f"{path}: the {name} quantities ({', '.join(vals)}) have {int(keep.sum())} sample(s); "
                             "at least 2 are needed")
        sensors[name] = Sensor(name, t[keep], {k: v[keep] for k, v in vals.items()}, rows[keep])
    return RawLog(path=path, format="generic", sensors=sensors, logger_states=[], removed=removed,
                  info={"logger": "generic CSV", "mapping": {k: v for k, v in spec.items() if k != "format"}})


def read_raw_log(path: str | os.PathLike, mapping: str | os.PathLike | Mapping | None = None) -> RawLog:
    """Read a logger's file: an AltOS export is recognised by its header; anything else
    needs a ``mapping`` (:func:`read_mapping`)."""
    if mapping is not None:
        return read_generic(path, mapping)
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"log file {str(path)!r} does not exist")
    header = _header(path, _open_text(path).split("\n", 1)[0])
    if is_altos(header):
        return read_altos(path)
    raise ValueError(f"{path}: not a log format parasim_jax recognises (the header is not an AltOS export's: "
                     f"{', '.join(header[:8])}{' ...' if len(header) > 8 else ''}); describe its columns in a mapping "
                     "file and pass it as mapping= (or --mapping)")
