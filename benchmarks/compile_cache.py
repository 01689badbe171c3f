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
timings are noisy). Then the same three for one test file (``--test-file``, default
``tests/test_study.py``; ``pytest -n 0``, the folder given through ``PARASIM_JAX_CACHE``, as
``tests/conftest.py`` does with ``.pytest_cache/jax``); ``--test-file ''`` skips it.

Both presets are run: the default (calibrated SPSA and the Levenberg-Marquardt polish) and
``--paper`` (``--presets`` picks).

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


def run_once(label: str, cache: str, args, work: Path, extra=()) -> dict:
    out_dir = work / f"run-{label.replace(' ', '-')}"
    events = work / f"events-{label.replace(' ', '-')}.json"
    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env["PARASIM_JAX_CACHE"] = cache
    cmd = [sys.executable, "-c", _WRAPPER, str(events), "--starts", str(args.starts), "--iterations",
           str(args.iterations), *extra, "--quiet", "--output", str(out_dir)]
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
    row["summary_numbers"] = json.dumps(_without_times(s), sort_keys=True)
    print(f"{label}: study {s['wall_s']:.1f} s (compile about {s['compile_s']:.1f} s), XLA compile "
          f"{ev['xla_compile_s']:.2f} s over {ev['programs']} programs, {ev['cache_hits']} cache hits, "
          f"process {wall:.1f} s", flush=True)
    return row


#: keys of summary.json that are times or the run's own details, at any depth (the polish
#: section has its own wall_s): everything else must be equal between runs
_NOT_RESULTS = ("created_utc", "wall_s", "compile_s", "run_s", "extra")


def _without_times(x):
    if isinstance(x, dict):
        return {k: _without_times(v) for k, v in x.items() if k not in _NOT_RESULTS}
    if isinstance(x, list):
        return [_without_times(v) for v in x]
    return x


