"""The persistent compilation cache on the paper's study: ``python -m parasim_jax.run`` with an
empty cache, again with the cache it filled, and with the cache switched off.

Each run is a fresh Python process that runs ``parasim_jax.run.main`` (what
``python -m parasim_jax.run`` runs) with ``--starts N --iterations M --quiet --output <tmp>``,
under a small wrapper that counts JAX's compile events (``jax.monitoring``): the XLA compile
time (``/jax/core/compile/backend_compile_duration``, which on a cache hit is the time to
load the program), the tracing and lowering time, the cache hits and misses, and the programs
JAX refused to write because they hold host callbacks. The study's own ``summary.json`` gives
``compile_s`` (its estimate: first chunk minus the steady chunks, so tracing included) and
``wall_s``. The three runs' ``starts.csv`` and ``table1.csv`` are compared byte for byte.

Order: (a) cold, a new empty cache folder; (b) warm, the same folder; (c) off,
``PARASIM_JAX_CACHE=0``; with ``--repeat 2`` (b) and (c) run twice (the machine is shared,
timings are noisy).

Usage: ``python benchmarks/compile_cache.py [--starts 40 --iterations 100] [--quick]``
-> ``results/compile_cache.{json,md}`` (``--quick``: 4 x 10, ``compile_cache_quick.*``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, machine_info, write_results  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TARGET_WARM_COMPILE_S = 2.0  # issue 20: the second `python -m parasim_jax.run` compiles in <= 2 s

# Runs in the child: counts compile events, then runs the CLI's main().
_WRAPPER = r"""
import collections, json, logging, sys, time
t_start = time.perf_counter()
import jax
durations, counts = collections.defaultdict(float), collections.Counter()
jax.monitoring.register_event_duration_secs_listener(lambda e, d, **kw: (durations.__setitem__(e, durations[e] + d), counts.update([e])))
jax.monitoring.register_event_listener(lambda e, **kw: counts.update([e]))
refused = []
class _Log(logging.Handler):
    def emit(self, record):
        if "because it uses host callbacks" in record.getMessage():
            refused.append(record.getMessage().split("'")[1])
log = logging.getLogger("jax._src.compiler")
log.addHandler(_Log(logging.DEBUG))
log.setLevel(logging.DEBUG)
from parasim_jax import _cache
from parasim_jax.run import main
rc = main(sys.argv[2:])
E = "/jax/core/compile/"
C = "/jax/compilation_cache/"
out = {
    "rc": rc, "process_s": time.perf_counter() - t_start, "cache": _cache.cache_status(),
    "programs": counts[E + "backend_compile_duration"],
    "xla_compile_s": durations[E + "backend_compile_duration"],
    "trace_s": durations[E + "jaxpr_trace_duration"],
    "lower_s": durations[E + "jaxpr_to_mlir_module_duration"],
    "cache_hits": counts[C + "cache_hits"], "cache_misses": counts[C + "cache_misses"],
    "cache_retrieval_s": durations[C + "cache_retrieval_time_sec"],
    "compile_time_saved_s": durations[C + "compile_time_saved_sec"],
    "refused_for_host_callbacks": sorted(set(refused)),
}
with open(sys.argv[1], "w") as f:
    json.dump(out, f)
