"""The paper's whole 40 x 100 SPSA study against a compiled reference of its simulations.

Issue 20 asks for the paper's study (its literal settings, ``StudyConfig.paper()``) in <= 8 s
warm on the project's 2-core machine. This benchmark says how far that is from what compiled
scalar code does with the same simulations:

1. The study runs once with every batch of cost evaluations recorded (a ``jax.debug.callback``
   beside the work pool of ``estimate/_pool.py``: the physical parameters, the blocking
   threshold and the cost of each simulation). The recording run's own time is not used.
2. The reference (``_numba_reference.pem_costs``, the numba port of the vector field, of Tsit5
   with the PID controller and of the pool's PEM cost, with the same early stop of a
   candidate whose partial cost passes its threshold) evaluates every recorded simulation,
   serially on one thread and split over two (``prange``, one simulation at a time per thread).
   The placeholders of the pool's second pass (threshold ``-inf``, dropped after one step) are
   not work the study needs, so the reference skips them.
3. The warm study (every program compiled) and the reference are timed alternately
   (``--repeats`` times, medians), under the same load.

Reported: the warm study's wall time (SPSA's own arithmetic and the pool's overheads
included), the reference's time for the same simulations, their ratio, and the reference's
step counts and costs against the pool's (the same computation, so the same steps).

Run:  python benchmarks/study_reference.py [--repeats 3] [--quick]
      -> results/study_reference.{json,md}   (--quick: 8 starts x 10 iterations, *_quick.*)
Needs numba (``pip install -e '.[bench]'``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, machine_info, write_results  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numba  # noqa: E402

import parasim_jax as ps  # noqa: E402
import parasim_jax.estimate._cost as cost_module  # noqa: E402
from parasim_jax._parallel import fused_loops  # noqa: E402

import _numba_reference as nr  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / "data" / "synthetic_g12.csv"
TARGET_WARM_S = 8.0


def record_study(data, cfg):
    """Run the study once with every pooled batch recorded; returns the records and the result."""
    records = []
    original = cost_module.pooled_costs

    def keep(theta, thr, out, steps):
        records.append((np.array(theta), np.array(thr), np.array(out), np.array(steps)))

    def recording(cost, theta, threshold=None, **kw):
        out, steps = original(cost, theta, threshold, **kw, return_steps=True)
        thr = jnp.full(theta.shape[:1], jnp.inf, theta.dtype) if threshold is None else jnp.asarray(threshold)
        jax.debug.callback(keep, theta, thr, out, steps)
        return out

    cost_module.pooled_costs = recording
    try:
        result = ps.run_study(data, cfg, progress=False)
    finally:
        cost_module.pooled_costs = original
        # the compiled programs hold the callback: drop them, so that later studies compile anew
        jax.clear_caches()
    if not records:
        raise RuntimeError("no batch was recorded (were the study's programs already compiled?)")
    theta = np.concatenate([r[0] for r in records])
    thr = np.concatenate([r[1] for r in records])
    out = np.concatenate([r[2] for r in records])
    steps = np.concatenate([r[3] for r in records])
    return theta, thr, out, steps, result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="8 starts x 10 iterations, 2 repeats")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    args = ap.parse_args(argv)
    n_starts, n_it, repeats = (8, 10, 2) if args.quick else (40, 100, args.repeats)
    data = ps.read_flight_data(DATA)
    cfg = ps.StudyConfig.paper(n_starts=n_starts, n_iterations=n_it)

    t0 = time.perf_counter()
    theta, thr, out_pool, steps_pool, rec_result = record_study(data, cfg)
    t_record = time.perf_counter() - t0
    needed = thr > -np.inf  # the second pass's placeholders are not the study's work
    cost = rec_result.cost
    nargs = nr.pem_arguments(cost, theta[needed])
    n_sim = int(needed.sum())
    thrs = np.ascontiguousarray(thr[needed])
    costs, steps = np.empty(n_sim), np.empty(n_sim, dtype=np.int64)
    costs_p, steps_p = np.empty(n_sim), np.empty(n_sim, dtype=np.int64)

    def numba_1():
        numba.set_num_threads(1)
        nr.pem_costs_parallel(*nargs, thrs, costs, steps)

    def numba_2():
        numba.set_num_threads(2)
        numba.set_parallel_chunksize(1)  # dynamic scheduling: a thread takes the next simulation when done
        nr.pem_costs_parallel(*nargs, thrs, costs_p, steps_p)

    def jax_warm():
        return ps.run_study(data, cfg, progress=False)

    t0 = time.perf_counter()
    jax_warm()  # compiles the study's programs without the recording callback
    t_compile_run = time.perf_counter() - t0
    numba_1()
    numba_2()  # compile (or load) numba's functions
    walls = {"parasim_jax_study_warm": [], "numba_1_thread": [], "numba_2_threads": []}
    runs = {}
    for _ in range(repeats):
        for name, fn in (("parasim_jax_study_warm", jax_warm), ("numba_1_thread", numba_1),
                         ("numba_2_threads", numba_2)):
            t = time.perf_counter()
            r = fn()
            walls[name].append(time.perf_counter() - t)
            if r is not None:
                runs[name] = r
    med = {k: statistics.median(v) for k, v in walls.items()}
    warm = runs["parasim_jax_study_warm"]
    assert np.array_equal(costs, costs_p) and np.array_equal(steps, steps_p), "the numba runs disagree"

    # agreement: the reference against the pool's recorded costs (exact where the threshold
    # is +inf or the cost stayed under it; else both above the threshold)
    pool, s_pool = out_pool[needed], steps_pool[needed]
    exact = (thrs == np.inf) | (pool <= thrs)
    fin = exact & np.isfinite(pool) & np.isfinite(costs)
    rel = np.abs(costs[fin] - pool[fin]) / np.abs(pool[fin])
    same = fin & (steps == s_pool)
    rel_same = np.abs(costs[same] - pool[same]) / np.abs(pool[same])
    stopped = ~exact & np.isfinite(pool)
    agree = {
        "simulations": n_sim, "placeholders_skipped": int((~needed).sum()),
        "exact": int(exact.sum()), "stopped_early": int(stopped.sum()),
        "finite_exact_pool": int((exact & np.isfinite(pool)).sum()), "finite_exact_numba": int((exact & np.isfinite(costs)).sum()),
        "cost_max_rel_diff": float(rel.max()) if rel.size else None,
        "steps_equal": int(np.sum(steps == s_pool)),
        "cost_max_rel_diff_steps_equal": float(rel_same.max()) if rel_same.size else None,
        "cost_max_rel_diff_steps_differ": float(rel[~(steps == s_pool)[fin]].max()) if np.any(~(steps == s_pool)[fin]) else None,
        "stopped_both_above_threshold": int(np.sum(stopped & (costs > thrs) & (pool > thrs))),
        "numba_steps_total": int(steps.sum()), "numba_steps_median": float(np.median(steps)),
        "numba_steps_max": int(steps.max()),
        "same_estimate_as_recording_run": bool(np.array_equal(np.asarray(warm.theta), np.asarray(rec_result.theta))),
    }
    per_step_us = med["numba_1_thread"] / max(agree["numba_steps_total"], 1) * 1e6
    res = {
        "machine": machine_info(), "quick": args.quick, "numba_version": numba.__version__,
        "devices": len(jax.local_devices()), "fused_loops": fused_loops(),
        "study": {"n_starts": n_starts, "n_iterations": n_it, "config": "StudyConfig.paper()",
                  "n_evaluations": int(warm.n_evaluations), "median_final_cost": float(np.median(warm.final_cost))},
        "record_run_s": t_record, "first_run_s": t_compile_run, "repeats": repeats, "walls_s": walls, "median_s": med,
        "warm_run_s_study_estimate": float(warm.run_s), "numba_us_per_step_1_thread": per_step_us,
        "ratio_2_cores": med["parasim_jax_study_warm"] / med["numba_2_threads"],
        "agreement": agree, "target_warm_s": TARGET_WARM_S,
    }
    m = res["machine"]
    lines = [
        "# The paper's SPSA study against a compiled reference of its simulations", "",
        f"`python benchmarks/study_reference.py{' --quick' if args.quick else ''}`: the study "
        f"(`StudyConfig.paper()`, {n_starts} starts x {n_it} iterations on `{DATA.name}`) recorded once, then "
        "every simulation it ran evaluated by the numba reference (`_numba_reference.pem_costs`: the same vector "
        "field, Tsit5 steps and PEM cost, with the same early stop of a rejected candidate); the warm study and the "
        f"reference timed alternately, {repeats} times, medians.", "",
        f"Machine: {m['platform']}, {m['cpu_count']} CPUs; jax {m['jax']}, numba {numba.__version__}; commit "
        f"{m.get('git_commit', '?')[:10]}; {m['date']}; {res['devices']} XLA devices, fused loops: "
        f"{'yes' if res['fused_loops'] else 'no'}. The machine is shared: absolute times are noisy, the "
        "alternation puts both sides under the same load.", "",
        "| what | wall [s] (median) | runs [s] |", "|---|---|---|",
        f"| parasim_jax: the warm study (`ps.run_study`, every program compiled; SPSA's arithmetic included) | "
        f"{med['parasim_jax_study_warm']:.2f} | {', '.join(f'{w:.2f}' for w in walls['parasim_jax_study_warm'])} |",
        f"| numba reference, the study's {n_sim} simulations, 1 thread | {med['numba_1_thread']:.2f} | "
        f"{', '.join(f'{w:.2f}' for w in walls['numba_1_thread'])} |",
        f"| numba reference, the same, 2 threads (`prange`, one simulation at a time per thread) | "
        f"{med['numba_2_threads']:.2f} | {', '.join(f'{w:.2f}' for w in walls['numba_2_threads'])} |", "",
        f"parasim_jax's warm study / the reference on the same 2 cores: **{res['ratio_2_cores']:.2f}x**. " +
        (f"Issue 20's target for the warm study, {TARGET_WARM_S:g} s: "
         f"{'MET' if med['parasim_jax_study_warm'] <= TARGET_WARM_S else 'NOT MET'} "
         f"({med['parasim_jax_study_warm']:.2f} s). " if not args.quick else
         f"(A quick run: issue 20's {TARGET_WARM_S:g} s target is for 40 x 100.) ") +
        f"The compiled reference's simulations alone take "
        f"{med['numba_2_threads']:.2f} s on 2 threads ({med['numba_1_thread']:.2f} s on one, "
        f"{per_step_us:.2f} us per solver step).", "",
        "## Agreement", "",
        f"- {n_sim} simulations ({agree['placeholders_skipped']} placeholders of the pool's second pass skipped): "
        f"{agree['numba_steps_total']} solver steps in the reference (median {agree['numba_steps_median']:.0f}, "
        f"max {agree['numba_steps_max']}); the same step count as the pool's in {agree['steps_equal']}.",
        f"- {agree['exact']} evaluated exactly (threshold +inf, or a candidate under it): finite in the pool "
        f"{agree['finite_exact_pool']}, in the reference {agree['finite_exact_numba']}; largest relative "
        f"difference of the costs {agree['cost_max_rel_diff']:.1e} (where the step counts agree "
        f"{agree['cost_max_rel_diff_steps_equal']:.1e}"
        + (f"; where they differ {agree['cost_max_rel_diff_steps_differ']:.1e}"
           if agree["cost_max_rel_diff_steps_differ"] is not None else "") + ")."
        if agree["cost_max_rel_diff"] is not None else
        f"- {agree['exact']} evaluated exactly.",
        f"- {agree['stopped_early']} candidates stopped early by the pool (partial cost above the threshold): the "
        f"reference above the threshold too in {agree['stopped_both_above_threshold']}.",
        f"- The timed warm studies give the recording run's estimate bit for bit: "
        f"{'yes' if agree['same_estimate_as_recording_run'] else 'NO'}.",
    ]
    write_results(args.out, "study_reference", res, "\n".join(lines) + "\n", args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
