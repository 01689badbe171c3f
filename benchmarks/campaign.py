"""A campaign of drops fitted jointly (issue 20, item 4): identifiability and scaling.

(A) **What the joint fit buys.** ``--flights`` synthetic drops (default 16) of ``--duration``
seconds (default 60, 1 Hz), each with its own wind (seed) and its own release attitude and body
rates (uniform inside the paper's initial-state boxes), share the true model factors of the
bundled synthetic flight. They are fitted (1) jointly (:func:`parasim_jax.fit_campaign`: seven
shared factors, 12 initial states per flight) and (2) one flight at a time (a one-flight
campaign: the same Levenberg-Marquardt and the same standard-error formula, which
``tests/test_campaign.py`` checks against :func:`parasim_jax.parameter_uncertainty`). Both
start from the truth, so that the table measures identifiability and not the search: the
standard errors of the shared factors (Gauss-Newton, scaled by the reduced chi-squared), each
estimate's error in units of its SE, and the ratio single / joint against ``sqrt(F)``.

(B) **Scaling.** Campaigns of 8, 16, 32 and 64 such drops (``--sizes``): the compile time of the
Jacobian program and the steady time of one Levenberg-Marquardt iteration (Jacobian pieces +
one trial step), median of 7, on all local devices; the time per flight and per iteration
should be flat (cost linear in the number of flights).

The largest campaign is then fitted from the nominal start and from three random starts of
the shared factors, 60 iterations each, and from the truth: the search, not only the
identifiability.

Writes ``results/campaign.{json,md}``. About 5 min on the 2-core development machine.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from _common import RESULTS_DIR, machine_info, write_results

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import parasim_jax as ps  # noqa: E402
from parasim_jax.estimate._campaign import (  # noqa: E402
    _MeshHolder, _mesh, _pieces_program, _place, _replicated, _trial_program,
)


def truth_start(camp, truths):
    th = np.array([float(truths[0]["params"][n]) for n in camp.shared.names])
    nf = camp.n_flights
    lo, hi = np.asarray(camp.local_lower)[:nf], np.asarray(camp.local_upper)[:nf]
    y0 = np.stack([np.asarray(ps.true_y0(t), dtype=float) for t in truths])
    return th, np.asarray(camp.shared.to_normalised(th)), (y0 - lo) / (hi - lo)


def identifiability(n: int, duration: float, iterations: int) -> dict:
    pairs = ps.make_synthetic_campaign(n, duration, seed=11)
    flights, truths = [d for d, _ in pairs], [t for _, t in pairs]
    camp = ps.make_campaign(flights)
    th, z_s, z_l = truth_start(camp, truths)
    t0 = time.perf_counter()
    joint = ps.fit_campaign(camp, z_s, z_l, max_iterations=iterations, progress=False)
    t_joint = time.perf_counter() - t0
    singles = []
    t0 = time.perf_counter()
    for i, fl in enumerate(flights):
        singles.append(ps.fit_campaign(ps.make_campaign([fl]), z_s, z_l[i:i + 1], max_iterations=iterations,
                                       progress=False))
    t_single = time.perf_counter() - t0
    se_single = np.array([s.se_shared for s in singles])
    span = camp.shared.span
    rows = []
    for j, name in enumerate(camp.shared.names):
        rows.append({
            "parameter": name, "truth": th[j], "joint": joint.theta_shared[j], "joint_se": joint.se_shared[j],
            "joint_error_in_se": (joint.theta_shared[j] - th[j]) / joint.se_shared[j],
            "single_se_median": float(np.median(se_single[:, j])), "single_se_min": float(se_single[:, j].min()),
            "single_se_max": float(se_single[:, j].max()),
            "single_error_in_se_median": float(np.median(np.abs(
                (np.array([s.theta_shared[j] for s in singles]) - th[j]) / se_single[:, j]))),
            "ratio_single_over_joint": float(np.median(se_single[:, j]) / joint.se_shared[j]),
            "joint_se_over_span": joint.se_shared[j] / span[j],
            "single_se_over_span": float(np.median(se_single[:, j]) / span[j]),
        })
    return {
        "flights": n, "duration_s": duration, "iterations": iterations, "rows": rows,
        "joint": {"reduced_chi2": joint.reduced_chi2, "iterations": joint.iterations, "message": joint.message,
                  "seconds": t_joint, "cost": joint.cost, "at_bound": list(joint.at_bound)},
        "single": {"reduced_chi2_median": float(np.median([s.reduced_chi2 for s in singles])),
                   "seconds_total": t_single, "at_bound": sorted({b for s in singles for b in s.at_bound})},
    }


def scaling(sizes, duration: float) -> list[dict]:
    sizes = list(sizes)
    out = []
    mesh = _mesh(None)
    holder = _MeshHolder(mesh)
    for n in sizes:
        pairs = ps.make_synthetic_campaign(n, duration, seed=11)
        camp = ps.make_campaign([d for d, _ in pairs])
        _, z_s, z_l = truth_start(camp, [t for _, t in pairs])
        z_l = np.concatenate([z_l, np.repeat(z_l[-1:], camp.real.shape[0] - n, axis=0)])
        placed = _place(camp, mesh)
        zs = _replicated(mesh, z_s)
        zl = jax.device_put(jnp.asarray(z_l), jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("flight")))
        lam = _replicated(mesh, 1e-3)
        t0 = time.perf_counter()
        pieces = jax.block_until_ready(_pieces_program(placed, holder, zs, zl))
        first_pieces = time.perf_counter() - t0
        _, _, A, B, C, gs, gl = pieces
        t0 = time.perf_counter()
        jax.block_until_ready(_trial_program(placed, holder, A, B, C, gs, gl, lam, zs, zl))
        first_trial = time.perf_counter() - t0
        steady = []
        for _ in range(7):
            t0 = time.perf_counter()
            _, _, A, B, C, gs, gl = jax.block_until_ready(_pieces_program(placed, holder, zs, zl))
            jax.block_until_ready(_trial_program(placed, holder, A, B, C, gs, gl, lam, zs, zl))
            steady.append(time.perf_counter() - t0)
        it = float(np.median(steady))
        out.append({"flights": n, "first_call_pieces_s": first_pieces, "first_call_trial_s": first_trial,
                    "iteration_s": it, "iteration_ms_per_flight": 1e3 * it / n})
        if n == max(sizes):
            t0 = time.perf_counter()
            fit = ps.fit_campaign(camp, max_iterations=60, progress=False)  # from the nominal start
            th = np.array([float(pairs[0][1]["params"][nm]) for nm in camp.shared.names])
            t1 = time.perf_counter()
            ref = ps.fit_campaign(camp, z_s, z_l[:n], max_iterations=60, progress=False)  # from the truth
            rng = np.random.default_rng(3)
            randoms = []
            for _ in range(3):  # random shared starts, uniform in the middle 60 % of the box
                t2 = time.perf_counter()
                rf = ps.fit_campaign(camp, 0.2 + 0.6 * rng.random(len(camp.shared)), max_iterations=60,
                                     progress=False)
                randoms.append({"seconds": time.perf_counter() - t2, "cost": rf.cost, "at_bound": list(rf.at_bound),
                                "estimate": rf.theta_shared.tolist()})
            out[-1]["random_starts"] = randoms
            out[-1]["fit_from_truth"] = {
                "seconds": time.perf_counter() - t1, "cost": ref.cost, "reduced_chi2": ref.reduced_chi2,
                "estimate": ref.theta_shared.tolist(), "se": ref.se_shared.tolist(),
                "error_in_se": ((ref.theta_shared - th) / ref.se_shared).tolist(), "at_bound": list(ref.at_bound),
                "iterations": ref.iterations, "message": ref.message}
            out[-1]["search_from_nominal"] = {
                "seconds": time.perf_counter() - t0, "iterations": fit.iterations, "message": fit.message,
                "reduced_chi2": fit.reduced_chi2, "cost": fit.cost, "estimate": fit.theta_shared.tolist(), "se": fit.se_shared.tolist(),
                "truth": th.tolist(), "error_in_se": ((fit.theta_shared - th) / fit.se_shared).tolist(),
                "at_bound": list(fit.at_bound)}
        print(f"  {n} flights: one iteration {it:.3f} s ({1e3 * it / n:.1f} ms per flight)", flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flights", type=int, default=16)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--sizes", default="8,16,32,64")
    ap.add_argument("--quick", action="store_true", help="4 flights of 20 s, sizes 2,4")
    a = ap.parse_args(argv)
    if a.quick:
        a.flights, a.duration, a.iterations, a.sizes = 4, 20.0, 10, "2,4"
    sizes = [int(s) for s in a.sizes.split(",")]
    t0 = time.perf_counter()
    ident = identifiability(a.flights, a.duration, a.iterations)
    scale = scaling(sizes, a.duration)
    per = np.array([s["iteration_ms_per_flight"] for s in scale])
    res = {"machine": machine_info(), "devices": len(jax.devices()), "identifiability": ident, "scaling": scale,
           "per_flight_ms_spread": float(per.max() / per.min()), "seconds": time.perf_counter() - t0}

    F = ident["flights"]
    md = ["# A campaign of drops fitted jointly (`benchmarks/campaign.py`)", "",
          f"Machine: {res['machine']['platform']}, {res['machine']['cpu_count']} CPUs, {res['devices']} JAX devices; "
          f"commit `{res['machine']['git_commit'][:7]}`, {res['machine']['date']}.", "",
          f"## What the joint fit buys: {F} drops of {ident['duration_s']:g} s, fitted from the truth", "",
          f"Joint: 7 shared factors + {F} x 12 initial states, reduced chi-squared "
          f"{ident['joint']['reduced_chi2']:.3f}, {ident['joint']['iterations']} iterations "
          f"({ident['joint']['message']}), {ident['joint']['seconds']:.1f} s. Single flights: median reduced "
          f"chi-squared {ident['single']['reduced_chi2_median']:.3f}, {F} fits in {ident['single']['seconds_total']:.1f} s. "
          f"On a bound: joint {ident['joint']['at_bound'] or 'none'}, single {ident['single']['at_bound'] or 'none'}.", "",
          "| parameter | truth | joint estimate | joint SE | joint error / SE | single-flight SE, median (min-max) "
          "| single / joint | SE / box, joint | SE / box, single |",
          "|---|---|---|---|---|---|---|---|---|"]
    for r in ident["rows"]:
        md.append(f"| {r['parameter']} | {r['truth']:.4g} | {r['joint']:.4g} | {r['joint_se']:.3g} | "
                  f"{r['joint_error_in_se']:+.2f} | {r['single_se_median']:.3g} ({r['single_se_min']:.3g}-"
                  f"{r['single_se_max']:.3g}) | {r['ratio_single_over_joint']:.2f} | {r['joint_se_over_span']:.3f} | "
                  f"{r['single_se_over_span']:.3f} |")
    md += ["", f"sqrt({F}) = {np.sqrt(F):.2f}: the ratio a joint fit of identical information would give.", "",
           "## Scaling: one Levenberg-Marquardt iteration (Jacobian pieces + one trial step), steady", "",
           "| flights | first call, pieces [s] (compile, unless compiled earlier in the run) | first call, trial [s] | one iteration [s] | per flight [ms] |",
           "|---|---|---|---|---|"]
    for s in scale:
        md.append(f"| {s['flights']} | {s['first_call_pieces_s']:.1f} | {s['first_call_trial_s']:.1f} | "
                  f"{s['iteration_s']:.3f} | {s['iteration_ms_per_flight']:.1f} |")
    big = scale[-1].get("search_from_nominal")
    ref = scale[-1].get("fit_from_truth")
    if big:
        md += ["", f"The {scale[-1]['flights']}-drop campaign fitted from the nominal start (shared factors at their "
               "nominal, clipped into the box; initial states at the first samples): "
               f"{big['iterations']} iterations in {big['seconds']:.1f} s ({big['message']}), reduced chi-squared "
               f"{big['reduced_chi2']:.3f}; on a bound: {big['at_bound'] or 'none'}. The same campaign fitted from the "
               f"truth: {ref['iterations']} iterations in {ref['seconds']:.1f} s ({ref['message']}), cost "
               f"{ref['cost']:.1f} against {big['cost']:.1f} from the nominal start (chi-squared difference "
               f"{big['cost'] - ref['cost']:+.1f}); on a bound: {ref['at_bound'] or 'none'}.", "",
               "Three random shared starts (uniform in the middle 60 % of each box, 60 iterations each) ended at "
               + ", ".join(f"{r['cost'] - ref['cost']:+.1f}" for r in scale[-1]["random_starts"])
               + " in chi-squared from the truth-start fit, on a bound: "
               + "; ".join(", ".join(r["at_bound"]) or "none" for r in scale[-1]["random_starts"]) + ".", "",
               "| parameter | truth | from nominal | SE | error / SE | from the truth | SE | error / SE |",
               "|---|---|---|---|---|---|---|---|"]
        for nm, t, e, se, z, e2, se2, z2 in zip(ident["rows"], big["truth"], big["estimate"], big["se"],
                                                big["error_in_se"], ref["estimate"], ref["se"], ref["error_in_se"]):
            md.append(f"| {nm['parameter']} | {t:.4g} | {e:.4g} | {se:.3g} | {z:+.2f} | {e2:.4g} | {se2:.3g} | {z2:+.2f} |")
    md += ["", f"Per-flight time, largest over smallest: {res['per_flight_ms_spread']:.2f} (1 = exactly linear).",
           f"Whole benchmark: {res['seconds']:.0f} s.", ""]
    write_results(RESULTS_DIR, "campaign", res, "\n".join(md), quick=a.quick)


if __name__ == "__main__":
    main()
