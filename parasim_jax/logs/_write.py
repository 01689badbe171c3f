"""Writing an ingest's run folder: numbers first, each file atomically, the figure last."""

from __future__ import annotations

import json
from pathlib import Path

from ..data._flightdata import write_flight_data
from .._io import atomic_write_text, clear_run_folder


def write_ingest(ing, out_dir) -> dict:
    """Write ``flight.csv`` + ``flight.json`` (the FlightData), ``ingest.json`` (the report,
    with ``status``) and ``figures/ingest.png``; returns the ``ingest.json`` contents.

    The folder's previous run files are removed first (a folder never mixes two runs); the
    JSON and CSV files are written to temporary names and renamed; a figure that fails to
    draw is recorded in ``ingest.json`` (``figure_error``) and never loses the numbers.
    """
    out = Path(out_dir)
    clear_run_folder(out, ("flight.csv", "flight.json", "ingest.json", "figures/ingest.png"))
    (out / "figures").mkdir(parents=True, exist_ok=True)
    tmp = out / ".flight.tmp.csv"
    write_flight_data(ing.flight, tmp)
    tmp.replace(out / "flight.csv")
    tmp.with_suffix(".json").replace(out / "flight.json")
    report = {"format": "parasim_jax.ingest", "version": 1, "status": "complete", **ing.report,
              "flight": {"csv": "flight.csv", "json": "flight.json", "samples": len(ing.flight),
                         "t0": float(ing.flight.t[0]), "t1": float(ing.flight.t[-1])},
              "figures": ["figures/ingest.png"]}
    atomic_write_text(out / "ingest.json", json.dumps(report, indent=2, allow_nan=False) + "\n")
    try:
        fig = ing.figure()
        tmpfig = out / "figures" / ".ingest.tmp.png"
        fig.savefig(tmpfig, dpi=110)
        tmpfig.replace(out / "figures" / "ingest.png")
    except Exception as e:  # noqa: BLE001 - a figure must never lose the numbers
        report["figures"] = []
        report["figure_error"] = f"{type(e).__name__}: {e}"
        atomic_write_text(out / "ingest.json", json.dumps(report, indent=2, allow_nan=False) + "\n")
    return report