"""


def run_once(label: str, cache: str, args, work: Path) -> dict:
    out_dir = work / f"run-{label}"
    events = work / f"events-{label}.json"
    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env["PARASIM_JAX_CACHE"] = cache
    cmd = [sys.executable, "-c", _WRAPPER, str(events), "--starts", str(args.starts), "--iterations",
           str(args.iterations), "--quiet", "--output", str(out_dir)]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{label}: exit {p.returncode}\n{p.stderr[-4000:]}")
    ev = json.loads(events.read_text())
    s = json.loads((out_dir / "summary.json").read_text())
    row = dict(label=label, cache_setting=cache, process_wall_s=wall, study_wall_s=s["wall_s"],
               study_compile_s=s["compile_s"], study_run_s=s["run_s"], **ev,
               load_average_1=os.getloadavg()[0])
    row["files"] = {name: (out_dir / name).read_bytes() for name in ("starts.csv", "table1.csv")}
    keep = {k: v for k, v in s.items() if k not in ("created_utc", "wall_s", "compile_s", "run_s", "extra")}
    row["summary_numbers"] = json.dumps(keep, sort_keys=True)
    print(f"{label}: study {s['wall_s']:.1f} s (compile about {s['compile_s']:.1f} s), XLA compile "
          f"{ev['xla_compile_s']:.2f} s over {ev['programs']} programs, {ev['cache_hits']} cache hits, "
          f"process {wall:.1f} s", flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--starts", type=int, default=40)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=1, help="runs of the warm and the off case each")
    ap.add_argument("--quick", action="store_true", help="4 starts x 10 iterations (results *_quick.*)")
    args = ap.parse_args()
    if args.quick:
        args.starts, args.iterations = 4, 10
    with tempfile.TemporaryDirectory(prefix="parasim-cc-") as tmp:
        work = Path(tmp)
        cache = work / "cache"
        rows = [run_once("cold", str(cache), args, work)]
        n_files = sum(1 for p in cache.rglob("*") if p.is_file())
        n_bytes = sum(p.stat().st_size for p in cache.rglob("*") if p.is_file())
        for i in range(args.repeat):
            rows.append(run_once(f"warm{i + 1 if args.repeat > 1 else ''}", str(cache), args, work))
        for i in range(args.repeat):
            rows.append(run_once(f"off{i + 1 if args.repeat > 1 else ''}", "0", args, work))
    ref = rows[0]
    identical = all(r["files"] == ref["files"] and r["summary_numbers"] == ref["summary_numbers"] for r in rows)
    for r in rows:
        del r["files"], r["summary_numbers"]
    warm = [r for r in rows if r["label"].startswith("warm")]
    res = {
        "command": f"python -m parasim_jax.run --starts {args.starts} --iterations {args.iterations} --quiet "
                   f"--output <tmp> (its main() in a fresh process, under a compile-event wrapper)",
        "machine": machine_info(),
        "runs": rows,
        "cache_after_cold": {"files": n_files, "bytes": n_bytes},
        "results_bit_identical": identical,
        "target_warm_xla_compile_s": TARGET_WARM_COMPILE_S,
        "target_met": all(r["xla_compile_s"] <= TARGET_WARM_COMPILE_S for r in warm),
    }
    m = res["machine"]
    lines = [
        "# Persistent compilation cache: the study cold, warm and without the cache",
        "",
        f"`{res['command']}`; each run a fresh process. Machine: {m['platform']}, {m['cpu_count']} CPUs, "
        f"jax {m['jax']}, commit `{m['git_commit'][:10]}`{' (parasim_jax dirty)' if m['git_dirty'] else ''}, "
        f"{m['date']}. The machine is shared: the 1-min load average at the end of each run is given.",
        "",
        "| run | XLA compile [s] | programs | cache hits | trace + lower [s] | study compile_s [s] | study wall_s [s] "
        "| process [s] | load |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['label']} | {r['xla_compile_s']:.2f} | {r['programs']} | {r['cache_hits']} | "
            f"{r['trace_s'] + r['lower_s']:.2f} | {r['study_compile_s']:.1f} | {r['study_wall_s']:.1f} | "
            f"{r['process_wall_s']:.1f} | {r['load_average_1']:.1f} |")
    refused = sorted({n for r in rows for n in r["refused_for_host_callbacks"]})
    lines += [
        "",
        "- XLA compile: the sum of JAX's `backend_compile_duration` events; on a cache hit it is the time to "
        "load the program. Trace + lower: JAX's tracing and lowering, which the cache does not save. "
        "`compile_s` is the study's own estimate in summary.json (first chunk minus the steady ones: "
        "tracing included).",
        f"- The cold run left {n_files} files, {n_bytes / 2**20:.1f} MiB, in the cache.",
        f"- Programs refused by the cache for holding host callbacks: {', '.join(refused) if refused else 'none'}.",
        f"- starts.csv, table1.csv and every number of summary.json except the times: "
        f"{'bit-identical in all runs' if identical else 'NOT identical across the runs'}.",
        f"- Target (issue 20): the second run compiles in <= {TARGET_WARM_COMPILE_S:.0f} s of XLA time: "
        f"{'met' if res['target_met'] else 'NOT met'} "
        f"({', '.join('%.2f s' % r['xla_compile_s'] for r in warm)}).",
        "",
        "Reproduce: `python benchmarks/compile_cache.py` (`--quick` for 4 x 10, `--repeat 2` for two warm and "
        "two off runs).",
    ]
    write_results(RESULTS_DIR, "compile_cache", res, "\n".join(lines) + "\n", quick=args.quick)


if __name__ == "__main__":
    main()
