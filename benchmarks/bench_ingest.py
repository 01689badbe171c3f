"""Scale of real logs: ingest time and memory for a 100 Hz, 3-minute log and a 1e6-row log.

Targets (issue "Real flight logs"): a 100 Hz log of 3 minutes ingested in <= 2 s and <= 300 MB;
nothing allocates n x n; 1e6 rows work. The baseline measured in the same run is NumPy's C
parser reading the same columns of the same file (``np.loadtxt``: the floor of any CSV ingest),
so the ratio says what the ingest adds to reading the file. Memory is tracemalloc's peak of
the ingest call (NumPy's buffers included), after the imports.

The logs are synthetic AltOS exports of a known flight (``tests/_synthetic_log.py``), written
at 100 Hz with the logger's double writes and the GPS repeated between 1 Hz fixes.

Usage: ``python benchmarks/bench_ingest.py [--quick]`` (quick: the 3-minute log only).
"""

from __future__ import annotations

import argparse
import io
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _common import RESULTS_DIR, machine_info, write_results  # noqa: E402

import parasim_jax as ps  # noqa: E402
from tests import _synthetic_log as syn  # noqa: E402


def measure(path: Path, repeats: int = 3) -> dict:
    text = path.read_text()
    n_rows = text.count("\n") - 1
    base = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.loadtxt(io.StringIO(text), delimiter=",", skiprows=1, usecols=(4, 5, 8, 9, 13, 14, 15, 16, 20, 21, 22),
                   comments=None)
        base.append(time.perf_counter() - t0)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ing = ps.ingest_log(path)
        times.append(time.perf_counter() - t0)
    tracemalloc.start()
    ps.ingest_log(path)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {"rows": n_rows, "file_mb": path.stat().st_size / 1e6, "ingest_s": min(times), "loadtxt_s": min(base),
            "ratio_to_loadtxt": min(times) / min(base), "peak_mb": peak / 1e6,
            "flight_samples": len(ing.flight), "window": [ing.report["window"]["t0"], ing.report["window"]["t1"]]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    res = {"machine": machine_info(), "cases": {}}
    with tempfile.TemporaryDirectory() as d:
        cases = {"100 Hz, 3 minutes": dict(rate_hz=100.0, t_end=180.0)}
        if not args.quick:
            cases["1e6 rows (100 Hz, 10,000 s)"] = dict(rate_hz=100.0, t_end=10_000.0)
        for name, kw in cases.items():
            path = Path(d) / "log.csv"
            syn.write_log(path, **kw)
            res["cases"][name] = measure(path, repeats=1 if kw["t_end"] > 1000 else 3)
            print(name, res["cases"][name], flush=True)
    rows = ["| log | rows | file | ingest | np.loadtxt (baseline) | ratio | peak memory |", "|---|---|---|---|---|---|---|"]
    for name, c in res["cases"].items():
        rows.append(f"| {name} | {c['rows']:,} | {c['file_mb']:.1f} MB | {c['ingest_s']:.2f} s | {c['loadtxt_s']:.2f} s | "
                    f"{c['ratio_to_loadtxt']:.2f} | {c['peak_mb']:.0f} MB |")
    m = res["machine"]
    md = "\n".join([
        "# Ingest of real-log-sized files (`benchmarks/bench_ingest.py`)", "",
        f"Machine: {m['platform']}, {m['cpu_count']} cores, load {m['load_average_1_5_15']}; commit {m['git_commit'][:10]}"
        f"{' (dirty)' if m['git_dirty'] else ''}.", "",
        "Target: a 100 Hz, 3-minute log in <= 2 s and <= 300 MB; 1e6 rows work.", "", *rows, "",
        "The baseline is NumPy's C parser reading the same columns; the ingest adds the quirk handling, the spike rule, "
        "the temperature fit, events, geodesy and the window.", ""])
    write_results(RESULTS_DIR, "ingest", res, md, quick=args.quick)


if __name__ == "__main__":
    main()
