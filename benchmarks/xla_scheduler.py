"""XLA:CPU's kernel scheduler: XLA's default (concurrency-optimised) order, which parasim_jax
keeps, against the memory-optimised order, on the same work.

XLA:CPU runs the kernels of a compiled program as a dataflow graph over its thread pool once
any buffer of the program exceeds 512 bytes; a solver step is a few hundred kernels of about
a microsecond each, and the default order keeps many of them ready at once, so they are
handed back and forth between the pool's threads (a profile of the study's points on one
device: about 40 % of the CPU time in XLA's thread pool and executor, the pool's two threads
both busy). The memory-optimised order reuses buffers, which chains the kernels. Measured
here (2026-12-25, three rounds): the study's points 1.08x faster on one device and 1.01-1.03x
on two, but the paper's study and the wind_shear diagnosis no faster (the diagnosis about 5 %
slower warm, in every round), so parasim_jax does not set it; this benchmark is the record.
Each study and diagnosis case runs in a fresh Python process with an empty compilation cache
(``PARASIM_JAX_CACHE``), the two schedulers alternated round by round (the machine is shared,
its speed drifts):

* ``points``: the study's 80 perturbed points of its first SPSA iteration (the batch
  ``benchmarks/numba_reference.py`` times), evaluated as the study does (the work pool), on
  one XLA device and over two (``batch_shard``), both schedulers in one process: the same
  lowered program compiled with each (XLA ``compiler_options``), 30 calls of each
  alternated; median time per simulation, the median ratio of the alternated pairs, and the
  process CPU time over the wall time of those calls (the cores kept busy). Its costs'
  checksum shows whether the results are the same bit for bit.
* ``study``: the paper's 40 x 100 SPSA study (``StudyConfig()``, paper gains), cold (first
  study of the process, compiles counted) then warm (a second study in the same process).
* ``diagnosis``: ``ps.diagnose`` of ``data/hidden_effects/wind_shear.csv`` (the default
  diagnosis), cold then warm, with its XLA compile seconds.

Usage: ``python benchmarks/xla_scheduler.py [--rounds 2] [--cases points study diagnosis]``
-> ``results/xla_scheduler.{json,md}``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

ROOT = Path(__file__).resolve().parents[1]
SCHEDULERS = {
    "default": "--xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_DEFAULT",
    "memory_optimised": "--xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED",
}
CASES = ("points", "study", "diagnosis")


def _compile_seconds():
    """A counter of XLA backend-compile seconds (jax.monitoring), read as ``box[0]``."""
    import jax

    box = [0.0]

    def on(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            box[0] += duration

    jax.monitoring.register_event_duration_secs_listener(on)
    return box


def child_points() -> dict:
    """Both schedulers in this one process: the same lowered program compiled twice (XLA's
    ``compiler_options`` per compilation), the calls alternated, so the machine's drift hits
    both alike."""
    import equinox as eqx
    import jax
    import numpy as np

    import numba_reference as nr  # the study's first-iteration points (no numba needed for them)
    from parasim_jax._parallel import batch_shard
    from parasim_jax.estimate._spsa import _evaluate

    _, _, _, cost, points = nr.study_points()
    obj = cost.normalised
    n = points.shape[0] * points.shape[1]
    out = {}
    for label, fn in (("1_device", lambda p: _evaluate(obj, p)),
                      ("2_devices", lambda p: batch_shard(lambda q: _evaluate(obj, q))(p))):
        lowered = eqx.filter_jit(fn).lower(points)
        compiled, res = {}, {}
        for s, flag in SCHEDULERS.items():
            t0 = time.perf_counter()
            compiled[s] = lowered.compile({"xla_cpu_scheduler_type": flag.split("=")[1]})
            res[s] = {"compile_s": time.perf_counter() - t0, "walls": [], "cpus": []}
            res[s]["cost_md5"] = hashlib.md5(np.asarray(compiled[s](points)).tobytes()).hexdigest()
        for _ in range(30):
            for s, f in compiled.items():
                w0, c0 = time.perf_counter(), time.process_time()
                jax.block_until_ready(f(points))
                res[s]["walls"].append(time.perf_counter() - w0)
                res[s]["cpus"].append(time.process_time() - c0)
        ratio = np.median(np.asarray(res["default"]["walls"]) / np.asarray(res["memory_optimised"]["walls"]))
        out[label] = {s: {"per_simulation_ms": 1e3 * statistics.median(r["walls"]) / n,
                          "cores_busy": sum(r["cpus"]) / sum(r["walls"]), "compile_s": r["compile_s"],
                          "cost_md5": r["cost_md5"]} for s, r in res.items()}
        out[label]["default_over_memory_optimised_median_of_pairs"] = float(ratio)
    return out


def child_study() -> dict:
    import numpy as np

    import parasim_jax as ps

    data = ps.read_flight_data(ROOT / "data" / "synthetic_g12.csv")
    cfg = ps.StudyConfig()
    out = {}
    for label in ("cold", "warm"):
        t0 = time.perf_counter()
        r = ps.run_study(data, cfg, progress=False)
        out[label] = {"wall_s": time.perf_counter() - t0, "compile_s": r.compile_s, "run_s": r.run_s,
                      "estimates_md5": hashlib.md5(np.asarray(r.theta).tobytes()).hexdigest()}
    return out


def child_diagnosis() -> dict:
    import parasim_jax as ps

    box = _compile_seconds()
    data = ps.read_flight_data(ROOT / "data" / "hidden_effects" / "wind_shear.csv")
    out = {}
    for label in ("cold", "warm"):
        c0 = box[0]
        t0 = time.perf_counter()
        d = ps.diagnose(data, progress=False)
        out[label] = {"wall_s": time.perf_counter() - t0, "xla_compile_s": box[0] - c0, "found": [str(f) for f in d.found],
                      "nominal_chi2": float(d.nominal.chi2), "verdict_md5": hashlib.md5(d.verdict.encode()).hexdigest()}
    return out


def run_child(case: str, scheduler: str) -> dict:
    return run_fresh(__file__, case, {"XLA_FLAGS": SCHEDULERS[scheduler]}, f"the {scheduler} scheduler")


def run_fresh(script: str, case: str, settings: dict, what: str) -> dict:
    """``python script --child case`` in a fresh process with ``settings`` in its environment
    and an empty compilation cache; its JSON (last line of stdout) plus the process's wall time
    and the load average after it."""
    env = {k: v for k, v in os.environ.items() if k not in settings}
    env.update(settings)
    with tempfile.TemporaryDirectory(prefix="bench_fresh_cache_") as cache:
        env["PARASIM_JAX_CACHE"] = cache
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, script, "--child", case], capture_output=True, text=True, env=env,
                              cwd=ROOT)
    if proc.returncode != 0:
        raise RuntimeError(f"{case} with {what} failed:\n{proc.stderr[-3000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["process_wall_s"] = time.perf_counter() - t0
    out["load_1min_after"] = os.getloadavg()[0]
    return out


def _med(rows, *path):
    vals = []
    for r in rows:
        v = r
        for p in path:
            v = v[p]
        vals.append(v)
    return statistics.median(vals), vals


def to_markdown(res: dict) -> str:
    m = res["machine"]
    lines = ["# XLA:CPU's kernel scheduler: XLA's default (parasim_jax's setting) against the memory-optimised order",
             "",
             f"`python benchmarks/xla_scheduler.py --rounds {res['rounds']}`: each case in a fresh process with an "
             "empty compilation cache, the two schedulers alternated round by round "
             f"(`{SCHEDULERS['default']}` / `{SCHEDULERS['memory_optimised']}`).", "",
             f"Machine: {m['platform']}, {m['cpu_count']} CPUs; jax {m['jax']}, jaxlib {m['jaxlib']}; commit "
             f"{m['git_commit'][:10]} (dirty: {m['git_dirty']}); {m['date']}. The machine is shared: the 1-minute "
             "load average after each process is in the JSON.", "",
             "| case | measure | default | memory-optimised | default / memory-optimised | same results |",
             "|---|---|---|---|---|---|"]
    runs = res["runs"]

    def row(case, label, path, unit, fmt="{:.3g}", same=None):
        d, dv = _med(runs[case]["default"], *path)
        o, ov = _med(runs[case]["memory_optimised"], *path)
        each = lambda vs: ", ".join(fmt.format(v) for v in vs)  # noqa: E731
        lines.append(f"| {case} | {label} [{unit}] | {fmt.format(d)} ({each(dv)}) | {fmt.format(o)} ({each(ov)}) | "
                     f"{d / o:.2f} | {same if same is not None else ''} |")

    if "points" in runs:
        pts = runs["points"]
        runs_by = {s: [{dev: r[dev][s] for dev in ("1_device", "2_devices")} for r in pts] for s in SCHEDULERS}
        runs = dict(runs, points=runs_by)
        for dev in ("1_device", "2_devices"):
            hashes = {r[dev]["cost_md5"] for s in SCHEDULERS for r in runs_by[s]}
            same = "yes (costs bit for bit)" if len(hashes) == 1 else f"NO ({len(hashes)} checksums)"
            pairs = ", ".join(f"{r[dev]['default_over_memory_optimised_median_of_pairs']:.3f}" for r in pts)
            row("points", f"per simulation, {dev.replace('_', ' ')}", (dev, "per_simulation_ms"), "ms",
                same=f"{same}; in-process ratio of alternated calls: {pairs}")
            row("points", f"cores busy, {dev.replace('_', ' ')}", (dev, "cores_busy"), "cores", "{:.2f}")
            row("points", f"compile, {dev.replace('_', ' ')}", (dev, "compile_s"), "s", "{:.2f}")
    if "study" in runs:
        hashes = {r[k]["estimates_md5"] for s in SCHEDULERS for r in runs["study"][s] for k in ("cold", "warm")}
        same = "yes (estimates bit for bit)" if len(hashes) == 1 else f"NO ({len(hashes)} checksums)"
        row("study", "paper's study, cold", ("cold", "wall_s"), "s", "{:.1f}", same=same)
        row("study", "its compile (study's estimate)", ("cold", "compile_s"), "s", "{:.1f}")
        row("study", "paper's study, warm", ("warm", "wall_s"), "s", "{:.1f}")
    if "diagnosis" in runs:
        hashes = {r[k]["verdict_md5"] for s in SCHEDULERS for r in runs["diagnosis"][s] for k in ("cold", "warm")}
        found = {tuple(r[k]["found"]) for s in SCHEDULERS for r in runs["diagnosis"][s] for k in ("cold", "warm")}
        same = (f"yes (verdicts bit for bit; found {', '.join(next(iter(found))) or 'nothing'})" if len(hashes) == 1
                else f"NO ({len(hashes)} verdicts; found {sorted(found)})")
        row("diagnosis", "wind_shear, cold", ("cold", "wall_s"), "s", "{:.1f}", same=same)
        row("diagnosis", "its XLA compiles", ("cold", "xla_compile_s"), "s", "{:.1f}")
        row("diagnosis", "wind_shear, warm", ("warm", "wall_s"), "s", "{:.1f}")
    lines += ["", "Each cell: the median over the rounds, then every round's value. Points: both schedulers in one "
              "process, the same lowered program compiled once with each (`compiler_options`), 30 calls of each "
              "alternated; per simulation the median call over the 80 points (1 device: the work pool on one XLA "
              "device; 2 devices: `batch_shard` over two, as the study runs), and the median over the 30 pairs of "
              "the ratio default / memory-optimised, which the machine's drift affects least. Cores busy: process "
              "CPU time over wall time during those calls. Study and diagnosis: each scheduler in its own fresh "
              "process (XLA_FLAGS), alternated; between processes this machine's speed drifts by 10-30 %, so only "
              "differences larger than that, or repeated across rounds, mean anything.", "", verdict(res)]
    return "\n".join(lines) + "\n"


def verdict(res: dict) -> str:
    """The conclusion drawn from the numbers (the whole workloads decide, not the points alone)."""
    runs = res["runs"]
    parts = []
    for case, path, label in (("study", ("warm", "wall_s"), "the paper's study warm"),
                              ("diagnosis", ("warm", "wall_s"), "the diagnosis warm"),
                              ("study", ("cold", "wall_s"), "the paper's study cold"),
                              ("diagnosis", ("cold", "wall_s"), "the diagnosis cold")):
        if case in runs:
            d, _ = _med(runs[case]["default"], *path)
            o, _ = _med(runs[case]["memory_optimised"], *path)
            parts.append(f"{label} {d:.1f} s with the default against {o:.1f} s memory-optimised")
    return ("Conclusion: " + "; ".join(parts) + ". parasim_jax keeps XLA's default scheduler unless the "
            "memory-optimised one is faster on the whole workloads, not only on the points.") if parts else ""


def ab_arguments(doc: str, cases: tuple, argv=None) -> argparse.Namespace:
    """The command line of an alternated A/B benchmark: ``--rounds``, ``--cases``, ``--out``
    and the hidden ``--child CASE`` its fresh processes run."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--cases", nargs="+", choices=cases, default=list(cases))
    ap.add_argument("--child", choices=cases, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=None, help="results folder (default benchmarks/results)")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = ab_arguments(__doc__, CASES, argv)
    if args.child:
        print(json.dumps({"points": child_points, "study": child_study, "diagnosis": child_diagnosis}[args.child]()))
        return 0
    from _common import RESULTS_DIR, machine_info, write_results

    runs = {c: ([] if c == "points" else {s: [] for s in SCHEDULERS}) for c in args.cases}
    for r in range(args.rounds):
        for case in args.cases:
            if case == "points":  # both schedulers inside one process (compile options per program)
                print(f"round {r + 1}: points, both schedulers in one process", flush=True)
                runs[case].append(run_child(case, "default"))
                continue
            order = list(SCHEDULERS) if r % 2 == 0 else list(SCHEDULERS)[::-1]
            for s in order:
                print(f"round {r + 1}: {case}, {s} scheduler", flush=True)
                runs[case][s].append(run_child(case, s))
    res = {"machine": machine_info(), "rounds": args.rounds, "schedulers": SCHEDULERS, "runs": runs}
    write_results(args.out or RESULTS_DIR, "xla_scheduler", res, to_markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
