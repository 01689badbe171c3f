"""Diagnose every bundled hidden-effect scenario and tabulate what was found against the truth.

For each of ``data/hidden_effects/{wind_bias,wind_scale,wind_shear,glide,control}`` it runs
``ps.diagnose`` with the CLI's defaults and records: the nominal model's residual tests, the
effects found (best first, with the ones the data cannot tell apart), the hidden effect's
rank, its refit's cost over the noise floor, whether its residuals then pass, and its
estimates against the truth in standard errors (coloured-residual SE).

Usage: ``.venv/bin/python benchmarks/hidden_effect_scenarios.py`` (about 4 min).
Writes ``benchmarks/results/hidden_effects.json`` and ``hidden_effects.md``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path


from _common import RESULTS_DIR, machine_info

import parasim_jax as ps
from parasim_jax.data import noise_floor

DATA = Path(__file__).resolve().parents[1] / "data" / "hidden_effects"
SCENARIOS = ("wind_bias", "wind_scale", "wind_shear", "glide", "control")


def main() -> None:
    info = machine_info()
    rows = {}
    for name in SCENARIOS:
        data = ps.read_flight_data(DATA / f"{name}.csv")
        truth = ps.read_truth(DATA / f"{name}.truth.json")
        t0 = time.perf_counter()
        diag = ps.diagnose(data, progress=False)
        wall = time.perf_counter() - t0
        floor = noise_floor(truth, diag.search.pem_weights, len(data.t))
        hidden = sorted({k.split(".")[0] for k in truth["effect_params"]})
        row = {
            "wall_s": wall, "hidden": hidden, "found": diag.found, "verdict": diag.verdict,
            "nominal_passes": diag.nominal.residuals.passes, "nominal_cost_over_floor": diag.nominal.pem_cost / floor,
            "n_refits": sum(r.refit is not None for r in diag.candidates.values()),
            "significant": [k for k, r in diag.candidates.items() if r.significant],
        }
        for lab in hidden:
            r = diag.candidates[lab]
            row.update(rank=diag.ranking.index(lab) + 1, after_passes=r.refit.residuals.passes,
                       after_cost_over_floor=r.refit.pem_cost / floor, score=r.score, lr_p=r.lr_p,
                       delta_aic=r.refit.aic - diag.nominal.aic,
                       estimates={n: {"value": v, "se": se, "truth": truth["effect_params"][n],
                                      "error_in_se": (v - truth["effect_params"][n]) / se}
                                  for n, (v, _, se) in r.estimates.items()})
        rows[name] = row
        print(name, json.dumps({k: v for k, v in row.items() if k != "verdict"}, default=float))
    res = {"scenarios": rows, "machine": info}
    RESULTS_DIR.mkdir(exist_ok=True)
    (RESULTS_DIR / "hidden_effects.json").write_text(json.dumps(res, indent=2, default=float) + "\n")
    md = ["# Hidden-effect scenarios: what `ps.diagnose` finds", "",
          f"CLI defaults; {info['cpu_count']} CPUs, {info['date']}, commit {info['git_commit'][:10]}.", "",
          "| scenario | nominal residuals | found (best first) | hidden effect's rank | cost / noise floor after | residuals after | estimate (truth) | wall [s] |",
          "|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        if r["hidden"]:
            est = "; ".join(f"{n} = {e['value']:.4g} ± {e['se']:.2g} ({e['truth']:g}, {e['error_in_se']:+.1f} SE)"
                            for n, e in r["estimates"].items())
            md.append(f"| {name} | {'pass' if r['nominal_passes'] else 'fail'} "
                      f"({r['nominal_cost_over_floor']:.1f} × floor) | {', '.join(r['found'])} | {r['rank']} | "
                      f"{r['after_cost_over_floor']:.3f} | {'pass' if r['after_passes'] else 'fail'} | {est} | "
                      f"{r['wall_s']:.0f} |")
        else:
            md.append(f"| {name} | {'pass' if r['nominal_passes'] else 'fail'} ({r['nominal_cost_over_floor']:.2f} × floor) "
                      f"| {', '.join(r['found']) or 'nothing'} | — | — | — | significant: {', '.join(r['significant']) or 'none'} "
                      f"| {r['wall_s']:.0f} |")
    md += ["", "The first row's wall time includes compiling; the rest reuse the programs.", ""]
    (RESULTS_DIR / "hidden_effects.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
