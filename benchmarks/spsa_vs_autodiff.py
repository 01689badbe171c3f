"""Exact gradients against SPSA: derivative cost ratios and the 40-start comparison.

Part 1 (speed targets of the derivatives): on the bundled synthetic flight test (121 samples,
19 parameters), time one cost evaluation, one reverse-mode gradient (checkpointed adjoint)
and one forward-mode residual Jacobian (``diffrax.ForwardMode`` + ``jax.jacfwd``), for a
single start and for the batch of 40 starts (plain ``vmap``), each the median of
``--repeats`` calls after compiling. Targets: gradient <= 5x one evaluation, Jacobian <= 8x.

Part 2: ``compare_methods`` -- SPSA (paper and calibrated gains), projected Adam, L-BFGS and
Levenberg-Marquardt from the same 40 starts -- and the target that the best autodiff method
reaches the SPSA study's median final cost in <= 1/10 of SPSA's wall time (both including
compilation).

Usage: ``python benchmarks/spsa_vs_autodiff.py [--quick]`` ->
``results/spsa_vs_autodiff.{json,md}`` and ``results/spsa_vs_autodiff.png``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, machine_info, repeat_timing, write_json  # noqa: E402

import equinox as eqx  # noqa: E402

import parasim_jax as ps  # noqa: E402
from parasim_jax.estimate._compare import CompareConfig, compare_methods, measure_equivalents  # noqa: E402
from parasim_jax.estimate._study import study_setup  # noqa: E402
from parasim_jax.estimate._gradient import BoundedLBFGS, LeastSquaresFit, ProjectedAdam  # noqa: E402
from parasim_jax.report._compare_report import clean_json, compare_table, write_compare_run  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / "data" / "synthetic_g12.csv"
TRUTH = DATA.with_suffix(".truth.json")
GRAD_TARGET, JAC_TARGET, TIME_TARGET = 5.0, 8.0, 0.1


@eqx.filter_jit
def _eval(cost, th):
    return cost(th)


@eqx.filter_jit
def _grad(cost, th):
    return cost.value_and_gradient(th)


@eqx.filter_jit
def _jac(cost, th):
    return cost.residual_jacobian(th)


def _time(fn, *args, repeats):
    """Median steady time and compile time (first call minus the steady median) [s]."""
    first, steady, _ = repeat_timing(fn, *args, repeats=repeats)
    t = float(np.median(steady))
    return t, first - t


def derivative_ratios(cost, space, z0, repeats, n_single=8) -> dict:
    """Single-start ratios at each of the first ``n_single`` starts (median and range: the
    ratio depends on the point, through the solver's step count) and the batched ratios."""
    th = np.asarray(space.from_normalised(z0))
    single = []
    for i in range(min(n_single, th.shape[0])):
        row = {}
        for name, fn in (("eval", _eval), ("grad", _grad), ("jac", _jac)):
            t, c = _time(fn, cost, th[i], repeats=repeats)
            row[f"t_{name}_ms"] = 1e3 * t
            row[f"compile_{name}_s"] = c
        row["grad_ratio"] = row["t_grad_ms"] / row["t_eval_ms"]
        row["jac_ratio"] = row["t_jac_ms"] / row["t_eval_ms"]
        row["solver_steps"] = int(cost.predict(th[i]).num_steps)
        single.append(row)
    out = {"single_starts": single}
    out["single"] = {k: float(np.median([r[k] for r in single])) for k in single[0]}
    out["single"]["grad_ratio_range"] = [min(r["grad_ratio"] for r in single), max(r["grad_ratio"] for r in single)]
    out["single"]["jac_ratio_range"] = [min(r["jac_ratio"] for r in single), max(r["jac_ratio"] for r in single)]
    out["single"]["n"] = len(single)
    # the batch: the comparison's own measurement, passed on to it (measured once)
    eq = measure_equivalents(cost, z0, repeats=repeats)
    row = {f"t_{n}_ms": 1e3 * eq[f"t_{n}_s"] for n in ("eval", "grad", "jac")}
    row.update({f"compile_{n}_s": eq[f"compile_{n}_s"] for n in ("eval", "grad", "jac")})
    row["grad_ratio"], row["jac_ratio"], row["n"] = eq["grad_equivalents"], eq["jac_equivalents"], eq["batch"]
    out["equivalents"] = eq
    out["batch"] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 starts, few iterations (a smoke run, *_quick files)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    data = ps.read_flight_data(DATA)
    n_starts = 4 if args.quick else 40
    cfg = CompareConfig(n_starts=n_starts)
    if args.quick:
        cfg = CompareConfig(n_starts=4, spsa_iterations=10, adam=ProjectedAdam(max_iterations=10),
                            lbfgs=BoundedLBFGS(max_iterations=5), lm=LeastSquaresFit(max_iterations=5))
    space, cost, z0, _ = study_setup(data, cfg.channels, cfg.n_starts, cfg.seed)  # what compare_methods uses

    t0 = time.perf_counter()
    ratios = derivative_ratios(cost, space, z0, args.repeats)
    print(json.dumps({k: v for k, v in ratios.items() if k not in ("single_starts", "equivalents")}, indent=1),
          flush=True)
    t_ratios = time.perf_counter() - t0

    result = compare_methods(data, cfg, equivalents=ratios.pop("equivalents"), progress=True)
    tmp = Path(tempfile.mkdtemp())
    s = write_compare_run(result, tmp, truth=TRUTH)
    suffix = "_quick" if args.quick else ""
    RESULTS_DIR.mkdir(exist_ok=True)
    shutil.copy(tmp / "figures" / "compare.png", RESULTS_DIR / f"spsa_vs_autodiff{suffix}.png")

    best = s["fastest_autodiff_to_spsa_median"]
    frac = s["methods"][best]["fraction_of_spsa_wall"] if best else None
    targets = {
        "gradient_over_eval_single": {"measured": ratios["single"]["grad_ratio"], "target": GRAD_TARGET,
                                      "met": ratios["single"]["grad_ratio"] <= GRAD_TARGET},
        "jacobian_over_eval_single": {"measured": ratios["single"]["jac_ratio"], "target": JAC_TARGET,
                                      "met": ratios["single"]["jac_ratio"] <= JAC_TARGET},
        "gradient_over_eval_batch": {"measured": ratios["batch"]["grad_ratio"], "target": GRAD_TARGET,
                                     "met": ratios["batch"]["grad_ratio"] <= GRAD_TARGET},
        "jacobian_over_eval_batch": {"measured": ratios["batch"]["jac_ratio"], "target": JAC_TARGET,
                                     "met": ratios["batch"]["jac_ratio"] <= JAC_TARGET},
        "best_autodiff_time_to_spsa_median_over_spsa_wall": {
            "method": best, "measured": frac, "target": TIME_TARGET, "met": frac is not None and frac <= TIME_TARGET},
    }
    record = {"machine": machine_info(), "derivatives": ratios, "derivatives_wall_s": t_ratios,
              "compare": s, "targets": targets}
    write_json(RESULTS_DIR / f"spsa_vs_autodiff{suffix}.json", clean_json(record))
    r1, rb = ratios["single"], ratios["batch"]
    lines = [
        "# SPSA vs autodiff (`python benchmarks/spsa_vs_autodiff.py`)", "",
        f"Machine: {record['machine']['platform']} ({record['machine']['cpu_count']} CPUs, {record['machine']['jax_backend']}), "
        f"{record['machine'].get('date', '')}. Data: `data/synthetic_g12.csv` (121 samples, 6 channels, 19 parameters).",
        "", "## Derivative cost (median of %d calls after compiling)" % args.repeats, "",
        "| | cost evaluation | reverse-mode gradient | forward-mode Jacobian (19 columns) | gradient / eval | Jacobian / eval |",
        "|---|---|---|---|---|---|",
        f"| one start (median of {r1['n']} starts) | {r1['t_eval_ms']:.1f} ms | {r1['t_grad_ms']:.1f} ms | "
        f"{r1['t_jac_ms']:.1f} ms | {r1['grad_ratio']:.2f} (range {r1['grad_ratio_range'][0]:.2f}-"
        f"{r1['grad_ratio_range'][1]:.2f}; target <= {GRAD_TARGET:g}) | {r1['jac_ratio']:.2f} (range "
        f"{r1['jac_ratio_range'][0]:.2f}-{r1['jac_ratio_range'][1]:.2f}; target <= {JAC_TARGET:g}) |",
        f"| {rb['n']} starts, vmap | {rb['t_eval_ms']:.1f} ms | {rb['t_grad_ms']:.1f} ms | {rb['t_jac_ms']:.1f} ms | "
        f"{rb['grad_ratio']:.2f} | {rb['jac_ratio']:.2f} |",
        "", "## The comparison (same data, same starts)", "", compare_table(s), "",
        f"SPSA study's median final cost {s['spsa_median_final_cost']:.5g}; noise floor {s.get('noise_floor', float('nan')):.5g}; "
        f"best cost any method found {s['best_cost']:.5g}.",
        "",
        f"Target: best autodiff method to SPSA's median final cost in <= {TIME_TARGET:g} of SPSA's wall time "
        f"(both incl. compile): {best} at {frac if frac is None else f'{frac:.3f}'} -> "
        f"{'met' if targets['best_autodiff_time_to_spsa_median_over_spsa_wall']['met'] else 'MISSED'}.",
        "", f"![comparison](spsa_vs_autodiff{suffix}.png)", "",
    ]
    (RESULTS_DIR / f"spsa_vs_autodiff{suffix}.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
