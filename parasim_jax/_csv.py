"""Reading the package's CSV and text inputs: UTF-8 text whose errors name the file, and
numeric CSV columns whose errors name the file, the column and the row.

The one reader of flight-data CSVs and wind tables (:mod:`parasim_jax.data`), soundings
(:mod:`parasim_jax.model`), loggers' files and mappings (:mod:`parasim_jax.logs`) and the
CLIs' JSON options: a top-level module below every folder, so that none imports another for
it (``read_text`` and ``read_numeric_csv`` stay importable from ``parasim_jax.data._flightdata``).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np


#: The largest JSON file read (system, atmosphere, mapping, estimate, sidecar and truth files
#: are a few kB): a bigger one is refused, naming the file, before it is parsed (a 64 MB file
#: took about 6 s to parse before it was refused as the wrong thing).
MAX_JSON_BYTES = 4 * 2**20


def read_text(path, what: str = "file", max_bytes: int | None = None) -> str:
    """The text of ``path`` as UTF-8; a UTF-8 byte-order mark (Excel's "CSV UTF-8") is
    skipped. A UTF-16/UTF-32 file or any other bytes that are not UTF-8 give a
    ``ValueError`` that names the file (and the byte), never a bare ``UnicodeDecodeError``.
    ``max_bytes``: a larger file is refused (``ValueError`` naming it and its size) before
    it is read."""
    path = Path(path)
    if max_bytes is not None:
        try:
            size = path.stat().st_size
        except OSError as e:
            raise ValueError(f"{path}: cannot read the {what} ({e.strerror or e})") from None
        if size > max_bytes:
            raise ValueError(f"{path}: the {what} is {size / 2**20:.1f} MiB, more than the {max_bytes / 2**20:g} MiB "
                             f"a {what} can be; is it the right file?")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ValueError(f"{path}: cannot read the {what} ({e.strerror or e})") from None
    for bom, enc in ((b"\xff\xfe\x00\x00", "UTF-32"), (b"\x00\x00\xfe\xff", "UTF-32"),
                     (b"\xff\xfe", "UTF-16"), (b"\xfe\xff", "UTF-16")):
        if raw.startswith(bom):
            raise ValueError(f"{path}: the {what} is {enc} encoded; save it as UTF-8 (Excel: \"CSV UTF-8\") or ASCII")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise ValueError(f"{path}: the {what} is not UTF-8 text (byte {e.start}, line {line}: "
                         f"{raw[e.start:e.start + 1]!r}); save it as UTF-8 or ASCII") from None
    if "\x00" in text:
        i = text.index("\x00")
        raise ValueError(f"{path}: the {what} holds a NUL byte (line {text.count(chr(10), 0, i) + 1}); "
                         "it is not a text file (UTF-16 without a byte-order mark?)")
    return text


def _where(row: int) -> str:
    return f"row {row} (line {row + 1})"


def read_numeric_csv(
    path: Path, select: Callable[[list[str]], Sequence[str]], what: str = "file",
    allow_missing: Callable[[str], bool] | Iterable[str] = (),
) -> tuple[list[str], dict[str, np.ndarray]]:
    """Parse the selected columns of a CSV with a header row into float arrays.

    A UTF-8 byte-order mark at the start of the file (Excel's "CSV UTF-8") is skipped.

    Args:
        path: the CSV file (must exist).
        select: called with the stripped header; returns the columns to parse (and raises a
            ``ValueError`` naming ``path`` when the header is wrong).
        what: how to call the file in messages ("wind file", "flight-data CSV").
        allow_missing: columns (or a predicate on the column name) where an empty cell is
            allowed and reads as NaN ("not sampled at this time"); elsewhere an empty cell
            is an error. The text ``nan``/``inf`` is an error in every column.

    Returns:
        ``(header, {column: values})``.

    Raises:
        ValueError: empty file, a column named twice, an empty or ragged row, a value that is
            not a number or is NaN/inf; the message names the file, the column and the row
            (row 1 = first data row = line 2).
    """
    missing_ok = allow_missing if callable(allow_missing) else frozenset(allow_missing).__contains__
    text = read_text(path, what)
    try:
        return _parse_numeric_csv(path, text, select, what, missing_ok)
    except csv.Error as e:  # e.g. a field over csv.field_size_limit() or a stray quote
        raise ValueError(f"{path}: the {what} is not a readable CSV ({e})") from None


def _parse_numeric_csv(path, text, select, what, missing_ok):
    import io

    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader)
    except StopIteration:
        raise ValueError(f"{path}: the {what} is empty (no header row)") from None
    header = [h.strip() for h in header]
    cols = list(select(header))
    dupes = sorted({h for h in header if header.count(h) > 1 and h in cols})
    if dupes:
        raise ValueError(f"{path}: column(s) {dupes} appear more than once in the header (line 1)")
    idx = {c: header.index(c) for c in cols}
    may_miss = {c: bool(missing_ok(c)) for c in cols}
    values: dict[str, list[float]] = {c: [] for c in cols}
    for row, fields in enumerate(reader, start=1):
        if not fields or all(not x.strip() for x in fields):
            raise ValueError(f"{path}: {_where(row)} is empty")
        if len(fields) != len(header):
            raise ValueError(
                f"{path}: {_where(row)} has {len(fields)} fields, the header has {len(header)} "
                f"({', '.join(header)}) -- a ragged row"
            )
        for c in cols:
            text = fields[idx[c]].strip()
            if not text and may_miss[c]:
                values[c].append(math.nan)  # not sampled at this time
                continue
            try:
                v = float(text)
            except ValueError:
                hint = (" (an empty cell means a missing sample, which only a channel column may have)"
                        if not text else "")
                raise ValueError(f"{path}: column {c!r}, {_where(row)}: {text!r} is not a number{hint}") from None
            if not math.isfinite(v):
                raise ValueError(
                    f"{path}: column {c!r}, {_where(row)} is {text!r} (NaN/inf not allowed"
                    + ("; leave the cell empty for a missing sample)" if may_miss[c] else ")")
                )
            values[c].append(v)
    return header, {c: np.asarray(v, dtype=float) for c, v in values.items()}


def read_json_text(path, what: str = "JSON file") -> str:
    """:func:`read_text` of a JSON file, refused above :data:`MAX_JSON_BYTES`."""
    return read_text(path, what, max_bytes=MAX_JSON_BYTES)
