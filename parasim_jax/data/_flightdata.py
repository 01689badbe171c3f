"""Flight-test measurements (:class:`FlightData`) and their CSV + JSON-sidecar file format.

A dataset is two files with the same stem (see ``data/README.md`` for an example):

* ``flight.csv`` -- a header ``t,<channels...>,<inputs...>`` and one row per sample; ``t`` in
  seconds, channels named as :data:`parasim_jax.OUTPUT_NAMES`, inputs ``wind_x, wind_y[, wind_z]``
  (NED wind, m/s). Values are written at full float precision (``repr``), so a write-read
  round trip is exact. An **empty cell in a channel column** means "that channel was not
  sampled at this time" (multi-rate logs: a 10 Hz barometer beside a 1 Hz GPS on one time
  grid); it reads as NaN in :attr:`FlightData.channels`. ``t`` and the inputs may not have
  empty cells, and the text ``nan``/``inf`` is rejected everywhere. A UTF-8 byte-order
  mark at the start of the file (Excel's "CSV UTF-8") is accepted.
* ``flight.json`` -- ``{"format": "parasim_jax.flightdata", "version": 1, "channels": [...],
  "inputs": [...], "units": {...}, "metadata": {...}}``.

Rows in error messages are counted like a person reads the CSV: **row 1 is the first data
row** (line 2 of the file; the header is line 1), and messages give both.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from .._csv import _where, read_json_text, read_numeric_csv, read_text  # noqa: F401 (read_text re-exported); the shared readers (importable from here too)
from .._simulate import OUTPUT_NAMES, OUTPUT_UNITS
from ..model._wind import TimeTableWind

FORMAT = "parasim_jax.flightdata"
VERSION = 1
INPUT_NAMES = ("wind_x", "wind_y", "wind_z")
INPUT_UNITS = {"wind_x": "m/s", "wind_y": "m/s", "wind_z": "m/s"}
#: The measured outputs of the paper's study (inertial position and velocity, Figs 10-15).
PAPER_CHANNELS = ("X", "Y", "Z", "Xdot", "Ydot", "Zdot")
#: The SI unit every column must carry (the simulator works in SI; convert before loading).
STANDARD_UNITS = {"t": "s", **OUTPUT_UNITS, **INPUT_UNITS}


#: The fewest samples a flight-data file may have, in all and per channel: what the study
#: report's statistics and the diagnosis's residual tests need, so that a file the reader
#: accepts is never refused later, after the long work. (An in-memory :class:`FlightData`
#: needs only 2, for tests and subsets.)
MIN_SAMPLES = 10


def check_times(t: np.ndarray, prefix: str, rows: str = "file") -> None:
    """Raise ``ValueError`` unless ``t`` is strictly increasing, naming the offending rows.

    ``rows="file"`` numbers rows from 1 (first data row of a CSV, line = row + 1);
    ``rows="index"`` names 0-based array indices.
    """
    d = np.diff(t)
    bad = np.flatnonzero(d <= 0)
    if not bad.size:
        return
    i = int(bad[0])
    what = "duplicate time" if d[i] == 0 else "time goes backwards"
    if rows == "file":
        at, before = _where(i + 2), f"row {i + 1}"
    else:
        at, before = f"index {i + 1} (0-based)", f"index {i}"
    raise ValueError(
        f"{prefix}column 't' must be strictly increasing: {what} at {at}: "
        f"t = {float(t[i + 1])!r} s after t = {float(t[i])!r} s at {before}"
    )


# --- FlightData ------------------------------------------------------------------------------


def _as_column(name: str, values, n: int | None, kind: str, allow_nan: bool = False) -> np.ndarray:
    try:
        a = np.array(values, dtype=float)  # a copy: the dataset owns its arrays
    except (TypeError, ValueError) as e:
        raise ValueError(f"FlightData: {kind} {name!r} is not a numeric array ({e})") from None
    if a.ndim != 1:
        raise ValueError(f"FlightData: {kind} {name!r} must be 1-D, got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise ValueError(f"FlightData: {kind} {name!r} has {a.shape[0]} samples, t has {n} (mismatched lengths)")
    bad = np.flatnonzero(np.isinf(a) if allow_nan else ~np.isfinite(a))
    if bad.size:
        i = int(bad[0])
        note = " (NaN marks a missing sample; inf is never allowed)" if allow_nan else ""
        raise ValueError(
            f"FlightData: {kind} {name!r} has a non-finite value {a[i]!r} at index {i} (0-based; "
            f"{bad.size} non-finite value(s) in all){note}"
        )
    if allow_nan:
        present = int(np.sum(~np.isnan(a)))
        if present < 2:
            raise ValueError(
                f"FlightData: {kind} {name!r} has {present} sample(s) present (the rest NaN = not sampled); "
                "a channel needs at least 2"
            )
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class FlightData:
    """Measured outputs and recorded inputs of one flight test (plain NumPy, not a pytree).

    Attributes:
        t: sample times [s], shape ``(n,)``, strictly increasing, ``n >= 2``.
        channels: measured output channels, each ``(n,)``, named as
            :data:`parasim_jax.OUTPUT_NAMES` (the paper's study needs ``X, Y, Z, Xdot, Ydot,
            Zdot``; ``phi, theta, psi, p, q, r`` are optional). At least one channel.
            **NaN means "channel not sampled at t[i]"** (multi-rate data: e.g. a 10 Hz
            barometric Z beside 1 Hz GPS positions on the union of their sample times); see
            :meth:`mask`, :meth:`sample_times`, :meth:`n_samples`. Every channel needs at
            least 2 samples present, and every time row at least one channel present.
        inputs: recorded inputs at the sample times, each ``(n,)``, finite everywhere:
            ``wind_x, wind_y`` and optionally ``wind_z`` (NED velocity of the air, m/s). May
            be empty (still air).
        units: the unit of every column, ``t`` included; must be the SI unit the simulator
            uses (:data:`STANDARD_UNITS`: m, m/s, rad, rad/s, s).
        metadata: JSON-serialisable facts about the test (name, description, source,
            rate_hz, noise, datum_altitude_m, ...).

    Arrays are copied and made read-only; ``channels`` and ``inputs`` are stored in
    canonical order (``OUTPUT_NAMES``, ``wind_x, wind_y, wind_z``).

    Raises:
        ValueError: mismatched lengths, inf in a channel or NaN/inf in ``t`` or an input
            (naming the column and the 0-based index), a channel with fewer than 2 samples
            present, a time row where no channel is present (naming the index),
            non-increasing or duplicate times (naming the indices), unknown channel or input
            names, ``wind_z`` without ``wind_x``/``wind_y``, missing or non-SI units,
            metadata that is not JSON-serialisable.
    """

    t: np.ndarray
    channels: Mapping[str, np.ndarray]
    inputs: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)
    units: Mapping[str, str] = dataclasses.field(default_factory=dict)
    metadata: Mapping = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        t = _as_column("t", self.t, None, "column")
        n = t.shape[0]
        if n < 2:
            raise ValueError(f"FlightData: needs at least 2 samples, got {n}")
        check_times(t, "FlightData: ", rows="index")
        for kind, mapping, allowed in (("channel", self.channels, OUTPUT_NAMES), ("input", self.inputs, INPUT_NAMES)):
            if not isinstance(mapping, Mapping):
                raise ValueError(f"FlightData: {kind}s must be a dict of name -> array, got {type(mapping).__name__}")
            unknown = [k for k in mapping if k not in allowed]
            if unknown:
                raise ValueError(f"FlightData: unknown {kind} name(s) {unknown}; allowed: {list(allowed)}")
        if not self.channels:
            raise ValueError(f"FlightData: no measured channels (expected some of {list(OUTPUT_NAMES)})")
        channels = {k: _as_column(k, self.channels[k], n, "channel", allow_nan=True)
                    for k in OUTPUT_NAMES if k in self.channels}
        empty = np.flatnonzero(np.all(np.isnan(np.stack(list(channels.values()), axis=1)), axis=1))
        if empty.size:
            i = int(empty[0])
            raise ValueError(
                f"FlightData: no channel is present at index {i} (0-based, t = {float(t[i])!r} s; {empty.size} such "
                "row(s) in all): every time row needs at least one sampled channel (drop the row)"
            )
        inputs = {k: _as_column(k, self.inputs[k], n, "input") for k in INPUT_NAMES if k in self.inputs}
        if inputs and not {"wind_x", "wind_y"} <= set(inputs):
            raise ValueError(f"FlightData: wind inputs need both 'wind_x' and 'wind_y' (got {list(inputs)})")
        columns = ["t", *channels, *inputs]
        units = dict(self.units)
        missing = [c for c in columns if c not in units]
        if missing:
            raise ValueError(
                f"FlightData: missing unit(s) for column(s) {missing} (units must be given for every column; "
                f"expected {[STANDARD_UNITS[c] for c in missing]})"
            )
        extra = [c for c in units if c not in columns]
        if extra:
            raise ValueError(f"FlightData: units given for column(s) {extra} that are not in the data")
        for c in columns:
            if units[c] != STANDARD_UNITS[c]:
                raise ValueError(
                    f"FlightData: column {c!r} has unit {units[c]!r}; parasim_jax works in SI and expects "
                    f"{STANDARD_UNITS[c]!r} (convert the values before building the dataset)"
                )
        try:
            metadata = json.loads(json.dumps(dict(self.metadata), allow_nan=False))
        except (TypeError, ValueError) as e:
            raise ValueError(f"FlightData: metadata must be JSON-serialisable (plain str/int/float/list/dict): {e}") from None
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "channels", channels)
        object.__setattr__(self, "inputs", inputs)
        object.__setattr__(self, "units", {c: units[c] for c in columns})
        object.__setattr__(self, "metadata", metadata)

    @classmethod
    def from_arrays(cls, t, channels: Mapping, inputs: Mapping | None = None, metadata: Mapping | None = None) -> "FlightData":
        """Build a dataset in SI units, filling ``units`` from :data:`STANDARD_UNITS`."""
        inputs = dict(inputs or {})
        units = {c: STANDARD_UNITS.get(c, "?") for c in ("t", *channels, *inputs)}
        return cls(t=t, channels=dict(channels), inputs=inputs, units=units, metadata=dict(metadata or {}))

    # --- views ---------------------------------------------------------------------------

    @property
    def channel_names(self) -> tuple[str, ...]:
        """Measured channels, in ``OUTPUT_NAMES`` order."""
        return tuple(self.channels)

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(self.inputs)

    @property
    def columns(self) -> tuple[str, ...]:
        """All columns as written to the CSV: ``t``, channels, inputs."""
        return ("t", *self.channels, *self.inputs)

    @property
    def duration(self) -> float:
        """``t[-1] - t[0]`` [s]."""
        return float(self.t[-1] - self.t[0])

    @property
    def rate_hz(self) -> float:
        """Sample rate of the time grid ``t`` from its median step [Hz] (see
        :meth:`channel_rate_hz` for one channel's own rate)."""
        return float(1.0 / np.median(np.diff(self.t)))

    # --- multi-rate views -----------------------------------------------------------------

    def _channel(self, name: str) -> np.ndarray:
        if name not in self.channels:
            raise ValueError(f"FlightData {self.name!r}: channel {name!r} not measured; available: {list(self.channels)}")
        return self.channels[name]

    def mask(self, name: str) -> np.ndarray:
        """``(n,)`` bool, True where channel ``name`` was sampled (its value is not NaN).

        Raises:
            ValueError: ``name`` is not a measured channel.
        """
        return ~np.isnan(self._channel(name))

    def masks(self, names: Iterable[str] | None = None) -> np.ndarray:
        """``(n, k)`` bool, column j True where channel ``names[j]`` was sampled (default all
        channels, ``OUTPUT_NAMES`` order; the columns of :meth:`measurements`).

        Raises:
            ValueError: a requested channel was not measured.
        """
        names = self.channel_names if names is None else tuple(names)
        if not names:
            return np.ones((len(self), 0), dtype=bool)
        return np.stack([self.mask(c) for c in names], axis=1)

    def sample_times(self, name: str) -> np.ndarray:
        """The times [s] at which channel ``name`` was sampled, ``t[mask(name)]``."""
        return self.t[self.mask(name)]

    def n_samples(self, name: str) -> int:
        """How many samples channel ``name`` has (its non-NaN values)."""
        return int(np.sum(self.mask(name)))

    def channel_rate_hz(self, name: str) -> float:
        """Channel ``name``'s own sample rate from the median step of :meth:`sample_times` [Hz]."""
        return float(1.0 / np.median(np.diff(self.sample_times(name))))

    @property
    def is_multirate(self) -> bool:
        """True when some channel is missing at some time (any NaN in ``channels``)."""
        return any(bool(np.any(np.isnan(v))) for v in self.channels.values())

    def first_sample(self, names: Iterable[str] | None = None) -> dict[str, float]:
        """Each channel's first *present* value (``{name: value}``; default all channels).

        On a single-rate dataset this is row 0; on multi-rate data a channel's first sample
        may come later than ``t[0]`` (see :meth:`sample_times`). Use it instead of
        ``channels[c][0]``, which is NaN where ``c`` was not sampled at ``t[0]``.
        """
        names = self.channel_names if names is None else tuple(names)
        return {c: float(self._channel(c)[np.flatnonzero(self.mask(c))[0]]) for c in names}

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def column(self, name: str) -> np.ndarray:
        """Any column (``t``, a channel or an input) by name."""
        if name == "t":
            return self.t
        if name in self.channels:
            return self.channels[name]
        if name in self.inputs:
            return self.inputs[name]
        raise KeyError(f"no column {name!r}; available: {list(self.columns)}")

    def measurements(self, names: Iterable[str] | None = None) -> np.ndarray:
        """Measured outputs as an ``(n, k)`` array, columns in the order of ``names``; NaN
        where a channel was not sampled (:meth:`masks` gives the same-shaped mask).

        Args:
            names: channels to stack (default: all, in ``OUTPUT_NAMES`` order).

        Raises:
            ValueError: a requested channel was not measured.
        """
        names = self.channel_names if names is None else tuple(names)
        missing = [c for c in names if c not in self.channels]
        if missing:
            raise ValueError(f"FlightData {self.name!r}: channel(s) {missing} not measured; available: {list(self.channels)}")
        if not names:
            return np.zeros((len(self), 0))
        return np.stack([self.channels[c] for c in names], axis=1)

    def wind(self) -> TimeTableWind:
        """The recorded wind as a :class:`parasim_jax.TimeTableWind` (a spline through the samples).

        Without wind inputs, a zero wind on the same time grid (still air), so the type and
        shapes do not depend on whether wind was recorded.
        """
        n = len(self)
        vel = np.stack([self.inputs.get(c, np.zeros(n)) for c in INPUT_NAMES], axis=1)
        return TimeTableWind.from_table(self.t, vel)

    @property
    def name(self) -> str:
        return str(self.metadata.get("name", "unnamed"))

    def subset(self, t_max: float | None = None, every: int = 1) -> "FlightData":
        """The samples with ``t <= t_max``, then every ``every``-th of them (from the first).

        Metadata is kept; ``rate_hz`` (if present) is divided by ``every`` and a ``subset``
        entry records what was taken. On multi-rate data the rows are taken as they are
        (missing samples stay missing).

        Raises:
            ValueError: ``every < 1`` or fewer than 2 samples left, or (multi-rate data) a
                channel left with fewer than 2 samples present.
        """
        if int(every) != every or every < 1:
            raise ValueError(f"subset: every must be a positive integer, got {every!r}")
        every = int(every)
        keep = np.ones(len(self), bool) if t_max is None else self.t <= t_max
        idx = np.flatnonzero(keep)[::every]
        if idx.size < 2:
            raise ValueError(f"subset(t_max={t_max}, every={every}) leaves {idx.size} sample(s); at least 2 are needed")
        meta = dict(self.metadata)
        if every > 1 and isinstance(meta.get("rate_hz"), (int, float)):
            meta["rate_hz"] = meta["rate_hz"] / every
        meta["subset"] = {"t_max": None if t_max is None else float(t_max), "every": every, "of_n_samples": len(self)}
        return FlightData(
            t=self.t[idx],
            channels={k: v[idx] for k, v in self.channels.items()},
            inputs={k: v[idx] for k, v in self.inputs.items()},
            units=dict(self.units),
            metadata=meta,
        )

    def summary(self) -> str:
        """A multi-line, human-readable description: metadata and each column's range."""
        lines = [repr(self)]
        for key in ("description", "source", "noise_description"):
            if key in self.metadata:
                lines.append(f"  {key}: {self.metadata[key]}")
        multi = self.is_multirate
        for c in self.columns:
            v = self.column(c)
            kind = "time" if c == "t" else ("channel" if c in self.channels else "input")
            line = f"  {c:>6} [{self.units[c]:>5}] {kind:<7} {np.nanmin(v):12.4g} .. {np.nanmax(v):12.4g}"
            if multi and c in self.channels:
                line += f"  {self.n_samples(c):>6} samples at {self.channel_rate_hz(c):.3g} Hz"
            lines.append(line)
        return "\n".join(lines)

    def __repr__(self) -> str:
        ins = ", ".join(self.inputs) if self.inputs else "none (still air)"
        if self.is_multirate:
            chans = ", ".join(f"{c} ({self.n_samples(c)})" for c in self.channels)
            chans = f"multi-rate channels (samples) {chans}"
        else:
            chans = f"channels {', '.join(self.channels)}"
        return (
            f"FlightData({self.name!r}: {len(self)} samples, t = {self.t[0]:g}..{self.t[-1]:g} s at "
            f"{self.rate_hz:.3g} Hz; {chans}; inputs {ins})"
        )


# --- files -----------------------------------------------------------------------------------


def _paths(path: str | os.PathLike) -> tuple[Path, Path]:
    path = Path(path)
    if path.suffix not in (".csv", ".json"):
        raise ValueError(
            f"{path}: a flight-data path must end in .csv or .json (the CSV and its JSON sidecar share a stem)"
        )
    return path.with_suffix(".csv"), path.with_suffix(".json")


def write_flight_data(data: FlightData, path: str | os.PathLike) -> tuple[Path, Path]:
    """Write ``data`` as ``<stem>.csv`` + ``<stem>.json`` (overwriting them).

    Values are written with ``repr(float)``, the shortest text that reads back to the same
    double, so :func:`read_flight_data` returns identical arrays; a missing channel sample
    (NaN) is written as an empty cell, so the missing positions round-trip too.

    Args:
        data: the dataset.
        path: ``<stem>.csv`` or ``<stem>.json``; both files are written.

    Returns:
        ``(csv_path, json_path)``.
    """
    if not isinstance(data, FlightData):
        raise ValueError(f"write_flight_data needs a FlightData, got {type(data).__name__}")
    csv_path, json_path = _paths(path)
    cols = data.columns
    arrays = [data.column(c) for c in cols]
    with open(csv_path, "w", newline="") as f:
        f.write(",".join(cols) + "\n")
        for row in zip(*arrays):
            f.write(",".join("" if v != v else repr(float(v)) for v in row) + "\n")
    sidecar = {
        "format": FORMAT,
        "version": VERSION,
        "channels": list(data.channels),
        "inputs": list(data.inputs),
        "units": dict(data.units),
        "metadata": data.metadata,
    }
    json_path.write_text(json.dumps(sidecar, indent=2, allow_nan=False) + "\n")
    return csv_path, json_path


def _read_sidecar(json_path: Path, csv_path: Path) -> dict:
    try:
        side = json.loads(read_json_text(json_path, "JSON sidecar"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{json_path}: not valid JSON ({e})") from None
    except RecursionError:
        raise ValueError(f"{json_path}: the JSON is nested too deeply to be a flight-data sidecar") from None
    if not isinstance(side, dict):
        raise ValueError(f"{json_path}: the sidecar must be a JSON object, got {type(side).__name__}")
    if side.get("format") != FORMAT:
        raise ValueError(f"{json_path}: 'format' is {side.get('format')!r}, expected {FORMAT!r}")
    version = side.get("version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ValueError(f"{json_path}: 'version' must be an integer, got {version!r}")
    if version != VERSION:
        newer = " (written by a newer parasim_jax?)" if version > VERSION else ""
        raise ValueError(f"{json_path}: unsupported flight-data version {version}{newer}; this reader reads version {VERSION}")
    for key in ("channels", "inputs", "units", "metadata"):
        if key not in side:
            raise ValueError(f"{json_path}: the sidecar has no {key!r} entry")
    for key, allowed in (("channels", OUTPUT_NAMES), ("inputs", INPUT_NAMES)):
        names = side[key]
        if not isinstance(names, list) or not all(isinstance(x, str) for x in names):
            raise ValueError(f"{json_path}: {key!r} must be a list of column names, got {names!r}")
        for c in names:
            if c not in allowed:
                raise ValueError(f"{json_path}: unknown {key[:-1]} column {c!r} in {key!r}; allowed: {list(allowed)}")
        dupes = sorted({c for c in names if names.count(c) > 1})
        if dupes:
            raise ValueError(f"{json_path}: column(s) {dupes} listed more than once in {key!r}")
    if not side["channels"]:
        raise ValueError(f"{json_path}: 'channels' is empty (a dataset needs at least one measured channel)")
    units = side["units"]
    if not isinstance(units, dict):
        raise ValueError(f"{json_path}: 'units' must be an object mapping column -> unit, got {units!r}")
    declared = ["t", *side["channels"], *side["inputs"]]
    for c in declared:
        if c not in units:
            raise ValueError(f"{json_path}: missing unit for column {c!r} in 'units' (expected {STANDARD_UNITS[c]!r})")
        if units[c] != STANDARD_UNITS[c]:
            raise ValueError(
                f"{json_path}: column {c!r} has unit {units[c]!r}, expected {STANDARD_UNITS[c]!r} (SI; convert "
                f"{csv_path.name} before loading)"
            )
    for c in units:
        if c not in declared:
            raise ValueError(f"{json_path}: 'units' names column {c!r}, which is not declared in 'channels' or 'inputs'")
    if not isinstance(side["metadata"], dict):
        raise ValueError(f"{json_path}: 'metadata' must be a JSON object, got {type(side['metadata']).__name__}")
    return side


def read_flight_data(path: str | os.PathLike) -> FlightData:
    """Read and validate a flight-test dataset (``<stem>.csv`` + ``<stem>.json``).

    Args:
        path: the CSV or the JSON sidecar; the other file is found by its stem.

    Returns:
        :class:`FlightData`.

    Raises:
        FileNotFoundError: ``path`` itself does not exist.
        ValueError: the partner file (sidecar or CSV) is missing; wrong ``format``/``version``;
            unknown, missing, duplicate or undeclared columns (in either file); missing or
            non-SI units; ragged or empty rows; values that are not numbers or are NaN/inf
            (the text); an empty cell in ``t`` or an input; a channel with fewer than 2 samples;
            a row where every channel is empty; non-increasing or duplicate times; fewer than
            2 rows. Messages name the file, the column and the row (row 1 = first data row =
            line 2 of the CSV). An empty channel cell is a missing sample (NaN).
    """
    path = Path(path)
    csv_path, json_path = _paths(path)
    if not path.is_file():
        raise FileNotFoundError(f"flight-data file {str(path)!r} does not exist")
    if not json_path.is_file():
        raise ValueError(f"{csv_path}: the JSON sidecar {json_path} is missing (it holds the units and metadata)")
    if not csv_path.is_file():
        raise ValueError(f"{json_path}: the measurement file {csv_path} is missing")
    side = _read_sidecar(json_path, csv_path)
    declared = ["t", *side["channels"], *side["inputs"]]

    def select(header: list[str]) -> list[str]:
        for c in declared:
            if c not in header:
                raise ValueError(
                    f"{csv_path}: missing column {c!r} in the header (line 1): declared in {json_path.name} but "
                    f"not in the CSV (header: {','.join(header)})"
                )
        for c in header:
            if c not in declared:
                known = c in STANDARD_UNITS
                hint = "a known name, but not declared" if known else "an unknown column name"
                raise ValueError(
                    f"{csv_path}: column {c!r} in the header (line 1) is not declared in {json_path.name} ({hint}; "
                    f"declared: {declared})"
                )
        return declared

    _, values = read_numeric_csv(csv_path, select, what="flight-data CSV", allow_missing=side["channels"])
    n = values["t"].shape[0]
    if n < MIN_SAMPLES:
        raise ValueError(f"{csv_path}: a flight-data file needs at least {MIN_SAMPLES} data rows, found {n}")
    check_times(values["t"], f"{csv_path}: ")
    for c in side["channels"]:
        present = int(np.sum(~np.isnan(values[c])))
        if present < MIN_SAMPLES:
            raise ValueError(f"{csv_path}: column {c!r} has {present} sample(s) (the other cells are empty); "
                             f"a channel needs at least {MIN_SAMPLES}")
    empty = np.flatnonzero(np.all(np.isnan(np.stack([values[c] for c in side["channels"]], axis=1)), axis=1))
    if empty.size:
        row = int(empty[0]) + 1
        raise ValueError(f"{csv_path}: {_where(row)} has no channel value (every channel cell is empty; "
                         f"{empty.size} such row(s)); each row needs at least one sampled channel")
    try:
        return FlightData(
            t=values["t"],
            channels={c: values[c] for c in side["channels"]},
            inputs={c: values[c] for c in side["inputs"]},
            units=side["units"],
            metadata=side["metadata"],
        )
    except ValueError as e:  # anything the file checks above did not already catch
        raise ValueError(f"{csv_path}: {e}") from None
