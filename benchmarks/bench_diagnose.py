"""The whole diagnosis of one dataset, timed: target <= 60 s on the 2-core machine.

Each configuration runs in a fresh Python process, so its wall time includes every compile:

* ``issue`` -- what the target names: residual analysis, identifiability, score tests of all
  eleven library effects and refits of the top 3 (``refit_all_significant=False``), starting
  from a fitted nominal estimate (passed in, as a user with a fitted model would);
* ``default`` -- ``python -m parasim_jax.diagnose``'s defaults from nothing: the nominal fit
  from four starts, then refits of the top 3 and of every other significant, distinguishable
  candidate, and the hint;
* ``baseline`` -- the same as ``issue`` but refitting every candidate (no score-test
  screening), the ratio's baseline.

Dataset: ``data/hidden_effects/wind_shear.csv`` (121 samples, 6 channels). The nominal
estimate for ``issue``/``baseline`` comes from a first process (timed too, reported apart).

Usage: ``.venv/bin/python benchmarks/bench_diagnose.py`` (about 5 min).
Writes ``benchmarks/results/diagnose.json`` and ``diagnose.md``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

from _common import RESULTS_DIR, machine_info

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "data" / "hidden_effects" / "wind_shear.csv"
TARGET_S = 60.0

CHILD = textwrap.dedent("""
    import json, sys, time
    t0 = time.perf_counter()
    import parasim_jax as ps
    cfg = json.loads(sys.argv[1])
    data = ps.read_flight_data(cfg["data"])
    theta = cfg.get("theta")
    t1 = time.perf_counter()
    diag = ps.diagnose(data, theta=theta, top=cfg["top"], refit_all_significant=cfg["all_significant"],
                       progress=False)
    t2 = time.perf_counter()
    base = diag.search.base.names
    print(json.dumps({"import_s": t1 - t0, "diagnose_s": t2 - t1, "wall_s": t2 - t0, "timings": diag.timings,
                      "found": diag.found, "n_refits": sum(r.refit is not None for r in diag.candidates.values()),
                      "theta": dict(zip(base, map(float, diag.nominal.theta[:len(base)]))),
                      "nominal_pem": diag.nominal.pem_cost}))
""")


def run(cfg: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(cfg)], capture_output=True, text=True, cwd=REPO)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    info = machine_info()
    default = run({"data": str(DATA), "top": 3, "all_significant": True})
    theta = default["theta"]
    issue = run({"data": str(DATA), "top": 3, "all_significant": False, "theta": theta})
    baseline = run({"data": str(DATA), "top": 11, "all_significant": False, "theta": theta})
    res = {
        "dataset": str(DATA.relative_to(REPO)),
        "target_s": TARGET_S,
        "issue": issue,
        "default": default,
        "baseline_refit_all": baseline,
        "ratio_issue_over_baseline": issue["wall_s"] / baseline["wall_s"],
        "target_met": issue["wall_s"] <= TARGET_S,
        "default_within_target": default["wall_s"] <= TARGET_S,
        "machine": info,
    }
    RESULTS_DIR.mkdir(exist_ok=True)
    (RESULTS_DIR / "diagnose.json").write_text(json.dumps(res, indent=2) + "\n")
    rows = [("issue: estimate given, score tests + refits of the top 3", issue),
            ("default CLI: nominal fit + top 3 + significant ones", default),
            ("baseline: estimate given, refit all 11", baseline)]
    md = ["# Diagnosis timing", "", f"Dataset `{res['dataset']}`; each row a fresh process (compiles included); "
          f"{info.get('cpu_count', '?')} CPUs, {info.get('date', '')}, commit {info.get('git_commit', '')}.", "",
          "| configuration | wall [s] | of which diagnose [s] | refits | found | stages [s] |", "|---|---|---|---|---|---|"]
    for label, r in rows:
        st = ", ".join(f"{k} {v:.1f}" for k, v in r["timings"].items() if k != "total")
        md.append(f"| {label} | {r['wall_s']:.1f} | {r['diagnose_s']:.1f} | {r['n_refits']} | {', '.join(r['found'])} | {st} |")
    md += ["", f"Target <= {TARGET_S:.0f} s for the issue's configuration: "
           f"{'met' if res['target_met'] else 'MISSED'} ({issue['wall_s']:.1f} s); ratio against refitting every "
           f"candidate: {res['ratio_issue_over_baseline']:.2f}. The default CLI run from nothing: "
           f"{default['wall_s']:.1f} s ({'within' if res['default_within_target'] else 'over'} the target).", ""]
    (RESULTS_DIR / "diagnose.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
