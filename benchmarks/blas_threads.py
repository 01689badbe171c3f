"""The BLAS under JAX's CPU LAPACK kernels on one thread (what ``import parasim_jax`` sets,
``parasim_jax/_blas.py``) against OpenBLAS's default of one thread per core
(``PARASIM_JAX_BLAS_THREADS=0``), on the work whose fits call LAPACK: the default diagnosis of
``data/hidden_effects/wind_shear.csv`` (cold then warm in one process, optimistix's
Levenberg-Marquardt: a QR per step) and the default study of ``make run`` (SPSA, then the
Levenberg-Marquardt polish), each setting in its own fresh process with an empty compilation
cache, the settings alternated round by round. The answers are compared by checksum.

Usage: ``python benchmarks/blas_threads.py [--rounds 2] [--cases diagnosis study]``
-> ``results/blas_threads.{json,md}``.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from xla_scheduler import ROOT, _med, ab_arguments, child_diagnosis, run_fresh  # noqa: E402

SETTINGS = {"one_thread": {"PARASIM_JAX_BLAS_THREADS": "1"}, "openblas_default": {"PARASIM_JAX_BLAS_THREADS": "0"}}
CASES = ("diagnosis", "study")


def child_study() -> dict:
    import numpy as np

    import parasim_jax as ps

    data = ps.read_flight_data(ROOT / "data" / "synthetic_g12.csv")
    t0 = time.perf_counter()
    r = ps.run_study(data, ps.StudyConfig.recommended(), progress=False)
    return {"cold": {"wall_s": time.perf_counter() - t0, "compile_s": r.compile_s,
                     "estimates_md5": hashlib.md5(np.asarray(r.theta).tobytes()).hexdigest()}}


def to_markdown(res: dict) -> str:
    m, runs = res["machine"], res["runs"]
    lines = ["# The BLAS under JAX's CPU LAPACK kernels: one thread (parasim_jax's setting) against OpenBLAS's default",
             "", f"`python benchmarks/blas_threads.py --rounds {res['rounds']}`: each case in a fresh process with an "
             "empty compilation cache, `PARASIM_JAX_BLAS_THREADS=1` (one thread) and `=0` (OpenBLAS's default, one "
             "per core) alternated round by round.", "",
             f"Machine: {m['platform']}, {m['cpu_count']} CPUs; jax {m['jax']}; commit {m['git_commit'][:10]} "
             f"(dirty: {m['git_dirty']}); {m['date']}.", "",
             "| case | measure | one thread | OpenBLAS default | default / one thread | same answers |",
             "|---|---|---|---|---|---|"]

    def row(case, label, path, same=""):
        a, av = _med(runs[case]["one_thread"], *path)
        b, bv = _med(runs[case]["openblas_default"], *path)
        each = lambda vs: ", ".join(f"{v:.1f}" for v in vs)  # noqa: E731
        lines.append(f"| {case} | {label} [s] | {a:.1f} ({each(av)}) | {b:.1f} ({each(bv)}) | {b / a:.2f} | {same} |")

    if "diagnosis" in runs:
        hashes = {r[k]["verdict_md5"] for s in SETTINGS for r in runs["diagnosis"][s] for k in ("cold", "warm")}
        same = "yes (verdicts bit for bit)" if len(hashes) == 1 else f"NO ({len(hashes)} verdicts)"
        row("diagnosis", "wind_shear, cold", ("cold", "wall_s"), same)
        row("diagnosis", "wind_shear, warm", ("warm", "wall_s"))
    if "study" in runs:
        hashes = {r["cold"]["estimates_md5"] for s in SETTINGS for r in runs["study"][s]}
        same = "yes (estimates bit for bit)" if len(hashes) == 1 else f"NO ({len(hashes)} checksums)"
        row("study", "`make run`'s study (SPSA + LM polish), cold", ("cold", "wall_s"), same)
    lines += ["", "Each cell: the median over the rounds, then every round's value."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = ab_arguments(__doc__, CASES, argv)
    if args.child:
        print(json.dumps({"diagnosis": child_diagnosis, "study": child_study}[args.child]()))
        return 0
    from _common import RESULTS_DIR, machine_info, write_results

    runs = {c: {s: [] for s in SETTINGS} for c in args.cases}
    for r in range(args.rounds):
        for case in args.cases:
            for s in (list(SETTINGS) if r % 2 == 0 else list(SETTINGS)[::-1]):
                print(f"round {r + 1}: {case}, {s}", flush=True)
                runs[case][s].append(run_fresh(__file__, case, SETTINGS[s], s))
    res = {"machine": machine_info(), "rounds": args.rounds, "settings": SETTINGS, "runs": runs}
    write_results(args.out or RESULTS_DIR, "blas_threads", res, to_markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
