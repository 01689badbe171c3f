"""Discovery on flights whose hidden physics the library did not write, tabulated.

Diagnoses each scenario of ``data/discovery`` (hidden effects written from first principles
in ``data/_independent_effects.py``, without the library's effect classes) with the defaults
of ``python -m parasim_jax.diagnose`` and records, against the scenario's expected answer:
what was claimed, what was called confounded, where the model fails (the localisation) and
the periodicity, chi2/N of the nominal and the best model (about 1 at the noise level), the
best model's cost over the noise floor, whether its residuals pass, and the wall time.

``right`` applies the scenario's expected answer mechanically:

* ``effect``: the first claimed effect is a library effect that stands for the hidden
  physics (``LIBRARY_ANSWER``; for ``spin_glide`` either ``glide``, turned by the fitted
  initial yaw rate, or ``coning`` with its period within 6 s of the spin's, as
  ``tests/test_discovery.py::test_spin_with_glide`` accepts: a gliding canopy that spins
  steadily flies a circle, a horizontal force rotating at the spin period), or -- for physics the library lacks (``gust``) -- nothing
  is claimed as a full explanation (the best model still fails) and a significant
  localisation overlaps the expected time window;
* ``confounded``: nothing claimed, and the effect that stands for it is listed as mimicked;
* ``none``: nothing claimed.

Usage: ``.venv/bin/python benchmarks/discovery.py`` (about 10-20 min on 2 cores).
Writes ``benchmarks/results/discovery.json`` and ``discovery.md``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from _common import RESULTS_DIR, machine_info

import parasim_jax as ps
from parasim_jax.report._diagnose_report import truth_check

DATA = Path(__file__).resolve().parents[1] / "data" / "discovery"
SCENARIOS = ("layer", "gust", "spin_glide", "coning", "density", "control")
#: the library effect standing for each scenario's hidden physics (None: not in the library)
LIBRARY_ANSWER = {"layer": "updraft_layer", "gust": None, "spin_glide": "glide or coning", "coning": "coning",
                  "density": "density", "control": None}


def _right(name, diag, truth) -> bool:
    kind = truth["expected"]["kind"]
    lab = LIBRARY_ANSWER[name]
    if kind == "none":
        return not diag.found
    if kind == "confounded":
        return not diag.found and lab in diag.verdict and "mimicked by" in diag.verdict
    if name == "spin_glide":
        if not diag.found or diag.found[0] not in ("glide", "coning"):
            return False
        return diag.found[0] == "glide" or abs(diag.tuned_periods["coning"] - truth["expected"]["where"]["period_s"]) < 6.0
    if lab is not None:
        return bool(diag.found) and diag.found[0] == lab
    t0, t1 = truth["expected"]["where"]["time_s"]
    loc = diag.localisation
    seg = [s for s in (loc.significant() if loc is not None else []) if s.coordinate == "time"
           and s.lo < t1 and s.hi > t0]
    return bool(seg) and (not diag.found or not diag.best_fit.residuals.passes)


def _period(row) -> str:
    """The tuned coning period where coning was claimed (with the truth's period, if it has one)."""
    if "coning" not in row["found"]:
        return "—"
    want = row["expected"].get("where", {}).get("period_s")
    got = row["tuned_periods_s"].get("coning")
    return f"{got:.1f}" + (f" (truth {want:g})" if want is not None else "")


def main() -> None:
    info = machine_info()
    rows = []
    for name in SCENARIOS:
        data = ps.read_flight_data(DATA / f"{name}.csv")
        truth = ps.read_truth(DATA / f"{name}.truth.json")
        t0 = time.perf_counter()
        diag = ps.diagnose(data, progress=False)
        wall = time.perf_counter() - t0
        tc = truth_check(diag, truth)
        n = diag.search.n_residuals
        best = diag.best_fit
        loc = diag.localisation
        rows.append({
            "scenario": name, "hidden": truth["hidden_effect"], "expected": truth["expected"],
            "library_answer": LIBRARY_ANSWER[name], "found": diag.found, "right": _right(name, diag, truth),
            "nominal_chi2_per_sample": diag.nominal.chi2 / n, "best_chi2_per_sample": best.chi2 / n,
            "nominal_passes": diag.nominal.residuals.passes, "best_passes": best.residuals.passes,
            "best_cost_over_floor": best.pem_cost / tc["noise_floor"],
            "localisation": [] if loc is None else loc.sentences(),
            "tuned_periods_s": diag.tuned_periods, "verdict": diag.verdict, "wall_s": wall,
            "timings_s": diag.timings,
        })
        print(f"{name}: found {diag.found} right={rows[-1]['right']} ({wall:.0f} s)", flush=True)
    out = {"benchmark": "discovery", "machine": info, "scenarios": rows}
    (RESULTS_DIR / "discovery.json").write_text(json.dumps(out, indent=2, default=float) + "\n")
    lines = ["# Discovery on independently written hidden physics", "",
             f"Machine: {info.get('platform', '')}, {info.get('cpu_count')} cores (load {info.get('load_average_1_5_15')}); commit {info.get('git_commit', '')[:10]} (dirty: {info.get('git_dirty')}); {info.get('date', '')}.",
             "Command: `.venv/bin/python benchmarks/discovery.py`.", "",
             "| scenario | expected | library answer | claimed | right | coning period [s] | χ²/N nominal → best | "
             "best passes | best cost / floor | wall s |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scenario']} | {r['expected']['kind']} | {r['library_answer'] or '—'} | "
                     f"{', '.join(r['found']) or 'nothing'} | {'yes' if r['right'] else '**no**'} | "
                     f"{_period(r)} | {r['nominal_chi2_per_sample']:.2f} → {r['best_chi2_per_sample']:.2f} | "
                     f"{'yes' if r['best_passes'] else 'no'} | {r['best_cost_over_floor']:.2f} | {r['wall_s']:.0f} |")
    lines += ["", "## Verdicts", ""]
    for r in rows:
        lines += [f"### {r['scenario']}", "", "```", r["verdict"], "```", ""]
    (RESULTS_DIR / "discovery.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
