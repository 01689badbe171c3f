"""The default diagnosis, timed against the code of an earlier commit in the same run.

For each dataset, each code version runs in a fresh Python process that calls
``ps.diagnose(data)`` (the defaults of ``python -m parasim_jax.diagnose``) twice: the first
call is *cold* (every compile included), the second *warm* (the same process, every compiled
program reused). Both versions are ``git worktree``s of ``--new`` (default HEAD), imported through
``PYTHONPATH``; in the old one the diagnosis files (:data:`OWN_FILES`) are those of
``--old-files-from`` (default :data:`OLD_FILES_FROM`), so the rest of the library is the
same in both and the ratio is the diagnosis's own. The
versions alternate per dataset (old, then new) so that both see the machine in about the same
state; the load average is recorded beside each run. Each child also reports its XLA
compilations (count and seconds, from ``jax.monitoring``) and the answers (claims, verdict,
chi2 of the nominal and best models, estimates), compared between the versions.

Targets (issue 18): <= 60 s cold and <= 20 s warm for the default diagnosis.

Usage: ``.venv/bin/python benchmarks/bench_diagnose.py [--data control layer real_log] [--cached-process]
[--warm-calls N] [--rounds R]`` (about 15 min per dataset on the loaded 2-core machine with one round and one
warm call; ``--rounds`` alternates that many fresh processes per version, ``--warm-calls`` repeats the warm call
in each, and the table gives medians). Writes ``benchmarks/results/diagnose.json``
and ``diagnose.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

from _common import RESULTS_DIR, machine_info

REPO = Path(__file__).resolve().parents[1]
TARGET_COLD_S = 60.0
TARGET_WARM_S = 20.0
#: the old code's commit (earlier runs compared against 3b8c1f4, before the work pool, and
#: 053e021, before the fit stopping rule: pass --old-files-from; every file of OWN_FILES must
#: exist in that commit, and _models/_claims/_verdict exist from 098254d on)
OLD_FILES_FROM = "9ccb219"
#: the files of the diagnosis this benchmark is about (the rest of the library is the same in both versions)
OWN_FILES = ("parasim_jax/diagnose/_search.py", "parasim_jax/diagnose/_models.py", "parasim_jax/diagnose/_claims.py",
             "parasim_jax/diagnose/_verdict.py", "parasim_jax/diagnose/_periodic.py", "parasim_jax/diagnose/_stats.py",
             "parasim_jax/diagnose/_residuals.py", "parasim_jax/diagnose/_localise.py", "parasim_jax/diagnose/_hint.py",
             "parasim_jax/diagnose/_identifiability.py", "parasim_jax/estimate/_gradient.py")
DATASETS = {
    "control": "data/discovery/control.csv",
    "layer": "data/discovery/layer.csv",
    "wind_shear": "data/hidden_effects/wind_shear.csv",
    "real_log": "data/logs/prometheus_2022_telemetrum.csv",
}

CHILD = textwrap.dedent("""
    import json, os, sys, time
    t0 = time.perf_counter()
    import jax
    comp = {"n": 0, "s": 0.0}
    def on_event(event, duration, **kw):
        if event.startswith("/jax/core/compile/"):
            comp["s"] += duration
            comp["n"] += event.endswith("backend_compile_duration")
    jax.monitoring.register_event_duration_secs_listener(on_event)
    import numpy as np
    import parasim_jax as ps
    name, path = sys.argv[1], sys.argv[2]
    kw = {}
    if name == "real_log":  # as notebooks/real_flight_log.ipynb: the ingested log with its system
        data = ps.ingest_log(path).flight
        kw["system"] = ps.read_system(path.replace("telemetrum.csv", "system.json"))
    else:
        data = ps.read_flight_data(path)
    t_import = time.perf_counter() - t0
    calls = []
    for rep in range(int(sys.argv[3])):
        c0 = dict(comp)
        t1 = time.perf_counter()
        diag = ps.diagnose(data, progress=False, **kw)
        wall = time.perf_counter() - t1
        best = diag.best_fit
        ests = {}
        for st in diag.selection[1:]:
            ests.update({k: v[0] for k, v in st.estimates.items()})
        calls.append({
            "wall_s": wall, "compiles": comp["n"] - c0["n"], "compile_s": comp["s"] - c0["s"],
            "timings": diag.timings, "load": os.getloadavg()[0], "found": list(diag.found),
            "partial": list(diag.partial), "ranking": list(diag.ranking), "verdict": diag.verdict,
            "nominal_chi2": diag.nominal.chi2, "best_chi2": best.chi2, "best_passes": best.residuals.passes,
            "estimates": ests,
            "refits": {k: r.refit.chi2 for k, r in diag.candidates.items() if r.refit is not None},
            "nominal_theta": [float(v) for v in diag.nominal.theta[: diag.search.n_base]],
        })
    print("RESULT " + json.dumps({"import_s": t_import, "calls": calls}, default=float))
