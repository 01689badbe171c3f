"""Reading a wind-input table from CSV, with errors that name the file, column and row."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..model._wind import TimeTableWind
from .._csv import read_numeric_csv
from ._flightdata import check_times

_REQUIRED = ("t", "wind_x", "wind_y")
_OPTIONAL = ("wind_z",)


def _select(path: Path):
    def select(header: list[str]) -> list[str]:
        missing = [c for c in _REQUIRED if c not in header]
        if missing:
            raise ValueError(
                f"{path}: missing column(s) {', '.join(repr(c) for c in missing)} in the header "
                f"(found {header}; required {list(_REQUIRED)}, optional {list(_OPTIONAL)})"
            )
        return [c for c in _REQUIRED + _OPTIONAL if c in header]

    return select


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
    _, values = read_numeric_csv(path, _select(path), what="wind file")
    rows = values["t"].shape[0]
    if rows < 2:
        raise ValueError(f"{path}: the wind table needs at least 2 data rows, found {rows}")
    check_times(values["t"], f"{path}: ")
    vel = np.stack([values[c] for c in ("wind_x", "wind_y", "wind_z") if c in values], axis=1)
    return TimeTableWind.from_table(values["t"], vel)