def time_tests(test_file: str, work: Path) -> list[dict]:
    """``pytest -n 0 <test_file>`` with an empty cache, the filled one, and none."""
    rows = []
    cache = work / "test-cache"
    for label, setting in (("cold", str(cache)), ("warm", str(cache)), ("off", "0")):
        env = dict(os.environ, PARASIM_JAX_CACHE=setting)
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "pytest", "-n", "0", "-p", "no:cacheprovider", "-q", test_file],
                           env=env, cwd=ROOT, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        last = (p.stdout.strip().splitlines() or [""])[-1]
        rows.append(dict(label=label, rc=p.returncode, wall_s=wall, pytest=last, load_average_1=os.getloadavg()[0]))
        print(f"{test_file} {label}: {wall:.1f} s ({last})", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--starts", type=int, default=40)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=1, help="runs of the warm and the off case each")
    ap.add_argument("--quick", action="store_true", help="4 starts x 10 iterations (results *_quick.*)")
    ap.add_argument("--presets", default="default,paper", help="comma list of default, paper")
    ap.add_argument("--test-file", default="tests/test_study.py", help="a test file timed cold/warm/off ('': none)")
    args = ap.parse_args()
    if args.quick:
        args.starts, args.iterations = 4, 10
    presets = {"default": (), "paper": ("--paper",)}
    chosen = [c for c in args.presets.split(",") if c]
    with tempfile.TemporaryDirectory(prefix="parasim-cc-") as tmp:
        work = Path(tmp)
        groups = {}
        for name in chosen:
            cache = work / f"cache-{name}"
            rows = [run_once(f"{name} cold", str(cache), args, work, presets[name])]
            files = [p for p in cache.rglob("*") if p.is_file()]
            for i in range(args.repeat):
                rows.append(run_once(f"{name} warm{i + 1 if args.repeat > 1 else ''}", str(cache), args, work,
                                     presets[name]))
            for i in range(args.repeat):
                rows.append(run_once(f"{name} off{i + 1 if args.repeat > 1 else ''}", "0", args, work, presets[name]))
            ref = rows[0]
            identical = all(r["files"] == ref["files"] and r["summary_numbers"] == ref["summary_numbers"] for r in rows)
            for r in rows:
                del r["files"], r["summary_numbers"]
            warm = [r for r in rows if " warm" in r["label"]]
            groups[name] = {
                "command": f"python -m parasim_jax.run --starts {args.starts} --iterations {args.iterations} "
                           f"{' '.join(presets[name])} --quiet --output <tmp>".replace("  ", " "),
                "runs": rows, "cache_after_cold": {"files": len(files), "bytes": sum(p.stat().st_size for p in files)},
                "results_bit_identical": identical,
                "target_met": all(r["xla_compile_s"] <= TARGET_WARM_COMPILE_S for r in warm),
            }
        tests = time_tests(args.test_file, work) if args.test_file else []
    res = {
        "how": "each command's main() in a fresh process, under a compile-event wrapper",
        "machine": machine_info(),
        "presets": groups,
        "target_warm_xla_compile_s": TARGET_WARM_COMPILE_S,
        "test_file": {"file": args.test_file, "runs": tests},
    }
    m = res["machine"]
    lines = [
        "# Persistent compilation cache: the study cold, warm and without the cache",
        "",
        f"`python -m parasim_jax.run` (its main() in a fresh process each, under a wrapper that counts JAX's "
        f"compile events), {args.starts} starts x {args.iterations} iterations: the default (calibrated SPSA, then "
        f"the Levenberg-Marquardt polish) and `--paper`. Machine: {m['platform']}, {m['cpu_count']} CPUs, "
        f"jax {m['jax']}, commit `{m['git_commit'][:10]}`{' (parasim_jax dirty)' if m['git_dirty'] else ''}, "
        f"{m['date']}. The machine is shared: the 1-min load average at the end of each run is given.",
        "",
        "| run | XLA compile [s] | programs | cache hits | trace + lower [s] | study compile_s [s] | study wall_s [s] "
        "| process [s] | load |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for g in groups.values():
        for r in g["runs"]:
            lines.append(
                f"| {r['label']} | {r['xla_compile_s']:.2f} | {r['programs']} | {r['cache_hits']} | "
                f"{r['trace_s'] + r['lower_s']:.2f} | {r['study_compile_s']:.1f} | {r['study_wall_s']:.1f} | "
                f"{r['process_wall_s']:.1f} | {r['load_average_1']:.1f} |")
    refused = sorted({n for g in groups.values() for r in g["runs"] for n in r["refused_for_host_callbacks"]})
    lines += [
        "",
        "- XLA compile: the sum of JAX's `backend_compile_duration` events; on a cache hit it is the time to "
        "load the program. Trace + lower: JAX's tracing and lowering, which the cache does not save. "
        "`compile_s` is the study's own estimate in summary.json (first chunk minus the steady ones: "
        "tracing included).",
        f"- Programs refused by the cache for holding host callbacks: {', '.join(refused) if refused else 'none'}.",
    ]
    for name, g in groups.items():
        warm = [r for r in g["runs"] if " warm" in r["label"]]
        lines += [
            f"- {name} (`{g['command']}`): the cold run left {g['cache_after_cold']['files']} files, "
            f"{g['cache_after_cold']['bytes'] / 2**20:.1f} MiB; starts.csv, table1.csv and every number of "
            f"summary.json except the times {'bit-identical in all runs' if g['results_bit_identical'] else 'NOT identical'}; "
            f"target (issue 20: the second run compiles in <= {TARGET_WARM_COMPILE_S:.0f} s of XLA time) "
            f"{'met' if g['target_met'] else 'NOT met'} ({', '.join('%.2f s' % r['xla_compile_s'] for r in warm)}).",
        ]
    if tests:
        lines += ["", f"`pytest -n 0 {args.test_file}` in a fresh process each (the cache folder through "
                  "`PARASIM_JAX_CACHE`, as tests/conftest.py sets `.pytest_cache/jax`):", "",
                  "| run | wall [s] | pytest | load |", "|---|---|---|---|"]
        lines += [f"| {t['label']} | {t['wall_s']:.1f} | {t['pytest']} | {t['load_average_1']:.1f} |" for t in tests]
    lines += [
        "",
        "Reproduce: `python benchmarks/compile_cache.py` (`--quick` for 4 x 10, `--repeat 2` for two warm and "
        "two off runs).",
    ]
    write_results(RESULTS_DIR, "compile_cache", res, "\n".join(lines) + "\n", quick=args.quick)


if __name__ == "__main__":
    main()