""")


def run_child(code_dir: Path, name: str, path: Path, cache: Path, calls: int = 2) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(code_dir)
    env["PARASIM_JAX_CACHE"] = str(cache)  # parasim_jax's persistent compilation cache: empty = cold
    load0 = os.getloadavg()[0]
    out = subprocess.run([sys.executable, "-c", CHILD, name, str(path), str(calls)], capture_output=True, text=True,
                         cwd=code_dir, env=env)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-3000:])
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    res = json.loads(line[len("RESULT "):])
    res["load_before"] = load0
    return res


def git(*args, cwd=REPO) -> str:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout.strip()


def same_answers(a: dict, b: dict) -> dict:
    """What moved between two calls' answers (relative differences of the numbers)."""
    def rel(x, y):
        return abs(x - y) / max(abs(x), abs(y), 1e-300)

    keys = sorted(set(a["refits"]) | set(b["refits"]))
    return {
        "found_same": a["found"] == b["found"], "partial_same": a["partial"] == b["partial"],
        "verdict_same": a["verdict"] == b["verdict"],
        "nominal_chi2_rel": rel(a["nominal_chi2"], b["nominal_chi2"]),
        "best_chi2_rel": rel(a["best_chi2"], b["best_chi2"]),
        "refits_only_old": [k for k in keys if k not in b["refits"]],
        "refits_only_new": [k for k in keys if k not in a["refits"]],
        "refit_chi2_max_rel": max([rel(a["refits"][k], b["refits"][k]) for k in keys
                                   if k in a["refits"] and k in b["refits"]] or [0.0]),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", nargs="*", default=["control"], choices=sorted(DATASETS))
    ap.add_argument("--new", default="HEAD", help="the commit timed as the new code")
    ap.add_argument("--old-files-from", default=OLD_FILES_FROM,
                    help="the old code: --new with the diagnosis files (OWN_FILES) of this commit")
    ap.add_argument("--out-name", default="diagnose", help="results file stem under benchmarks/results")
    ap.add_argument("--cached-process", action="store_true",
                    help="also time a fresh process reading the persistent cache the first one filled")
    ap.add_argument("--warm-calls", type=int, default=1, help="warm calls after the cold one, per process")
    ap.add_argument("--rounds", type=int, default=1,
                    help="fresh processes per version and dataset, old and new alternating (the machine's speed "
                         "drifts by 10-30 %% between processes)")
    args = ap.parse_args()
    if args.warm_calls < 1 or args.rounds < 1:
        ap.error("--warm-calls and --rounds must be >= 1")
    info = machine_info()
    base_commit = git("rev-parse", args.new)
    old_from = git("rev-parse", args.old_files_from)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        old_dir, new_dir = Path(tmp) / "old", Path(tmp) / "new"
        git("worktree", "add", "--detach", str(new_dir), base_commit)
        git("worktree", "add", "--detach", str(old_dir), base_commit)
        git("checkout", old_from, "--", *OWN_FILES, cwd=old_dir)
        try:
            for i, name in enumerate(args.data):
                path = DATASETS[name]
                runs = {"old": [], "new": []}
                for rnd in range(args.rounds):
                    for v, code in (("old", old_dir), ("new", new_dir)):
                        cache = Path(tmp) / f"cache-{v}-{name}-{rnd}"
                        run = run_child(code, name, code / path, cache, calls=1 + args.warm_calls)
                        if i == 0 and rnd == 0 and args.cached_process:  # a fresh process reading that cache
                            run["cached_process"] = run_child(code, name, code / path, cache, calls=1)["calls"][0]
                        runs[v].append(run)
                        c = run["calls"]
                        print(f"{name} {v} round {rnd + 1}: cold {c[0]['wall_s']:.1f} s, warm "
                              + ", ".join(f"{x['wall_s']:.1f}" for x in c[1:]) + " s"
                              + (f", fresh process with the disk cache {run['cached_process']['wall_s']:.1f} s"
                                 if "cached_process" in run else ""), flush=True)
                stats = {v: {"cold_s": [r["calls"][0]["wall_s"] for r in runs[v]],
                             "warm_s": [c["wall_s"] for r in runs[v] for c in r["calls"][1:]]} for v in runs}
                for st in stats.values():
                    st["cold_median_s"], st["warm_median_s"] = statistics.median(st["cold_s"]), statistics.median(st["warm_s"])
                old, new = runs["old"][0], runs["new"][0]
                rows[name] = {"old": old, "new": new, "rounds": runs, "stats": stats,
                              "ratio_cold": stats["old"]["cold_median_s"] / stats["new"]["cold_median_s"],
                              "ratio_warm": stats["old"]["warm_median_s"] / stats["new"]["warm_median_s"],
                              "answers": same_answers(old["calls"][0], new["calls"][0]),
                              "warm_repeats_cold": {"old": same_answers(old["calls"][0], old["calls"][1]),
                                                    "new": same_answers(new["calls"][0], new["calls"][1])}}
        finally:
            git("worktree", "remove", "--force", str(old_dir))
            git("worktree", "remove", "--force", str(new_dir))
    new_commit = base_commit
    res = {"benchmark": "diagnose", "new_commit": new_commit, "old_files_from": old_from, "old_files": list(OWN_FILES), "targets_s": {"cold": TARGET_COLD_S, "warm": TARGET_WARM_S},
           "datasets": {k: DATASETS[k] for k in rows}, "results": rows, "machine": info,
           "command": "python benchmarks/bench_diagnose.py --data " + " ".join(args.data)
                      + (" --cached-process" if args.cached_process else "")
                      + (f" --old-files-from {args.old_files_from}" if args.old_files_from != OLD_FILES_FROM else "")
                      + (f" --warm-calls {args.warm_calls}" if args.warm_calls != 1 else "")
                      + (f" --rounds {args.rounds}" if args.rounds != 1 else "")}
    RESULTS_DIR.mkdir(exist_ok=True)
    (RESULTS_DIR / f"{args.out_name}.json").write_text(json.dumps(res, indent=2, default=float) + "\n")
    md = ["# Default diagnosis: old code against new, same run", "",
          f"Machine: {info.get('platform', '')}, {info.get('cpu_count')} cores; commit {info.get('git_commit', '')[:10]} "
          f"(dirty: {info.get('git_dirty')}); new code {new_commit[:10]}, old code the same commit with the "
          f"diagnosis files of {old_from[:10]} ({', '.join(f.split('/')[-1] for f in OWN_FILES)}); "
          f"{info.get('date', '')}. "
          f"Command: `{res['command']}`. Each version in a fresh process ({args.rounds} per version and dataset, "
          f"old and new alternating): call 1 cold (compiles included), then {args.warm_calls} warm call(s) (same "
          "process); an empty persistent compilation cache per process (`PARASIM_JAX_CACHE`), and for the first "
          "dataset a further fresh process reading the cache the first one filled. Cold and warm: the median over "
          "the calls, every call in brackets. Compiles: the first round's cold call. Load: the 1-minute load "
          "average at the end of the first round's cold call (2 cores; other jobs share the machine). Speed-up: old "
          "median / new median.", "",
          "| dataset | version | cold s | compiles (s) | warm s | fresh process, disk cache s | load | found | "
          "speed-up cold / warm |", "|---|---|---|---|---|---|---|---|---|"]

    def cell(med, vals):
        return f"{med:.1f}" + (f" ({', '.join(f'{x:.1f}' for x in vals)})" if len(vals) > 1 else "")

    for name, r in rows.items():
        for v in ("old", "new"):
            c = r[v]["calls"][0]
            st = r["stats"][v]
            ratio = f"{r['ratio_cold']:.2f} / {r['ratio_warm']:.2f}" if v == "new" else ""
            cp = r[v].get("cached_process")
            cached = f"{cp['wall_s']:.1f}" if cp else "—"
            md.append(f"| {name} | {v} | {cell(st['cold_median_s'], st['cold_s'])} | {c['compiles']} "
                      f"({c['compile_s']:.0f}) | {cell(st['warm_median_s'], st['warm_s'])} | "
                      f"{cached} | {c['load']:.1f} | {', '.join(c['found']) or 'nothing'} | {ratio} |")
    md += ["", "Targets: cold <= 60 s, warm <= 20 s.", "", "## Answers, old against new (cold calls)", ""]
    for name, r in rows.items():
        md.append(f"- {name}: {json.dumps(r['answers'])}")
    md.append("")
    (RESULTS_DIR / f"{args.out_name}.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
