"""The default study (`make run`, ``python -m parasim_jax.run``) against the paper's literal settings.

Issue 21's target for the default: the paper's study (40 starts x 100 SPSA iterations) and its
finding, with estimates that fit: the median inlier within 10 % of the *realised* noise floor
(the true model's cost on this record) and the effective C_d within 2 % of the truth, in
<= 60 s cold on the 2-core development machine.

Each run is a fresh ``python -m parasim_jax.run`` process, as a user starts it, with an empty
compilation cache (``XDG_CACHE_HOME`` pointed at a new folder, so nothing is reused between
runs) unless ``--warm`` is given. Measured per run: the process's wall time, the study's own
times from ``summary.json``, the inlier costs over the realised floor, the effective C_d error,
and the finding (the STD over the starts of each estimate over its initial STD: it should
collapse for the effective C_d and stay near 1 for C_m and the apparent-mass scales).

Usage: ``python benchmarks/default_study.py [--seeds 0,1,2] [--warm]`` ->
``results/default_study.{json,md}``.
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

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, machine_info, write_results  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NOT_IDENTIFIED = ("cm_scale", "a11_scale", "a15_scale", "a33_scale", "a55_scale")


def one_run(extra: list[str], seed: int, cache: Path, workdir: Path) -> dict:
    out = workdir / f"run-{'-'.join(extra) or 'default'}-{seed}"
    env = dict(os.environ, XDG_CACHE_HOME=str(cache))
    cmd = [sys.executable, "-m", "parasim_jax.run", "--seed", str(seed), "--quiet", "--output", str(out), *extra]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    s = json.loads((out / "summary.json").read_text())
    real = s["noise_floor"]["realised"]["value"]
    fc = np.array([st["final_cost"] for st in s["starts"] if not st["outlier"]], dtype=float)
    eff = s["effective_cd"]
    std_ratio = {"effective_cd": eff["estimate"]["std"] / eff["initial"]["std"]}
    for name in NOT_IDENTIFIED:
        t = s["table1"][name]
        std_ratio[name] = t["estimate"]["std"] / t["initial"]["std"]
    pol = s.get("polish")
    return {
        "argv": extra, "seed": seed, "preset": s["config"].get("preset"),
        "process_wall_s": wall, "study_wall_s": s["wall_s"], "compile_s": s["compile_s"], "spsa_run_s": s["run_s"],
        "polish_s": None if pol is None else pol["wall_s"],
        "n_outliers": s["n_outliers"], "n_starts": len(s["starts"]),
        "median_cost_over_realised_floor": float(np.median(fc) / real),
        "max_cost_over_realised_floor": float(np.max(fc) / real),
        "fraction_within_10pct_of_realised_floor": float(np.mean(fc / real < 1.10)),
        "effective_cd_error_percent": s["truth"]["effective_cd"]["error_percent"],
        "std_ratio_estimate_over_initial": std_ratio,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--warm", action="store_true", help="reuse one compilation cache across the runs")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        shared = tmp / "cache"
        for extra in ([], ["--paper"]):
            for seed in (seeds if not extra else seeds[:1]):
                cache = shared if args.warm else tmp / f"cache-{len(runs)}"
                r = one_run(extra, seed, cache, tmp)
                print(json.dumps(r), flush=True)
                runs.append(r)
    res = {"machine": machine_info(), "warm_cache": args.warm, "runs": runs,
           "targets": {"median_cost_over_realised_floor": 1.10, "effective_cd_error_percent": 2.0,
                       "process_wall_s_cold": 60.0}}
    md = ["# The default study against the paper's literal settings", "",
          f"`python benchmarks/default_study.py --seeds {args.seeds}{' --warm' if args.warm else ''}`, "
          f"{res['machine'].get('date')}, commit {res['machine'].get('git_commit', '?')}, "
          f"{res['machine'].get('platform')}, {os.cpu_count()} CPUs. Each row is one fresh "
          f"`python -m parasim_jax.run` process with {'a shared' if args.warm else 'an empty'} compilation cache.",
          "", "| run | seed | wall (process) | of which polish | inlier cost / realised floor: median (max) "
          "| within 10 % | outliers | C_d,eff error | STD ratio C_d,eff | STD ratios C_m, A11, A15, A33, A55 |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        sr = r["std_ratio_estimate_over_initial"]
        md.append(f"| {' '.join(r['argv']) or 'default'} | {r['seed']} | {r['process_wall_s']:.1f} s | "
                  + ("—" if r["polish_s"] is None else f"{r['polish_s']:.1f} s") + " | "
                  f"{r['median_cost_over_realised_floor']:.3f} ({r['max_cost_over_realised_floor']:.3f}) | "
                  f"{r['fraction_within_10pct_of_realised_floor']:.0%} | {r['n_outliers']} | "
                  f"{r['effective_cd_error_percent']:+.2f} % | {sr['effective_cd']:.3f} | "
                  + ", ".join(f"{sr[n]:.2f}" for n in NOT_IDENTIFIED) + " |")
    md += ["", "Targets (issue 21): median inlier within 10 % of the realised floor, effective C_d within 2 %, "
           "<= 60 s cold. The STD ratio is the STD over the starts of the estimate over that of the initial "
           "guesses: the paper's finding is that it collapses for the effective C_d and stays near 1 for C_m "
           "and the apparent-mass scales.", ""]
    write_results(RESULTS_DIR, "default_study", res, "\n".join(md) + "\n")


if __name__ == "__main__":
    main()
