"""SPSA with thousands of starts (issue 20, item 4): does the cost grow linearly?

The paper's study runs 40 starts; a study on a GPU, or a careful search on a CPU, runs
thousands. This times :func:`parasim_jax.multistart` (the paper's SPSA, ``--iterations``
iterations, one compiled chunk) for ``--starts`` = 256, 512, ..., 4096 starts on one synthetic
flight of ``--duration`` s (1 Hz, the paper's 19 unknowns, starts uniform in the middle half of
the box, fixed seed), each size called twice: the first call includes compiling, the second is
the steady time. Linear growth means a flat time per start and iteration.

Writes ``results/many_starts.{json,md}``. About 4 min on the 2-core development machine.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from _common import RESULTS_DIR, machine_info, write_results

import jax  # noqa: E402
import parasim_jax as ps  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--starts", default="256,512,1024,2048,4096")
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--quick", action="store_true", help="64 and 128 starts")
    a = ap.parse_args(argv)
    if a.quick:
        a.starts = "64,128"
    sizes = [int(s) for s in a.starts.split(",")]
    data, _ = ps.make_synthetic_flight(seed=0, duration=a.duration)
    space = ps.paper_parameters(data)
    cost = ps.make_pem_cost(data, space).normalised
    spsa = ps.SPSA(num_iterations=a.iterations)
    rng = np.random.default_rng(5)
    rows = []
    t_all = time.perf_counter()
    for n in sizes:
        z0s = 0.25 + 0.5 * rng.random((n, len(space)))
        keys = jax.random.split(jax.random.key(n), n)
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            res = ps.multistart(cost, z0s, keys, spsa=spsa, chunk_size=a.iterations, progress=False)
            jax.block_until_ready(res.cost)
            times.append(time.perf_counter() - t0)
        sims = n * a.iterations * 3  # two perturbed evaluations and one blocking check per iteration
        rows.append({"starts": n, "first_s": times[0], "steady_s": times[1],
                     "us_per_start_iteration": 1e6 * times[1] / (n * a.iterations),
                     "simulations": sims, "ms_per_simulation": 1e3 * times[1] / sims,
                     "finite_costs": int(np.isfinite(np.asarray(res.cost)).sum())})
        print(f"  {n} starts: {times[1]:.2f} s steady ({rows[-1]['us_per_start_iteration']:.0f} us per start-iteration)",
              flush=True)
    per = np.array([r["us_per_start_iteration"] for r in rows])
    # least-squares fit steady = a + b n: the constant part is what does not grow with n
    A = np.stack([np.ones(len(rows)), [r["starts"] for r in rows]], axis=1)
    coef = np.linalg.lstsq(A, np.array([r["steady_s"] for r in rows]), rcond=None)[0]
    res = {"machine": machine_info(), "devices": len(jax.devices()), "iterations": a.iterations,
           "duration_s": a.duration, "rows": rows, "per_start_spread": float(per.max() / per.min()),
           "fit_intercept_s": float(coef[0]), "fit_slope_ms_per_start": float(1e3 * coef[1]),
           "seconds": time.perf_counter() - t_all}
    md = ["# SPSA with thousands of starts (`benchmarks/many_starts.py`)", "",
          f"Machine: {res['machine']['platform']}, {res['machine']['cpu_count']} CPUs, {res['devices']} JAX devices; "
          f"commit `{res['machine']['git_commit'][:7]}`, {res['machine']['date']}. One synthetic flight of "
          f"{a.duration:g} s at 1 Hz, 19 unknowns, the paper's SPSA for {a.iterations} iterations (one chunk).", "",
          "| starts | first call [s] (compiles) | steady [s] | per start-iteration [us] | simulations | per simulation [ms] |",
          "|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['starts']} | {r['first_s']:.2f} | {r['steady_s']:.2f} | {r['us_per_start_iteration']:.0f} | "
                  f"{r['simulations']} | {r['ms_per_simulation']:.3f} |")
    md += ["", f"Steady time = {res['fit_intercept_s']:.2f} s + {res['fit_slope_ms_per_start']:.2f} ms x starts "
           f"(least squares); per start-iteration, largest over smallest: {res['per_start_spread']:.2f} "
           "(1 = exactly linear).", f"Whole benchmark: {res['seconds']:.0f} s.", ""]
    write_results(RESULTS_DIR, "many_starts", res, "\n".join(md), quick=a.quick)


if __name__ == "__main__":
    main()
