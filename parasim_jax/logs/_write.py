"""Writing an ingest's run folder: numbers first, each file atomically, the figure last."""

from __future__ import annotations

from pathlib import Path

from ..data._flightdata import write_flight_data
from .._io import atomic_write_json, clear_run_folder, run_header, save_figures

#: Every file :func:`write_ingest` writes (removed first when a folder is reused), with the
#: temporary names of the dataset's two files.
RUN_FILES = ("flight.csv", "flight.json", "ingest.json", "summary.json", "figures/ingest.png",
             ".flight.tmp.csv", ".flight.tmp.json")


def write_ingest(ing, out_dir, *, signals=None, tool: str = "parasim_jax.logs.write_ingest") -> dict:
    """Write ``flight.csv`` + ``flight.json`` (the FlightData), ``ingest.json`` (the report,
    with ``status``; also as ``summary.json``, the run-folder contract's name) and
    ``figures/ingest.png``; returns the ``ingest.json`` contents. ``ingest.json`` starts with
    the run folders' header (:func:`parasim_jax._io.run_header`, ``tool``: the command that
    wrote it), then its own ``format`` and ``version``.

    The folder's previous run files are removed first (a folder never mixes two runs); the
    JSON and CSV files are written to temporary names and renamed; a figure that fails to
    draw is recorded in ``ingest.json`` (``figures_failed``, and ``figure_error``) and never
    loses the numbers. ``signals`` (a :class:`~parasim_jax._interrupt.StopSignals`) are held
    while the numbers are written; one that comes while the figure is drawn skips it and
    sets ``status`` to ``"interrupted"``.
    """
    from .._interrupt import NoSignals

    out = Path(out_dir)
    guard = NoSignals() if signals is None else signals
    with guard.hold():
        out.mkdir(parents=True, exist_ok=True)
        clear_run_folder(out, RUN_FILES)
        tmp = out / ".flight.tmp.csv"
        write_flight_data(ing.flight, tmp)
        tmp.replace(out / "flight.csv")
        tmp.with_suffix(".json").replace(out / "flight.json")
        report = {**run_header(tool), "format": "parasim_jax.ingest", "version": 1, "status": "complete", **ing.report,
                  "flight": {"csv": "flight.csv", "json": "flight.json", "samples": len(ing.flight),
                             "t0": float(ing.flight.t[0]), "t1": float(ing.flight.t[-1])},
                  "figures": [], "figures_failed": {}}

        def write_json():
            for name in ("ingest.json", "summary.json"):
                atomic_write_json(out / name, report)

        write_json()
    written, failed = save_figures(out / "figures", {"ingest": ing.figure}, signals=guard, dpi=110)
    with guard.hold():
        report["figures"] = list(written.values())
        if failed:
            report["figures_failed"] = failed
            report["figure_error"] = failed["ingest"]
            if any(v == "skipped: interrupted" for v in failed.values()):
                report["status"] = "interrupted"
        write_json()
    return report
