"""Safe file writing for run folders: atomic replacement and no mixing of two runs.

Every run-folder writer of the package (study, compare, diagnose, descent, ingest, simulate)
uses these helpers, so that the same rules hold everywhere:

* the numbers first (JSON, CSV), then the figures, then the report;
* each file written under a temporary name beside it (``.<name>.tmp``) and renamed over it,
  so a reader or a crash (even SIGKILL) never leaves a half-written file under the real name;
* a figure that fails is listed (``figures_failed``), never losing the numbers;
* the files an earlier run of the same writer left in a reused folder removed first.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterable, Mapping

#: The run states every ``summary.json`` carries under ``status``.
STATUSES = ("complete", "interrupted", "failed")


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp")


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; when the block ends without an error, the
    temporary file is flushed to disk and renamed over ``path``; on an error (or an
    interrupt) it is removed and ``path`` is left as it was."""
    path = Path(path)
    tmp = _tmp_name(path)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path`` and rename it over ``path``: a
    reader (or a crash) never sees a half-written file."""
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="") as f:
        f.write(text)


def atomic_write_json(path: Path, obj) -> None:
    """``obj`` as indented strict JSON (NaN/inf written as null, :func:`clean_json`), written
    by :func:`atomic_write_text`."""
    atomic_write_text(path, json.dumps(clean_json(obj), indent=2, allow_nan=False) + "\n")


def clean_json(x):
    """Recursively replace NaN/inf floats by None (strict JSON) and NumPy scalars and arrays
    by Python values, so a summary with a non-finite number can still be written."""
    import math

    import numpy as np

    if isinstance(x, dict):
        return {k: clean_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean_json(v) for v in x]
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return clean_json(x.tolist())
    return x


def check_output_dir(path: Path) -> Path:
    """Check that ``path`` can be a run folder before any long work: it is a folder or can be
    created, and it is writable. Returns the path; raises ``ValueError`` with plain words."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{path} exists and is not a folder")
    parent = path
    while not parent.exists():
        if parent.is_symlink():
            raise ValueError(f"{path}: {parent} is a broken link, so the folder cannot be created")
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{path}: {parent} is a file, so the folder cannot be created")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{path}: {parent} is not writable")
    import tempfile

    try:  # what access() cannot see: a read-only file system, /proc, ACLs
        fd, probe = tempfile.mkstemp(prefix=".parasim-write-check-", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ValueError(f"{path}: {parent} is not writable ({e.strerror or e})") from None
    return path


def clear_run_folder(path: Path, names: Iterable[str]) -> None:
    """Remove the files a run writes (``names``, relative to ``path``) left by an earlier run,
    and their temporary names (left by a run that was killed while writing)."""
    for n in names:
        p = Path(path) / n
        for q in (p, _tmp_name(p)):
            if q.is_file() or q.is_symlink():
                q.unlink()


def save_figures(fig_dir, makers: Mapping[str, Callable], *, signals=None, dpi: int = 110,
                 ext: str = "png") -> tuple[dict, dict]:
    """Draw and save each figure of ``makers`` (``{stem: () -> Figure}``) as
    ``fig_dir/<stem>.<ext>``, each under a temporary name renamed when complete.

    A figure that raises is recorded and the others are still drawn; an interrupt (Ctrl-C,
    or a later signal recorded by ``signals``, a :class:`~parasim_jax._interrupt.StopSignals`)
    skips the figures not yet drawn.

    Returns:
        ``(written, failed)``: ``{stem: "figures/<stem>.png"}`` (relative to the run folder)
        and ``{stem: "<ExceptionType>: message"}`` (or ``"skipped: interrupted"``).
    """
    fig_dir = Path(fig_dir)
    fig_dir.mkdir(parents=True, exist_ok=True)
    n0 = len(signals.received) if signals is not None else 0
    written, failed = {}, {}
    stop = False
    for stem, make in makers.items():
        if stop or (signals is not None and len(signals.received) > n0):
            failed[stem] = "skipped: interrupted"
            continue
        fig = None
        try:
            path = fig_dir / f"{stem}.{ext}"
            fig = make()
            with atomic_path(path) as tmp:
                fig.savefig(tmp, dpi=dpi, format=ext)
            written[stem] = f"{fig_dir.name}/{stem}.{ext}"
        except KeyboardInterrupt:
            failed[stem] = "skipped: interrupted"
            stop = True
        except Exception as e:  # noqa: BLE001 -- a figure never loses the numbers
            failed[stem] = f"{type(e).__name__}: {e}"
        finally:
            plt = sys.modules.get("matplotlib.pyplot")
            if fig is not None and plt is not None:
                plt.close(fig)
    return written, failed


def figures_failed_markdown(failed: Mapping[str, str]) -> str:
    """The report's section on the figures that failed ("" if none)."""
    if not failed:
        return ""
    return ("\n## Figures that failed\n\nThe numbers above are complete; these figures could not be drawn:\n\n"
            + "\n".join(f"- {k}: {v}" for k, v in failed.items()) + "\n")


def run_header(tool: str, schema_version: int = 1) -> dict:
    """The first keys of every run folder's ``summary.json``, in this order:
    ``schema_version``, ``tool`` (the command that wrote it), ``created_utc`` (ISO 8601,
    seconds) and ``parasim_jax_version``. The one place they are made: the summaries of the
    study, the simulation, the diagnosis (``diagnosis.json``), the ingest (``ingest.json``),
    the descent fit (``descent.json``) and a stopped run all start with it (the ingest's and
    the descent's keep their own ``format`` and ``version`` after it)."""
    from ._version import __version__

    return {"schema_version": int(schema_version), "tool": tool,
            "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "parasim_jax_version": __version__}


def write_stopped_run(out_dir, status: str, reason: str, *, tool: str, files: Iterable[str] = (),
                      extra: Mapping | None = None, summary_names: Iterable[str] = ("summary.json",)) -> dict:
    """A run folder for a run that ended before it had any result to write (interrupted
    before its first chunk finished, or failed): ``summary.json`` with ``status`` and
    ``reason`` only, after clearing ``files`` of an earlier run. Returns the dict."""
    if status not in STATUSES:
        raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    clear_run_folder(out, [*files, *summary_names])
    s = {**run_header(tool), "status": status, "reason": reason, "results": None,
         "extra": json.loads(json.dumps(dict(extra or {}), default=str))}
    for name in summary_names:
        atomic_write_json(out / name, s)
    return s
