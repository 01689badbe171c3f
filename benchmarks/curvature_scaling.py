"""SPSA alone with diagonal curvature scaling (``--rescale-every``), against the same runs without it.

``benchmarks/study_quality.py`` found that SPSA alone leaves a few starts of the stated budget
behind the 10 % target, and that they are not in other minima. One cause is a single stiff
coordinate: a start that has picked up a large initial spin r0 sees a curvature along r0 of the
order of 10^4 in normalised units (about 30 at the truth), so with one gain for every
coordinate each of its steps overshoots along r0 and is blocked. The other cause is the spread of
curvatures itself (the Gauss-Newton Hessian's eigenvalues span 1e-5 .. 227): steps stable along
the stiffest coordinates crawl along the soft ones.

The curvature scaling (``SPSA(rescale_every=N)``, this library's heuristic, not the paper's) has
every start measure its cost's second differences along the 19 coordinates every N = 50
iterations (38 simulations) and perturb and step in scaled coordinates, with the scaled
curvatures made as equal as a cap of 10 on the scales allows, at a total that keeps a_k times the
expected curvature along a perturbation at 1. This runs, from the same starts and keys:

* the best SPSA-only setting of ``study_quality.py`` (stated budget, ``--block-tolerance 0.01
  --gradient-averages 4``), without and with ``--rescale-every 50``, for seeds 0 and 1;
* the stated budget alone (q = 1, no tolerance) with ``--rescale-every 50`` (without it: the
  ``stated budget`` row of ``study_quality.md``, the same computation);

and refines the worst start of each scaled run by Levenberg-Marquardt, to tell a start that is
still descending from one that sits in a local minimum. ``--long`` runs only the scaled best
setting, for seeds 0 and 1, at 2000 iterations: the budget stated for SPSA alone.

Usage: ``python benchmarks/curvature_scaling.py [--quick] [--long]`` ->
``results/curvature_scaling{,_long}.{json,md}``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, machine_info, write_results  # noqa: E402
from study_quality import BLOCK_TOLERANCE, BUDGET, DATA, GRADIENT_AVERAGES, summarise  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import parasim_jax as ps  # noqa: E402

RESCALE_EVERY = 50
LONG = 2000  # iterations of --long


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="6 starts, 40 iterations, rescaling every 10")
    ap.add_argument("--long", action="store_true", help=f"only the scaled best setting, seeds 0 and 1, {LONG} iterations")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    args = ap.parse_args(argv)
    data = ps.read_flight_data(DATA)
    truth = ps.read_truth(DATA.with_suffix(".truth.json"))
    n_starts = 6 if args.quick else 40
    n_iter = (80 if args.long else 40) if args.quick else (LONG if args.long else BUDGET["n_iterations"])
    budget = dict(BUDGET, n_iterations=n_iter, chunk_size=20 if args.quick else 100)
    every = 10 if args.quick else RESCALE_EVERY
    best = dict(block_tolerance=BLOCK_TOLERANCE, gradient_averages=GRADIENT_AVERAGES, **budget)
    configs = {
        "averaged_seed0": ps.StudyConfig(n_starts=n_starts, seed=0, **best),
        "averaged_rescaled_seed0": ps.StudyConfig(n_starts=n_starts, seed=0, rescale_every=every, **best),
        "averaged_seed1": ps.StudyConfig(n_starts=n_starts, seed=1, **best),
        "averaged_rescaled_seed1": ps.StudyConfig(n_starts=n_starts, seed=1, rescale_every=every, **best),
        "stated_budget_rescaled_seed0": ps.StudyConfig(n_starts=n_starts, seed=0, rescale_every=every, **budget),
    }
    if args.long:
        configs = {k: v for k, v in configs.items() if k.startswith("averaged_rescaled")}
    checkpoints = (100, 200, 500, 1000, 1500, 2000)
    runs = {name: ps.run_study(data, cfg, progress=not args.quick) for name, cfg in configs.items()}

    first = next(iter(runs.values()))
    cost, space = first.cost, first.space
    floor = ps.noise_floor(truth, np.asarray(cost.weights), len(data))
    theta_true = np.asarray(space.vector({**truth["params"], **truth["y0"]}))
    realised = float(cost(jnp.asarray(theta_true)))
    tr = cost.predict(jnp.asarray(theta_true))
    fc = jax.vmap(lambda t, s: ps.flight_conditions(t, s, cost.system, cost.wind, cost.atmosphere))(tr.ts, tr.states)
    alpha_typ = float(np.median(np.abs(np.asarray(fc.alpha_T))))

    res = {"machine": machine_info(), "data": DATA.name, "quick": args.quick, "rescale_every": every,
           "expected_floor": floor, "realised_floor": realised}
    for name, run in runs.items():
        v = summarise(run, floor, realised, theta_true, alpha_typ)
        v["final_cost_over_realised_floor"] = (np.asarray(run.final_cost) / realised).tolist()
        v["n_blocked_per_start"] = np.asarray(run.spsa.n_blocked).tolist()
        v["rescale_every"] = run.config.rescale_every
        h = np.asarray(run.spsa.history.cost) / realised
        v["within_10pct_at_iteration"] = {int(k): float(np.mean(h[run.inliers, k] < 1.10))
                                          for k in checkpoints if k < h.shape[1]}
        if run.config.rescale_every:
            # the worst inlier, refined by Levenberg-Marquardt from SPSA's end point
            i = int(np.flatnonzero(run.inliers)[np.argmax(run.final_cost[run.inliers])])
            t0 = time.perf_counter()
            z = np.clip(np.asarray(run.spsa.z[i]), 1e-3, 1 - 1e-3)
            lm = ps.fit(ps.LeastSquaresFit(max_iterations=200), cost.normalised_residuals, z, progress=False)
            v["worst_start"] = {"index": i, "spsa_over_realised_floor": float(run.final_cost[i] / realised),
                                "lm_over_realised_floor": float(lm.cost) / realised,
                                "lm_iterations": int(lm.n_iterations), "lm_s": time.perf_counter() - t0}
        res[name] = v

    def row(name, key):
        v = res[key]
        r, c = v["cost_over_realised_floor"], v["config"]
        within = ", ".join(f"{100 * f:.0f} %" for f in v["within_10pct_at_iteration"].values())
        worst = v.get("worst_start")
        lm = (f"{worst['spsa_over_realised_floor']:.3f} -> {worst['lm_over_realised_floor']:.3f} "
              f"({worst['lm_iterations']} its)") if worst else "-"
        return (f"| {name} | {c['seed']} | {v['n_outliers']} | {r['median']:.3f} ({r['q25']:.3f}..{r['q75']:.3f}, "
                f"max {r['max']:.3f}) | **{v['fraction_within_10pct_of_realised_floor']:.0%}** | {within} | "
                f"{v['effective_cd']['error_percent_median']:+.2f} % ({v['effective_cd']['fraction_within_2pct']:.0%}) | "
                f"{np.mean(v['n_blocked_per_start']) / c['n_iterations']:.1%} | {v['n_evaluations'] / c['n_starts']:.0f} | "
                f"{lm} | {v['wall_s']:.0f} |")

    lines = [
        "# SPSA alone with diagonal curvature scaling", "",
        f"`{DATA.name}` with its truth; {res['machine']['platform']}, {res['machine']['cpu_count']} CPUs, "
        f"{res['machine']['date']}{' (QUICK)' if args.quick else ''}.", "",
        f"{n_starts} starts x {n_iter} iterations, calibrated (target step 0.1), A = 100; cost over the realised floor "
        f"H(theta_true) = {realised:.4f}. \"Tolerance, q = 4\": `--block-tolerance {BLOCK_TOLERANCE:g} "
        f"--gradient-averages {GRADIENT_AVERAGES}`; \"scaled\": `--rescale-every {every}`.", "",
        "| run | seed | outliers | inlier cost / realised floor: median (quartiles, max) | inliers within 10 % | "
        f"within 10 % at iterations {', '.join(str(k) for k in checkpoints if k <= n_iter)} | "
        "effective C_d error (within 2 %) | blocked steps | "
        "simulations per start | worst inlier: SPSA -> Levenberg-Marquardt | wall [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
        *[row(label, key) for label, key in (
            ("tolerance, q = 4", "averaged_seed0"), ("tolerance, q = 4, scaled", "averaged_rescaled_seed0"),
            ("tolerance, q = 4", "averaged_seed1"), ("tolerance, q = 4, scaled", "averaged_rescaled_seed1"),
            ("stated budget (q = 1, no tolerance), scaled", "stated_budget_rescaled_seed0")) if key in res],
        "",
        "A worst start that Levenberg-Marquardt cannot take much lower sits in a local minimum of the cost; "
        "no local method run from there would reach the target for it.",
    ]
    write_results(args.out, "curvature_scaling_long" if args.long else "curvature_scaling", res, "\n".join(lines) + "\n", args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
