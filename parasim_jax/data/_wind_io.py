"""Reading a wind-input table from CSV, with errors that name the file, column and row."""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

import numpy as np

from ..model._wind import TimeTableWind

_REQUIRED = ("t", "wind_x", "wind_y")
_OPTIONAL = ("wind_z",)


def load_wind_csv(path: str | os.PathLike) -> TimeTableWind:
    """Load a time-tabulated NED wind from a CSV file.

    The file has a header row and one row per sample with columns ``t`` [s], ``wind_x``
    (toward north) and ``wind_y`` (toward east) [m/s], and optionally ``wind_z`` (down)
    [m/s]; other columns are ignored. Rows are numbered from 1 for the first data row (the
    header is line 1 of the file, data row ``k`` is line ``k + 1``).

    Args:
        path: the CSV file.

    Returns:
        A :class:`parasim_jax.TimeTableWind` (cubic spline in time, held at the end values
        outside the table).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: empty file, missing columns, a row with the wrong number of fields, a
            value that is not a number or is NaN/inf, fewer than 2 rows, or times that are
            not strictly increasing (duplicates included). The message names the file, the
            column and the row.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"wind file {str(path)!r} does not exist")
    with open(path, newline="") as f:
        reader = csv.reader(f)
        try:
            header = next(reader)
        except StopIteration:
            raise ValueError(f"{path}: the wind file is empty (expected a header with columns {', '.join(_REQUIRED)})") from None
        header = [h.strip() for h in header]
        missing = [c for c in _REQUIRED if c not in header]
        if missing:
            raise ValueError(
                f"{path}: missing column(s) {', '.join(repr(c) for c in missing)} in the header "
                f"(found {header}; required {list(_REQUIRED)}, optional {list(_OPTIONAL)})"
            )
        dupes = sorted({h for h in header if header.count(h) > 1 and h in _REQUIRED + _OPTIONAL})
        if dupes:
            raise ValueError(f"{path}: column(s) {dupes} appear more than once in the header")
        cols = [c for c in _REQUIRED + _OPTIONAL if c in header]
        idx = {c: header.index(c) for c in cols}
        values: dict[str, list[float]] = {c: [] for c in cols}
        row = 0
        for row, fields in enumerate(reader, start=1):
            if not fields or all(not x.strip() for x in fields):
                raise ValueError(f"{path}: row {row} (line {row + 1}) is empty")
            if len(fields) != len(header):
                raise ValueError(
                    f"{path}: row {row} (line {row + 1}) has {len(fields)} fields, the header has {len(header)}"
                )
            for c in cols:
                text = fields[idx[c]].strip()
                try:
                    v = float(text)
                except ValueError:
                    raise ValueError(f"{path}: column {c!r}, row {row} (line {row + 1}): {text!r} is not a number") from None
                if not math.isfinite(v):
                    raise ValueError(f"{path}: column {c!r}, row {row} (line {row + 1}) is {text!r} (NaN/inf not allowed)")
                values[c].append(v)
    if row < 2:
        raise ValueError(f"{path}: the wind table needs at least 2 data rows, found {row}")
    t = np.asarray(values["t"])
    d = np.diff(t)
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        i = int(bad[0])  # rows i+1 and i+2 (1-based)
        what = "duplicate time" if d[i] == 0 else "time goes backwards"
        raise ValueError(
            f"{path}: column 't' must be strictly increasing: {what} at row {i + 2} (line {i + 3}): "
            f"t = {float(t[i + 1]):g} s after t = {float(t[i]):g} s at row {i + 1}"
        )
    vel = np.stack([np.asarray(values[c]) for c in ("wind_x", "wind_y", "wind_z") if c in values], axis=1)
    return TimeTableWind.from_table(t, vel)
