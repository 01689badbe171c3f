"""Why the random-parameter batch (variant b of bench_simulate.py) takes many more solver steps.

Measured (same scenario, wind, seed and batch as bench_simulate.py):
  1. num_steps per member of batch (b) and its correlation with each theta_i and with the
     mass-matrix margin (parasim_jax.mass_matrix_margin at the initial density);
  2. stability or accuracy: steps (accepted / rejected) of the worst and the nominal member at
     rtol = atol = 1e-4, 1e-6, 1e-8; eigenvalues of the Jacobian (jax.jacfwd of ps.vector_field)
     at the near-steady state reached at t = 120 s; the largest Tsit5 step that those
     eigenvalues allow (|R(h lambda)| <= 1, R computed from one Tsit5 step on y' = lambda y)
     against the mean step the controller actually took;
  3. the cost of saving at the 1201 output times: a direct diffrax.diffeqsolve on
     ps.vector_field with SaveAt(ts=ts) against SaveAt(ts=ts[::10]) and SaveAt(t1=True),
     for one trajectory and both batches of 40;
  4. two remedies for batch (b): splitting it into two batches of 20 sorted by the margin, and
     other diffrax solvers (Dopri5, Dopri8, Kvaerno5) on the worst member and on the batch.

Timings are the median and the minimum of the repeats (the minimum is the more robust figure
on a shared machine). Run:  python benchmarks/investigate_steps.py [--quick]
Writes benchmarks/results/steps.json and steps.md (steps_quick.* with --quick).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    NOMINAL_THETA, RESULTS_DIR, T_END, Y0, machine_info, output_times, perturbed_initial_states,
    random_thetas, reference_wind, repeat_timing, write_json,
)

import diffrax  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import parasim_jax as ps  # noqa: E402

BATCH = 40


def _t(fn, *args, repeats):
    first, steady, out = repeat_timing(fn, *args, repeats=repeats)
    return {"median_ms": 1e3 * statistics.median(steady), "min_ms": 1e3 * min(steady)}, out


def direct_solver(system, wind, saveat, solver=None, rtol=1e-6, atol=1e-6, max_steps=8192):
    """jit(vmap) of a plain diffeqsolve of ps.vector_field over (y0, theta)."""
    solver = solver or diffrax.Tsit5()
    atm = ps.ISA()

    def one(y0, theta):
        p = ps.ModelParams.from_array(theta)
        term = diffrax.ODETerm(lambda t, y, args: ps.vector_field(t, y, system, p, wind, atm))
        sol = diffrax.diffeqsolve(term, solver, 0.0, T_END, None, y0, saveat=saveat,
                                  stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
                                  max_steps=max_steps, throw=False)
        return sol.ys, sol.stats["num_steps"], sol.stats["num_rejected_steps"]

    return jax.jit(jax.vmap(one))


def tsit5_stability_factor(z: np.ndarray) -> np.ndarray:
    """|R(z)| of Tsit5 (one step of y' = z y, y0 = 1, dt = 1), z complex."""
    def step(zr, zi):
        term = diffrax.ODETerm(lambda t, y, args: jnp.stack([zr * y[0] - zi * y[1], zi * y[0] + zr * y[1]]))
        sol = diffrax.diffeqsolve(term, diffrax.Tsit5(), 0.0, 1.0, 1.0, jnp.array([1.0, 0.0]),
                                  stepsize_controller=diffrax.ConstantStepSize())
        return jnp.hypot(sol.ys[-1, 0], sol.ys[-1, 1])
    z = np.asarray(z, dtype=complex).ravel()
    return np.asarray(jax.jit(jax.vmap(step))(jnp.asarray(z.real), jnp.asarray(z.imag)))


def h_stable(eigs: np.ndarray) -> float:
    """Largest h (on a 5 ms grid) with |R(h lambda)| <= 1 for every eigenvalue."""
    lam = eigs[eigs.real < -1e-3]  # decaying modes; neutral ones (|Re| ~ 0: heading, position) need no stability
    hs = np.linspace(0.005, 4.0, 800)
    amp = tsit5_stability_factor(hs[:, None] * lam[None, :]).reshape(hs.size, lam.size)
    ok = np.all(amp <= 1.0 + 1e-12, axis=1)
    return float(hs[np.argmin(ok) - 1]) if not ok.all() else float(hs[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    reps = 2 if args.quick else 9
    system, wind, ts, atm = ps.G12(), reference_wind(), output_times(), ps.ISA()
    y0 = jnp.asarray(Y0)
    res = {"machine": machine_info(), "quick": bool(args.quick)}

    # 1. step count per member and its drivers ------------------------------------------
    thetas = random_thetas(BATCH)
    batch = jax.jit(jax.vmap(lambda th: ps.simulate(system, y0, ts, params=ps.ModelParams.from_array(th), wind=wind)))
    tr = batch(jnp.asarray(thetas))
    steps = np.asarray(tr.num_steps)
    rho0 = float(atm.density(atm.altitude(y0[11])))
    margin = np.array([float(ps.mass_matrix_margin(system, ps.ModelParams.from_array(jnp.asarray(t)), rho0)) for t in thetas])
    corr = {n: float(np.corrcoef(thetas[:, i], np.log(steps))[0, 1]) for i, n in enumerate(ps.ModelParams.NAMES)}
    corr["log_mass_matrix_margin"] = float(np.corrcoef(np.log(margin), np.log(steps))[0, 1])
    rank = lambda x: np.argsort(np.argsort(x))  # noqa: E731
    spearman = {n: float(np.corrcoef(rank(thetas[:, i]), rank(steps))[0, 1]) for i, n in enumerate(ps.ModelParams.NAMES)}
    spearman["mass_matrix_margin"] = float(np.corrcoef(rank(margin), rank(steps))[0, 1])
    def lam_max(th, y):
        p = ps.ModelParams.from_array(th)
        J = jax.jacfwd(lambda yy: ps.vector_field(T_END, yy, system, p, wind, atm))(y)
        return J
    jacs = np.asarray(jax.jit(jax.vmap(lam_max))(jnp.asarray(thetas), tr.states[:, -1]))
    lam = np.array([np.abs(np.linalg.eigvals(J)).max() for J in jacs])
    corr["max_abs_eigenvalue_t120"] = float(np.corrcoef(lam, steps)[0, 1])
    spearman["max_abs_eigenvalue_t120"] = float(np.corrcoef(rank(lam), rank(steps))[0, 1])
    worst = int(np.argmax(steps))
    res["per_member"] = {"theta": thetas.tolist(), "num_steps": steps.tolist(), "mass_matrix_margin": margin.tolist(),
                         "max_abs_eigenvalue_t120": lam.tolist(),
                         "steps_over_stability_minimum": (steps / (T_END * lam / 3.5)).tolist(),
                         "pearson_log_steps": corr, "spearman_steps": spearman, "worst_index": worst,
                         "worst_theta": thetas[worst].tolist()}

    # 2. stability or accuracy ----------------------------------------------------------
    cases = {"nominal": NOMINAL_THETA, "worst": thetas[worst], "best": thetas[int(np.argmin(steps))]}
    res["tolerance_sweep"], res["eigen"] = {}, {}
    for name, th in cases.items():
        sweep = {}
        for tol in (1e-4, 1e-6, 1e-8):
            f = direct_solver(system, wind, diffrax.SaveAt(t1=True), rtol=tol, atol=tol, max_steps=100_000)
            _, n, rej = f(y0[None], jnp.asarray(th)[None])
            sweep[f"{tol:g}"] = {"num_steps": int(n[0]), "rejected": int(rej[0]),
                                 "mean_accepted_dt_s": T_END / (int(n[0]) - int(rej[0]))}
        res["tolerance_sweep"][name] = sweep
        p = ps.ModelParams.from_array(jnp.asarray(th))
        y_end = ps.simulate(system, y0, ts, params=p, wind=wind).states[-1]
        J = np.asarray(jax.jacfwd(lambda y: ps.vector_field(T_END, y, system, p, wind, atm))(y_end))
        ev = np.linalg.eigvals(J)
        ev = ev[np.argsort(-np.abs(ev))]
        hs = h_stable(ev)
        res["eigen"][name] = {
            "theta": np.asarray(th).tolist(),
            "state_t120": np.asarray(y_end).tolist(),
            "eigenvalues_by_magnitude": [[float(e.real), float(e.imag)] for e in ev],
            "max_abs_eigenvalue": float(np.abs(ev).max()),
            "max_real_part": float(ev.real.max()),
            "tsit5_stable_step_s": hs,
            "stability_limited_min_steps": T_END / hs,
            "mass_matrix_margin": float(ps.mass_matrix_margin(system, p, rho0)),
        }

    # 3. cost of saving at the output times -------------------------------------------------
    y0a = jnp.asarray(perturbed_initial_states(BATCH))
    nom = jnp.tile(jnp.asarray(NOMINAL_THETA), (BATCH, 1))
    inputs = {"single": (y0[None], jnp.asarray(NOMINAL_THETA)[None]),
              "batch_a_initial_conditions": (y0a, nom),
              "batch_b_parameters": (jnp.tile(y0, (BATCH, 1)), jnp.asarray(thetas))}
    saves = {"SaveAt(ts=ts) 1201": diffrax.SaveAt(ts=ts), "SaveAt(ts=ts[::10]) 121": diffrax.SaveAt(ts=ts[::10]),
             "SaveAt(t1=True)": diffrax.SaveAt(t1=True)}
    res["saveat"] = {}
    for case, (ys, ths) in inputs.items():
        res["saveat"][case] = {}
        for label, sa in saves.items():
            timing, out = _t(direct_solver(system, wind, sa), ys, ths, repeats=reps)
            res["saveat"][case][label] = timing | {"num_steps_max": int(np.asarray(out[1]).max())}
        timing, out = _t(jax.jit(jax.vmap(lambda y, th: ps.simulate(system, y, ts, params=ps.ModelParams.from_array(th),
                                                                     wind=wind))), ys, ths, repeats=reps)
        res["saveat"][case]["ps.simulate (SaveAt ts, for reference)"] = timing

    # 4. remedies for batch (b) --------------------------------------------------------------
    order = np.argsort(margin)
    f = direct_solver(system, wind, diffrax.SaveAt(ts=ts))
    halves = {}
    for k, idx in (("stiff_half", order[:20]), ("mild_half", order[20:])):
        timing, out = _t(f, jnp.tile(y0, (20, 1)), jnp.asarray(thetas[idx]), repeats=reps)
        halves[k] = timing | {"num_steps_max": int(np.asarray(out[1]).max())}
    whole, _ = _t(f, jnp.tile(y0, (BATCH, 1)), jnp.asarray(thetas), repeats=reps)
    res["bucketing_2x20_by_margin"] = {"halves": halves, "whole_batch": whole,
                                       "sum_of_halves_min_ms": halves["stiff_half"]["min_ms"] + halves["mild_half"]["min_ms"],
                                       "lane_steps_whole": int(BATCH * steps.max()),
                                       "lane_steps_bucketed": int(20 * steps[order[:20]].max() + 20 * steps[order[20:]].max())}
    res["solvers"] = {}
    for name, solver in (("Tsit5", diffrax.Tsit5()), ("Dopri5", diffrax.Dopri5()), ("Dopri8", diffrax.Dopri8()),
                         ("Kvaerno5", diffrax.Kvaerno5())):
        g = direct_solver(system, wind, diffrax.SaveAt(ts=ts), solver=solver)
        tw, ow = _t(g, y0[None], jnp.asarray(thetas[worst])[None], repeats=max(2, reps // 3))
        tb, ob = _t(g, jnp.tile(y0, (BATCH, 1)), jnp.asarray(thetas), repeats=max(2, reps // 3))
        res["solvers"][name] = {"worst_member": tw | {"num_steps": int(ow[1][0])},
                                "batch_b": tb | {"num_steps_max": int(np.asarray(ob[1]).max()),
                                                 "num_steps_median": float(np.median(np.asarray(ob[1])))}}
    res["machine"]["load_average_at_end"] = list(__import__("os").getloadavg())

    stem = "steps_quick" if args.quick else "steps"
    write_json(RESULTS_DIR / f"{stem}.json", res)
    md = to_markdown(res)
    (RESULTS_DIR / f"{stem}.md").write_text(md)
    print(md)
    return 0


def to_markdown(res: dict) -> str:
    pm, L = res["per_member"], []
    L += ["# Solver steps of the random-parameter batch", "",
          f"Machine: {res['machine']['platform']}, {res['machine']['cpu_count']} CPUs, load "
          f"{res['machine']['load_average_1_5_15']} -> {res['machine']['load_average_at_end']}, {res['machine']['date']}.", "",
          f"num_steps of batch (b): max {max(pm['num_steps'])}, median {np.median(pm['num_steps']):g}, "
          f"min {min(pm['num_steps'])}.", "",
          "| driver | Pearson r with log(steps) (eigenvalue: with steps) | Spearman rho with steps |", "|---|---|---|"]
    for k in pm["pearson_log_steps"]:
        sk = "mass_matrix_margin" if k == "log_mass_matrix_margin" else k
        L.append(f"| {k} | {pm['pearson_log_steps'][k]:+.2f} | {pm['spearman_steps'][sk]:+.2f} |")
    L += ["", "| member | rtol=atol | steps | rejected | mean accepted dt [s] |", "|---|---|---|---|---|"]
    for name, sw in res["tolerance_sweep"].items():
        for tol, v in sw.items():
            L.append(f"| {name} | {tol} | {v['num_steps']} | {v['rejected']} | {v['mean_accepted_dt_s']:.3f} |")
    L += ["", "| member | margin | max abs eigenvalue [1/s] | 3 largest eigenvalues | max real part | Tsit5 stable h [s] | min steps for stability |",
          "|---|---|---|---|---|---|---|"]
    for name, e in res["eigen"].items():
        ev = ", ".join(f"{re:.2f}{im:+.2f}j" for re, im in e["eigenvalues_by_magnitude"][:3])
        L.append(f"| {name} | {e['mass_matrix_margin']:.3f} | {e['max_abs_eigenvalue']:.2f} | {ev} | "
                 f"{e['max_real_part']:+.1e} | {e['tsit5_stable_step_s']:.3f} | {e['stability_limited_min_steps']:.0f} |")
    L += ["", "Saving cost (direct diffeqsolve of ps.vector_field, Tsit5, rtol=atol=1e-6), median / min [ms]:", "",
          "| case | " + " | ".join(next(iter(res["saveat"].values())).keys()) + " |",
          "|---|" + "---|" * len(next(iter(res["saveat"].values()))), ]
    for case, d in res["saveat"].items():
        L.append(f"| {case} | " + " | ".join(f"{v['median_ms']:.1f} / {v['min_ms']:.1f}" for v in d.values()) + " |")
    b = res["bucketing_2x20_by_margin"]
    L += ["", f"Batch (b) as 2 x 20 sorted by margin: stiff half {b['halves']['stiff_half']['min_ms']:.1f} ms "
          f"(max steps {b['halves']['stiff_half']['num_steps_max']}), mild half {b['halves']['mild_half']['min_ms']:.1f} ms "
          f"(max steps {b['halves']['mild_half']['num_steps_max']}), sum {b['sum_of_halves_min_ms']:.1f} ms vs whole "
          f"{b['whole_batch']['min_ms']:.1f} ms (min times); lane-steps {b['lane_steps_bucketed']} vs {b['lane_steps_whole']}.",
          "", "| solver | worst member ms (median / min) | steps | batch (b) ms (median / min) | steps max / median |",
          "|---|---|---|---|---|"]
    for name, s in res["solvers"].items():
        w, bb = s["worst_member"], s["batch_b"]
        L.append(f"| {name} | {w['median_ms']:.1f} / {w['min_ms']:.1f} | {w['num_steps']} | {bb['median_ms']:.1f} / "
                 f"{bb['min_ms']:.1f} | {bb['num_steps_max']} / {bb['num_steps_median']:g} |")
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
