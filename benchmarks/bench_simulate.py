"""Benchmark of parasim_jax.simulate against scipy's solve_ivp on the same vector field.

The scenario: a 120 s G-12 descent from 1000 m, y0 = [0,0,8, 0,0,0, 0,0.05,0, 0,0,-1000],
in a slowly varying time-table wind of a few m/s, outputs at 10 Hz (1201 samples),
Tsit5 with rtol = atol = 1e-6 (simulate's defaults).

Measured:
  1. one trajectory: compile time (first call minus the steady run) and the steady run time
     (median of the repeats, each with jax.block_until_ready);
  2. a batch of 40 through jax.jit(jax.vmap(simulate)), two variants:
     (a) nominal parameters, perturbed initial states (u0, v0 +-0.5 m/s; phi0, theta0 +-0.05 rad);
     (b) theta_1..7 uniform in the paper's bounds [0.4,1],[0,1.5],[0.5,2],[0,3]x4 (fixed seed);
     with the max / median solver num_steps of each batch;
  3. the baseline: scipy.integrate.solve_ivp, RK45, same rtol/atol, t_eval = ts, on the SAME
     vector field (ps.vector_field jax.jit-ted for fixed parameters, wrapped to take and return
     numpy float64); the batch figure for scipy is EXTRAPOLATED as 40 x the single run.
     The scipy and diffrax trajectories are compared (max abs position difference [m]), and
     both against a tight-tolerance (rtol = atol = 1e-10) diffrax reference.

Targets (stated here, checked and printed, never adjusted): a batch of 40 runs in <= 50 ms
after compilation; compilation takes <= 20 s.

Run:  python benchmarks/bench_simulate.py            (full; writes benchmarks/results/simulate.{json,md})
      python benchmarks/bench_simulate.py --quick    (smoke run: fewer repeats, writes *_quick.*)
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    NOMINAL_THETA, RESULTS_DIR, T_END, Y0, machine_info, output_times, perturbed_initial_states,
    random_thetas, reference_wind, repeat_timing, timed, write_json,
)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import parasim_jax as ps  # noqa: E402

TARGET_BATCH_MS = 50.0
TARGET_COMPILE_S = 20.0
BATCH = 40
RTOL = ATOL = 1e-6


def _ms(x: float) -> float:
    return 1e3 * x


def _summary(first: float, steady: list[float]) -> dict:
    med = statistics.median(steady)
    return {
        "first_call_ms": _ms(first),
        "compile_ms": _ms(first - med),
        "steady_median_ms": _ms(med),
        "steady_min_ms": _ms(min(steady)),
        "steady_max_ms": _ms(max(steady)),
        "repeats": len(steady),
    }


def bench_diffrax(system, wind, ts, repeats: int) -> dict:
    y0 = jnp.asarray(Y0)
    out = {}

    # 1. one trajectory (simulate is eqx.filter_jit-compiled; the first call compiles).
    first, steady, traj = repeat_timing(lambda: ps.simulate(system, y0, ts, wind=wind, rtol=RTOL, atol=ATOL), repeats=repeats)
    out["single"] = _summary(first, steady) | {
        "num_steps": int(traj.num_steps), "status": int(traj.status), "batch": 1,
    }

    # 2a. nominal parameters, perturbed initial states.
    y0s = jnp.asarray(perturbed_initial_states(BATCH))
    batch_ic = jax.jit(jax.vmap(lambda y: ps.simulate(system, y, ts, wind=wind, rtol=RTOL, atol=ATOL)))
    first, steady, tr_a = repeat_timing(batch_ic, y0s, repeats=repeats)
    out["batch_a_initial_conditions"] = _summary(first, steady) | _steps(tr_a)

    # 2b. random parameters in the paper's bounds.
    thetas = jnp.asarray(random_thetas(BATCH))
    batch_th = jax.jit(jax.vmap(
        lambda th: ps.simulate(system, y0, ts, params=ps.ModelParams.from_array(th), wind=wind, rtol=RTOL, atol=ATOL)
    ))
    first, steady, tr_b = repeat_timing(batch_th, thetas, repeats=repeats)
    out["batch_b_parameters"] = _summary(first, steady) | _steps(tr_b)

    # 3. the same two batches split over all local devices (one XLA host device per core).
    n_dev = len(jax.local_devices())
    batch_ic_dev = jax.jit(ps.batch_vmap(lambda y: ps.simulate(system, y, ts, wind=wind, rtol=RTOL, atol=ATOL)))
    first, steady, tr = repeat_timing(batch_ic_dev, y0s, repeats=repeats)
    out["batch_a_initial_conditions_devices"] = _summary(first, steady) | _steps(tr) | {"devices": n_dev}
    batch_th_dev = jax.jit(ps.batch_vmap(
        lambda th: ps.simulate(system, y0, ts, params=ps.ModelParams.from_array(th), wind=wind, rtol=RTOL, atol=ATOL)
    ))
    first, steady, tr = repeat_timing(batch_th_dev, thetas, repeats=repeats)
    out["batch_b_parameters_devices"] = _summary(first, steady) | _steps(tr) | {"devices": n_dev}
    return out, traj


def _steps(tr) -> dict:
    n = np.asarray(tr.num_steps)
    s = np.asarray(tr.status)
    return {
        "batch": int(n.size),
        "num_steps_max": int(n.max()),
        "num_steps_median": float(np.median(n)),
        "num_steps_min": int(n.min()),
        "num_steps_sum": int(n.sum()),
        "lane_utilisation": float(n.sum() / (n.size * n.max())),  # vmap runs every lane for max(num_steps)
        "n_success": int((s == 0).sum()),
        "status_codes": sorted({int(v) for v in s}),
    }


def bench_scipy(system, wind, ts, repeats: int) -> tuple[dict, object]:
    from scipy.integrate import solve_ivp

    params = ps.ModelParams.from_array(jnp.asarray(NOMINAL_THETA))
    atmosphere = ps.ISA()
    vf = jax.jit(lambda t, y: ps.vector_field(t, y, system, params, wind, atmosphere))

    def fun(t, y):
        return np.asarray(vf(np.float64(t), np.asarray(y, dtype=np.float64)), dtype=np.float64)

    jit_s, _ = timed(lambda: vf(np.float64(0.0), Y0))  # compile the vector field outside the timing
    ts_np = np.asarray(ts)

    def run():
        return solve_ivp(fun, (0.0, T_END), Y0, method="RK45", rtol=RTOL, atol=ATOL, t_eval=ts_np)

    times, sol = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        sol = run()
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    for _ in range(1000):
        fun(1.0, Y0)
    per_eval = (time.perf_counter() - t0) / 1000
    med = statistics.median(times)
    res = {
        "vector_field_jit_compile_ms": _ms(jit_s),
        "steady_median_ms": _ms(med),
        "steady_min_ms": _ms(min(times)),
        "steady_max_ms": _ms(max(times)),
        "repeats": repeats,
        "nfev": int(sol.nfev),
        "success": bool(sol.success),
        "message": str(sol.message),
        "vector_field_call_us": 1e6 * per_eval,
        "batch40_extrapolated_ms": _ms(BATCH * med),
        "batch40_note": "EXTRAPOLATED: 40 x the single-trajectory median (no batch run of scipy)",
    }
    return res, sol


def accuracy(system, wind, ts, traj, sol) -> dict:
    ref = ps.simulate(system, jnp.asarray(Y0), ts, wind=wind, rtol=1e-10, atol=1e-10, max_steps=200_000)
    pos_dx = np.asarray(traj.states[:, 9:12])
    pos_sp = np.asarray(sol.y.T[:, 9:12])
    pos_ref = np.asarray(ref.states[:, 9:12])
    return {
        "max_abs_position_diff_scipy_vs_diffrax_m": float(np.abs(pos_sp - pos_dx).max()),
        "max_abs_position_err_diffrax_vs_ref_m": float(np.abs(pos_dx - pos_ref).max()),
        "max_abs_position_err_scipy_vs_ref_m": float(np.abs(pos_sp - pos_ref).max()),
        "max_abs_state_diff_scipy_vs_diffrax": float(np.abs(sol.y.T - np.asarray(traj.states)).max()),
        "final_position_diffrax_m": np.asarray(traj.states[-1, 9:12]).tolist(),
        "reference": "diffrax Tsit5 rtol=atol=1e-10",
        "reference_num_steps": int(ref.num_steps),
    }


def table(res: dict) -> list[list[str]]:
    d, s = res["diffrax"], res["scipy"]
    sp1, sp40 = s["steady_median_ms"], s["batch40_extrapolated_ms"]
    rows = [["case", "compile [ms]", "run median [ms]", "run min [ms]", "steps max / median", "speed-up vs scipy"]]

    def row(name, r, base):
        steps = (f"{r['num_steps']}" if "num_steps" in r else f"{r['num_steps_max']} / {r['num_steps_median']:g}")
        rows.append([name, f"{r['compile_ms']:.0f}", f"{r['steady_median_ms']:.1f}", f"{r['steady_min_ms']:.1f}",
                     steps, f"{base / r['steady_median_ms']:.1f}x"])

    row("diffrax, 1 trajectory", d["single"], sp1)
    row("diffrax, batch 40 (a) perturbed ICs", d["batch_a_initial_conditions"], sp40)
    row("diffrax, batch 40 (b) random theta", d["batch_b_parameters"], sp40)
    nd = d["batch_a_initial_conditions_devices"]["devices"]
    row(f"diffrax, batch 40 (a), batch_vmap over {nd} devices", d["batch_a_initial_conditions_devices"], sp40)
    row(f"diffrax, batch 40 (b), batch_vmap over {nd} devices", d["batch_b_parameters_devices"], sp40)
    rows.append(["scipy RK45, 1 trajectory", "-", f"{sp1:.1f}", f"{s['steady_min_ms']:.1f}", f"nfev {s['nfev']}", "1.0x"])
    rows.append(["scipy RK45, 40 (extrapolated 40 x 1)", "-", f"{sp40:.1f}", "-", "-", "1.0x"])
    return rows


def targets(res: dict) -> dict:
    d = res["diffrax"]
    out = {}
    for key in ("batch_a_initial_conditions", "batch_b_parameters",
                "batch_a_initial_conditions_devices", "batch_b_parameters_devices"):
        t = d[key]["steady_median_ms"]
        out[f"{key}_run_le_{TARGET_BATCH_MS:g}ms"] = {"value_ms": t, "met": bool(t <= TARGET_BATCH_MS)}
    for key in ("single", "batch_a_initial_conditions", "batch_b_parameters"):
        c = d[key]["compile_ms"] / 1e3
        out[f"{key}_compile_le_{TARGET_COMPILE_S:g}s"] = {"value_s": c, "met": bool(c <= TARGET_COMPILE_S)}
    return out


def to_markdown(res: dict, rows: list[list[str]]) -> str:
    m, a, s = res["machine"], res["accuracy"], res["scipy"]
    lines = [
        "# simulate benchmark", "",
        f"{res['scenario']}", "",
        f"Machine: {m['platform']}, {m['cpu_count']} CPUs, backend {m['jax_backend']}, "
        f"load average at start {m['load_average_1_5_15']}; jax {m['jax']}, diffrax {m['diffrax']}, "
        f"scipy {m['scipy']}; {m['date']}{' (QUICK run)' if res['quick'] else ''}.", "",
        "| " + " | ".join(rows[0]) + " |",
        "|" + "|".join("---" for _ in rows[0]) + "|",
        *["| " + " | ".join(r) + " |" for r in rows[1:]], "",
        "Compile = first call minus the steady median. The scipy batch figure is extrapolated (40 x one run); "
        "speed-up = scipy time / diffrax time (single vs single, batch vs 40 x single).", "",
        f"- scipy RK45: nfev = {s['nfev']}, one vector-field call through the numpy wrapper = "
        f"{s['vector_field_call_us']:.1f} us.",
        f"- max |position difference| scipy vs diffrax: {a['max_abs_position_diff_scipy_vs_diffrax_m']:.3g} m "
        f"(diffrax vs 1e-10 reference {a['max_abs_position_err_diffrax_vs_ref_m']:.3g} m, "
        f"scipy vs reference {a['max_abs_position_err_scipy_vs_ref_m']:.3g} m).", "",
        "Targets:", "",
    ]
    for k, v in res["targets"].items():
        val = f"{v['value_ms']:.1f} ms" if "value_ms" in v else f"{v['value_s']:.2f} s"
        lines.append(f"- {k}: {val} -> {'MET' if v['met'] else 'NOT MET'}")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 repeats, results written to *_quick.{json,md}")
    ap.add_argument("--repeats", type=int, default=None, help="steady repeats (default 9, quick 2)")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR, help="results folder")
    args = ap.parse_args(argv)
    repeats = args.repeats or (2 if args.quick else 9)
    scipy_repeats = 1 if args.quick else 5

    system, wind, ts = ps.G12(), reference_wind(), output_times()
    res = {
        "scenario": (f"G-12, 120 s descent from 1000 m, y0 = {Y0.tolist()}, time-table wind (13 knots, "
                     f"~3 m/s N, ~1.5 m/s E), {ts.shape[0]} outputs (10 Hz), Tsit5 / RK45 rtol = atol = {RTOL:g}, "
                     f"batch {BATCH}"),
        "quick": bool(args.quick),
        "machine": machine_info(),
    }
    print(f"parasim_jax simulate benchmark ({'quick' if args.quick else 'full'}), {os.cpu_count()} CPUs, "
          f"backend {jax.default_backend()}, load {res['machine']['load_average_1_5_15']}", flush=True)

    res["diffrax"], traj = bench_diffrax(system, wind, ts, repeats)
    res["scipy"], sol = bench_scipy(system, wind, ts, scipy_repeats)
    res["accuracy"] = accuracy(system, wind, ts, traj, sol)
    res["targets"] = targets(res)
    res["machine"]["load_average_at_end"] = list(os.getloadavg())

    rows = table(res)
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    print()
    for j, r in enumerate(rows):
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))
        if j == 0:
            print("  ".join("-" * w for w in widths))
    print("(scipy 40-batch row is extrapolated as 40 x the single run; speed-up = scipy time / diffrax time)")
    a = res["accuracy"]
    print(f"\nscipy RK45 nfev = {res['scipy']['nfev']} (success {res['scipy']['success']})")
    print(f"max |position difference| scipy vs diffrax = {a['max_abs_position_diff_scipy_vs_diffrax_m']:.3g} m "
          f"(vs 1e-10 reference: diffrax {a['max_abs_position_err_diffrax_vs_ref_m']:.3g} m, "
          f"scipy {a['max_abs_position_err_scipy_vs_ref_m']:.3g} m)")
    for name in ("batch_a_initial_conditions", "batch_b_parameters"):
        b = res["diffrax"][name]
        print(f"{name}: {b['n_success']}/{b['batch']} succeeded, steps max {b['num_steps_max']} "
              f"median {b['num_steps_median']:g}, lane utilisation {b['lane_utilisation']:.2f}")
    print("\nTargets:")
    for k, v in res["targets"].items():
        val = f"{v['value_ms']:.1f} ms" if "value_ms" in v else f"{v['value_s']:.2f} s"
        print(f"  {k}: {val} -> {'MET' if v['met'] else 'NOT MET'}")

    stem = "simulate_quick" if args.quick else "simulate"
    write_json(args.out / f"{stem}.json", res)
    (args.out / f"{stem}.md").write_text(to_markdown(res, rows))
    print(f"\nwrote {args.out / (stem + '.json')} and {args.out / (stem + '.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
