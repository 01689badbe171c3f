"""Estimation quality of the SPSA study on the bundled synthetic flight (known truth, no hidden effect).

What the issue asks (item 10): with the paper's settings, the inlier starts' final cost relative
to the noise floor; with a stated iteration budget, the inliers within 10 % of the noise floor,
the effective C_d within 2 % of the truth, its spread collapsing while C_m and the apparent-mass
scales keep theirs.

Two references for "the noise floor" are reported side by side:

* the *expected* floor ``E[H(theta_true)] = N sum_i P_ii sigma_i^2`` (``ps.noise_floor``);
* the *realised* floor ``H(theta_true)``: the cost of the true model given this dataset's noise.

On a finite record they differ (here by 15 %: the noise realisation is about two standard
deviations above its mean). Measured against the expected floor, the true parameters themselves
would miss a 10 % target; a fit gets below them only by absorbing part of the noise. So the
10 % target is measured against the realised floor. The lowest cost found is reported too
(Levenberg-Marquardt from the truth, and the polished starts).

A third run repeats the stated budget with the initial yaw rate r0's box narrowed to +-0.05 rad/s,
a fourth with a blocking tolerance (``--block-tolerance 0.01``: a step may raise the cost by
up to 0.01, about 3.6 % of the realised floor, and still be accepted), and a fifth adds Spall's
gradient averaging to that tolerance (``--gradient-averages 4``: four simultaneous-perturbation
estimates per iteration, 9 simulations per iteration and start instead of 3).

The stated budget's starts are then refined by Levenberg-Marquardt (``ps.polish_study``,
``--polish 200``): this shows whether the starts that lag are in other minima (the polish would
stay there) or on SPSA's slow directions (it reaches the floor). The stated budget and its polish
are repeated with seed 1 (other initial guesses and PRNG keys). The Gauss-Newton Hessian of the
cost at the truth, in the normalised units SPSA works in, gives the conditioning behind it.

Usage: ``python benchmarks/study_quality.py [--quick]`` -> ``results/study_quality.{json,md}``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, machine_info, write_results  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import parasim_jax as ps  # noqa: E402
from parasim_jax.report._study_report import effective_cd  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / "data" / "synthetic_g12.csv"
# The budget we state for the 10 % target: Spall's calibration, a larger stability constant A
# (a nearly constant step for the first hundred iterations), ten times the paper's iterations.
BUDGET = dict(n_iterations=1000, calibrate=True, target_step=0.1, A=100.0)
YAW_RATE_BOUND = 0.05  # rad/s, r0's half-width in the third run (the default is 0.3)
BLOCK_TOLERANCE = 0.01  # cost units, the fourth run's blocking tolerance (the default is 0)
GRADIENT_AVERAGES = 4  # the fifth run's simultaneous-perturbation estimates per iteration (the default is 1)
POLISH_ITERATIONS = 200  # Levenberg-Marquardt iterations at most, from each start's SPSA estimate


def summarise(res, floor: float, realised: float, theta_true, alpha_typ: float) -> dict:
    inl = res.inliers
    fc = np.asarray(res.final_cost)[inl]

    def cd(th):
        return effective_cd(res, th, alpha_typ)

    true_cd = float(cd(theta_true))
    t1 = res.table1()
    q = lambda x: {k: float(v) for k, v in zip(("min", "q25", "median", "q75", "max"), np.quantile(x, [0, .25, .5, .75, 1]))}
    return {
        "config": {k: getattr(res.config, k) for k in ("n_starts", "n_iterations", "a", "c", "A", "alpha", "gamma",
                                                        "calibrate", "target_step", "blocking", "block_tolerance",
                                                        "seed", "gradient_averages")},
        "n_inliers": int(inl.sum()), "n_outliers": int((~inl).sum()),
        "cost_over_expected_floor": q(fc / floor),
        "cost_over_realised_floor": q(fc / realised),
        "fraction_within_10pct_of_expected_floor": float(np.mean(fc / floor < 1.10)),
        "fraction_within_10pct_of_realised_floor": float(np.mean(fc / realised < 1.10)),
        "effective_cd": {"truth": float(true_cd), "median_estimate": float(np.median(cd(res.theta[inl]))),
                         "median_model": float(cd(res.median_theta()[None])[0]),
                         "error_percent_median": float((np.median(cd(res.theta[inl])) - true_cd) / true_cd * 100),
                         "fraction_within_2pct": float(np.mean(np.abs(cd(res.theta[inl]) - true_cd) / true_cd < 0.02)),
                         "std_estimate_over_std_initial": float(np.std(cd(res.theta[inl])) / np.std(cd(res.theta0[inl])))},
        "std_ratio_estimate_over_initial": {n: t1[n]["estimate"]["std"] / t1[n]["initial"]["std"] for n in t1},
        "wall_s": res.wall_s, "n_evaluations": res.n_evaluations,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="8 starts, 20 / 50 iterations")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    args = ap.parse_args(argv)
    data = ps.read_flight_data(DATA)
    truth = ps.read_truth(DATA.with_suffix(".truth.json"))
    n_starts = 8 if args.quick else 40
    paper_cfg = ps.StudyConfig(n_starts=n_starts, n_iterations=20 if args.quick else 100)
    budget = dict(BUDGET, n_iterations=50 if args.quick else BUDGET["n_iterations"])
    budget_cfg = ps.StudyConfig(n_starts=n_starts, **budget)

    paper = ps.run_study(data, paper_cfg, progress=not args.quick)
    cost, space = paper.cost, paper.space
    floor = ps.noise_floor(truth, np.asarray(cost.weights), len(data))
    theta_true = np.asarray(space.vector({**truth["params"], **truth["y0"]}))
    realised = float(cost(jnp.asarray(theta_true)))
    # the best fit these data allow: Levenberg-Marquardt from the truth (pulled 2 % inside the box)
    t0 = time.perf_counter()
    z_true = np.clip(np.asarray(space.to_normalised(jnp.asarray(theta_true))), 0.02, 0.98)
    lm = ps.fit(ps.LeastSquaresFit(max_iterations=60), cost.normalised_residuals, z_true, progress=False)
    lm_s = time.perf_counter() - t0
    best = float(lm.cost)
    # the flight's typical total angle of attack, along the true model's trajectory
    tr = cost.predict(jnp.asarray(theta_true))
    fc = jax.vmap(lambda t, s: ps.flight_conditions(t, s, cost.system, cost.wind, cost.atmosphere))(tr.ts, tr.states)
    alpha_typ = float(np.median(np.abs(np.asarray(fc.alpha_T))))
    cd_star = float(cost.system.cd_table(alpha_typ))

    run = ps.run_study(data, budget_cfg, progress=not args.quick)
    # the same with the initial yaw rate's box narrowed (benchmarks/yaw_rate_box.py: the
    # lagging starts are iterates that wandered to a large, conserved spin r0)
    narrow = ps.run_study(data, budget_cfg, space=ps.paper_parameters(data, yaw_rate_bound=YAW_RATE_BOUND),
                          progress=not args.quick)
    # the same with a blocking tolerance: the iterate may climb out of a shallow local minimum
    tolerant = ps.run_study(data, ps.StudyConfig(n_starts=n_starts, block_tolerance=BLOCK_TOLERANCE, **budget),
                            progress=not args.quick)
    averaged = ps.run_study(data, ps.StudyConfig(n_starts=n_starts, block_tolerance=BLOCK_TOLERANCE,
                                                 gradient_averages=GRADIENT_AVERAGES, **budget),
                            progress=not args.quick)
    polished = ps.polish_study(run, 10 if args.quick else POLISH_ITERATIONS, progress=not args.quick)
    # the stated budget and its polish from other starts and keys
    run_s1 = ps.run_study(data, ps.StudyConfig(n_starts=n_starts, seed=1, **budget), progress=not args.quick)
    polished_s1 = ps.polish_study(run_s1, 10 if args.quick else POLISH_ITERATIONS, progress=not args.quick)
    lowest = min(best, float(np.min(polished.final_cost)), float(np.min(polished_s1.final_cost)))
    # the conditioning SPSA faces: the Gauss-Newton Hessian 2 J'J at the truth (normalised units)
    J = np.asarray(jax.jit(jax.jacfwd(cost.normalised_residuals))(space.to_normalised(jnp.asarray(theta_true))))
    eig = np.linalg.eigvalsh(2.0 * J.T @ J)
    res = {
        "machine": machine_info(), "data": DATA.name, "quick": args.quick,
        "expected_floor": floor, "realised_floor": realised, "realised_over_expected": realised / floor,
        "lm_from_truth_over_expected_floor": best / floor, "lm_from_truth_over_realised_floor": best / realised,
        "lm_from_truth": {"method": "LeastSquaresFit (Levenberg-Marquardt) from the truth",
                          "iterations": int(lm.n_iterations), "wall_s": lm_s},
        "lowest_cost_found_over_expected_floor": lowest / floor, "lowest_cost_found_over_realised_floor": lowest / realised,
        "alpha_T_typical_deg": float(np.degrees(alpha_typ)), "cd_star": cd_star,
        "paper_settings": summarise(paper, floor, realised, theta_true, alpha_typ),
        "stated_budget": summarise(run, floor, realised, theta_true, alpha_typ),
        "stated_budget_narrow_yaw_rate": dict(summarise(narrow, floor, realised, theta_true, alpha_typ),
                                              r0_half_width_rad_s=YAW_RATE_BOUND),
        "stated_budget_block_tolerance": summarise(tolerant, floor, realised, theta_true, alpha_typ),
        "stated_budget_gradient_averages": summarise(averaged, floor, realised, theta_true, alpha_typ),
        "stated_budget_polished": dict(
            summarise(polished, floor, realised, theta_true, alpha_typ), polish_max_iterations=polished.config.polish_iterations,
            polish_iterations=[int(v) for v in np.asarray(polished.polish.n_iterations)], polish_s=polished.polish_s),
        "stated_budget_seed1": summarise(run_s1, floor, realised, theta_true, alpha_typ),
        "stated_budget_seed1_polished": dict(
            summarise(polished_s1, floor, realised, theta_true, alpha_typ),
            polish_max_iterations=polished_s1.config.polish_iterations,
            polish_iterations=[int(v) for v in np.asarray(polished_s1.polish.n_iterations)], polish_s=polished_s1.polish_s),
        "gauss_newton_hessian_at_truth_eigenvalues": eig.tolist(),
    }

    def row(name, v):
        e, r = v["cost_over_expected_floor"], v["cost_over_realised_floor"]
        c = v["config"]
        gains = f"a={c['a']:g}" if not c["calibrate"] else f"calibrated, target step {c['target_step']:g}"
        gains += f", seed {c['seed']}" if c["seed"] else ""
        gains += f", q={c['gradient_averages']} gradient estimates" if c["gradient_averages"] > 1 else ""
        gains += f", block tolerance {c['block_tolerance']:g}" if c["block_tolerance"] else ""
        extra = f" + Levenberg-Marquardt polish (<= {v['polish_max_iterations']} iterations)" if "polish_s" in v else ""
        return (f"| {name} | {c['n_starts']} x {c['n_iterations']}, {gains}, A={c['A']:g}{extra} | {v['n_outliers']} | "
                f"{e['median']:.3f} ({e['q25']:.3f}..{e['q75']:.3f}, max {e['max']:.3f}) | "
                f"{r['median']:.3f} ({r['q25']:.3f}..{r['q75']:.3f}, max {r['max']:.3f}) | "
                f"{v['fraction_within_10pct_of_expected_floor']:.0%} / {v['fraction_within_10pct_of_realised_floor']:.0%} | "
                f"{v['effective_cd']['error_percent_median']:+.2f} % ({v['effective_cd']['fraction_within_2pct']:.0%}) | "
                f"{v['effective_cd']['std_estimate_over_std_initial']:.3f} | {v['wall_s']:.0f} |")

    lines = [
        "# SPSA estimation quality on the bundled synthetic flight", "",
        f"`{DATA.name}` with its truth; {res['machine']['platform']}, {res['machine']['cpu_count']} CPUs, "
        f"{res['machine']['date']}{' (QUICK)' if args.quick else ''}.", "",
        f"- Expected noise floor E[H(theta_true)] = {floor:.4f}; realised floor H(theta_true) on these data = "
        f"{realised:.4f} = **{realised / floor:.3f} x** the expected floor.",
        f"- Levenberg-Marquardt from the truth ({int(lm.n_iterations)} iterations) stops at {best:.4f} = "
        f"{best / floor:.3f} x the expected floor = {best / realised:.3f} x the realised floor; the lowest cost found "
        f"(that and every polished start) is {lowest:.4f} = **{lowest / floor:.3f} x** the expected floor = "
        f"{lowest / realised:.3f} x the realised floor. Fits below the truth's cost absorb part of the noise.",
        "- Measured against the expected floor the true parameters themselves would be "
        f"{realised / floor - 1:.1%} above it and miss a 10 % target, so the target is measured against the "
        "realised floor H(theta_true).",
        f"- Effective C_d evaluated at the flight's typical alpha_T (median along the true trajectory) = {np.degrees(alpha_typ):.2f} deg "
        f"(C_d* = {cd_star:.4f}).", "",
        "| run | budget | outliers | inlier cost / expected floor: median (quartiles, max) | "
        "inlier cost / realised floor | inliers within 10 % (expected / realised) | effective C_d error (inliers within 2 %) | "
        "STD(C_d,eff) estimate / initial | wall [s] |",
        "|---|---|---|---|---|---|---|---|---|",
        row("paper's settings", res["paper_settings"]),
        row("stated budget", res["stated_budget"]),
        row(f"stated budget, r0 box +-{YAW_RATE_BOUND:g} rad/s (`--yaw-rate-bound {YAW_RATE_BOUND:g}`)",
            res["stated_budget_narrow_yaw_rate"]),
        row(f"stated budget, block tolerance {BLOCK_TOLERANCE:g} (`--block-tolerance {BLOCK_TOLERANCE:g}`)",
            res["stated_budget_block_tolerance"]),
        row(f"stated budget, block tolerance {BLOCK_TOLERANCE:g} and {GRADIENT_AVERAGES} gradient estimates per "
            f"iteration (`--block-tolerance {BLOCK_TOLERANCE:g} --gradient-averages {GRADIENT_AVERAGES}`)",
            res["stated_budget_gradient_averages"]),
        row(f"stated budget, then polished (`--polish {polished.config.polish_iterations}`)", res["stated_budget_polished"]),
        row("stated budget, seed 1 (`--seed 1`)", res["stated_budget_seed1"]),
        row(f"the same, then polished (`--seed 1 --polish {polished_s1.config.polish_iterations}`)",
            res["stated_budget_seed1_polished"]),
        "",
        f"- Wall time of the polish alone: {polished.polish_s:.0f} s (included above); Levenberg-Marquardt iterations "
        f"per start: median {np.median(res['stated_budget_polished']['polish_iterations']):.0f}, "
        f"max {max(res['stated_budget_polished']['polish_iterations'])}; seed 1: {polished_s1.polish_s:.0f} s, "
        f"median {np.median(res['stated_budget_seed1_polished']['polish_iterations']):.0f}, "
        f"max {max(res['stated_budget_seed1_polished']['polish_iterations'])}.",
        f"- Gauss-Newton Hessian 2 J'J of the cost at the truth, normalised units: eigenvalues {eig.min():.2g} .. "
        f"{eig.max():.3g} (condition number {eig.max() / eig.min():.2g}); {int(np.sum(eig > 0.1))} of {eig.size} "
        "above 0.1. A first-order method with one gain for every direction must keep its steps stable along "
        "the stiffest one, so it moves slowly along the weak ones that still matter at the 10 % level.", "",
        "STD of the estimates over the STD of the initial guesses (inliers), stated budget: " +
        ", ".join(f"{n} {v:.2f}" for n, v in res["stated_budget"]["std_ratio_estimate_over_initial"].items()) + ".",
        "",
        "The same after the polish: " +
        ", ".join(f"{n} {v:.2f}" for n, v in res["stated_budget_polished"]["std_ratio_estimate_over_initial"].items()) + ".",
    ]
    md = "\n".join(lines) + "\n"
    write_results(args.out, "study_quality", res, md, args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
