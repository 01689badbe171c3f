"""The paper's full study -- 40 starts x 100 SPSA iterations (12,040 simulations) -- timed end to
end, including compilation, against the same study done with scipy ``solve_ivp`` per simulation.

The scipy figure is an honest extrapolation: we time ``--scipy-samples`` simulations of the
same cost (same vector field, jitted, called through NumPy; RK45 at the same tolerances; the
same 121 output times) at parameter points drawn like the study's starts, and multiply the
median time per simulation by the study's evaluation count. The study itself is run five times:
with the paper's gains (a = 1, c = 0.01; in our normalised units most of its steps overshoot
to the box corners, where the apparent-mass scales make the ODE stiff) and with Spall's
calibrated gains (``--calibrate``), which is what we recommend; the calibrated study once
more with XLA's default CPU kernel emitters (``PARASIM_JAX_CPU_FAST_COMPILE=0``), the baseline
of parasim_jax's compile setting; and both studies with SPSA's batches integrated by plain
``vmap`` (``pool_slots=0``), the baseline of the work pool (``estimate/_pool.py``); and the
paper's study with XLA:CPU running while loops kernel by kernel
(``PARASIM_JAX_CPU_FUSED_LOOPS=0``), the baseline of parasim_jax's fused-loop setting. Each study
runs in a fresh Python process, so every compile counts, as it does for
``python -m parasim_jax.run``.

Usage: ``python benchmarks/bench_study.py [--quick]`` -> ``results/study.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# The caller's XLA_FLAGS, before parasim_jax adds its own at import: each study's fresh process
# starts from these, so that its own import of parasim_jax decides (and ENV can opt out).
_CALLER_XLA_FLAGS = os.environ.get("XLA_FLAGS")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, machine_info, write_results  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

import parasim_jax as ps  # noqa: E402
from parasim_jax.estimate._study import study_setup  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / "data" / "synthetic_g12.csv"
TARGET_S = 30.0
#: issue 20's targets for the paper's study (paper gains): cold (fresh process, compiles
#: counted) and warm (a second study in the same process)
TARGET_COLD_S, TARGET_WARM_S = 15.0, 8.0
#: the runs timed a second time in the same process (warm: every program compiled)
WARM_RUNS = ("paper_gains", "calibrated_gains", "paper_gains_kernel_by_kernel")


def time_study(data, cfg) -> dict:
    t0 = time.perf_counter()
    r = ps.run_study(data, cfg, progress=False)
    wall = time.perf_counter() - t0
    floor = ps.noise_floor(ps.read_truth(DATA.with_suffix(".truth.json")), np.asarray(r.cost.weights), len(data))
    inl = ~r.outlier
    return {
        "config": {k: getattr(cfg, k) for k in ("n_starts", "n_iterations", "a", "c", "A", "alpha", "gamma", "calibrate", "target_step")},
        "wall_s": wall, "compile_s": r.compile_s, "run_s": r.run_s,
        "n_evaluations": r.n_evaluations, "n_outliers": int(r.outlier.sum()),
        "median_final_cost_over_noise_floor": float(np.median(r.final_cost[inl]) / floor),
        "mean_blocked_fraction": float(np.mean(np.asarray(r.spsa.n_blocked)) / max(cfg.n_iterations, 1)),
        "target_wall_le_30s_met": bool(wall <= TARGET_S),
    }, r


def time_scipy(cost, space, n_samples: int, seed: int = 0) -> dict:
    """Median wall time of one cost evaluation with scipy RK45 on the same jitted vector field."""
    rng = np.random.default_rng(seed)
    z = np.tile(np.asarray(space.to_normalised(space.nominal)), (n_samples, 1))
    z[:, :7] = rng.uniform(size=(n_samples, 7))
    times, nfev = [], []
    for zi in z:
        params, y0, _ = space.assemble(space.from_normalised(jnp.asarray(zi)))
        f = jax.jit(lambda t, y: ps.vector_field(t, y, cost.system, params, cost.wind, cost.atmosphere))
        f(0.0, y0).block_until_ready()  # compile outside the timing (one compile per parameter point)
        ts = np.asarray(cost.ts)
        t0 = time.perf_counter()
        # float(t): a NumPy scalar argument takes a slow path through jit dispatch (~4 ms a call)
        sol = solve_ivp(lambda t, y: np.asarray(f(float(t), y)), (ts[0], ts[-1]), np.asarray(y0), method="RK45",
                        rtol=cost.rtol, atol=cost.atol, t_eval=ts)
        out = ps.output_channels(jnp.asarray(sol.y.T))
        e = np.asarray(cost.y) - np.stack([np.asarray(out[c]) for c in cost.channels], 1)
        _ = float(np.sum(e * e * np.asarray(cost.weights)))
        times.append(time.perf_counter() - t0)
        nfev.append(sol.nfev)
    return {"samples": n_samples, "median_s_per_simulation": float(np.median(times)),
            "min_s": float(np.min(times)), "max_s": float(np.max(times)), "median_nfev": float(np.median(nfev))}


CONFIGS = {
    "paper_gains": {},
    "calibrated_gains": {"calibrate": True},
    "calibrated_gains_new_emitters": {"calibrate": True},
    # baselines of the work pool that integrates SPSA's batches: the same studies with plain vmap
    "paper_gains_vmap": {"pool_slots": 0},
    "calibrated_gains_vmap": {"calibrate": True, "pool_slots": 0},
    # baseline of parasim_jax's fused-loop setting: XLA:CPU running the loops kernel by kernel
    "paper_gains_kernel_by_kernel": {},
}
# Environment of each study's process: the last run is the baseline of parasim_jax's CPU
# compile setting (XLA's classic kernel emitters, parasim_jax/__init__.py): the same study
# with XLA's default emitters.
ENV = {"calibrated_gains_new_emitters": {"PARASIM_JAX_CPU_FAST_COMPILE": "0"},
       "paper_gains_kernel_by_kernel": {"PARASIM_JAX_CPU_FUSED_LOOPS": "0"}}


def child(name: str, n_starts: int, n_it: int) -> int:
    """Run one study in this (fresh) process and print its numbers as JSON on the last line."""
    data = ps.read_flight_data(DATA)
    cfg = ps.StudyConfig(n_starts=n_starts, n_iterations=n_it, **CONFIGS[name])
    out, r = time_study(data, cfg)
    if name in WARM_RUNS:
        warm, _ = time_study(data, cfg)
        out["warm"] = {k: warm[k] for k in ("wall_s", "compile_s", "run_s", "median_final_cost_over_noise_floor")}
    print(json.dumps(out))
    return 0


def run_fresh(name: str, n_starts: int, n_it: int) -> dict:
    """One study in a fresh Python process with an empty compilation cache, so that every
    compile (the nominal prediction's included) counts, as it does for a user's first
    ``python -m parasim_jax.run``."""
    t0 = time.perf_counter()
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if _CALLER_XLA_FLAGS is not None:
        env["XLA_FLAGS"] = _CALLER_XLA_FLAGS
    env.update(ENV.get(name, {}))
    with tempfile.TemporaryDirectory(prefix="bench_study_cache_") as cache:
        # an empty compilation cache of its own: parasim_jax's persistent cache (on by default)
        # would otherwise hand this process the programs an earlier run compiled
        env["PARASIM_JAX_CACHE"] = cache
        proc = subprocess.run([sys.executable, __file__, "--child", name, "--starts", str(n_starts), "--iterations",
                               str(n_it)], capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"study {name} failed:\n{proc.stderr[-3000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["process_wall_s"] = time.perf_counter() - t0  # imports and interpreter start included
    if "warm" in out:  # the first study's process time: the warm study ran after it in the same process
        out["process_wall_s"] -= out["warm"]["wall_s"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="8 starts x 10 iterations, 3 scipy samples")
    ap.add_argument("--scipy-samples", type=int, default=8)
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    ap.add_argument("--child", choices=sorted(CONFIGS), help=argparse.SUPPRESS)
    ap.add_argument("--starts", type=int, default=40, help=argparse.SUPPRESS)
    ap.add_argument("--iterations", type=int, default=100, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child(args.child, args.starts, args.iterations)
    data = ps.read_flight_data(DATA)
    n_starts, n_it = (8, 10) if args.quick else (40, 100)
    res = {"machine": machine_info(), "data": DATA.name, "quick": args.quick, "devices": len(jax.local_devices()),
           "protocol": "each study in a fresh process with an empty compilation cache (all compiles count), the "
                        "paper and calibrated studies then a second time in that process (warm; their process "
                        "wall is the process's time less the warm study's); scipy timed afterwards in this process"}
    for name in CONFIGS:
        res[name] = run_fresh(name, n_starts, n_it)
    space, cost, _, _ = study_setup(data, ps.PAPER_CHANNELS, 1, 0)
    sc = time_scipy(cost, space, 3 if args.quick else args.scipy_samples)
    n_eval = res["calibrated_gains"]["n_evaluations"]
    sc["extrapolated_study_s"] = sc["median_s_per_simulation"] * n_eval
    res["scipy"] = sc
    for k in CONFIGS:
        res[k]["speedup_vs_scipy_extrapolated"] = sc["median_s_per_simulation"] * res[k]["n_evaluations"] / res[k]["wall_s"]

    rows = [("study (paper gains a=1, c=0.01)", res["paper_gains"]), ("study (calibrated gains)", res["calibrated_gains"]),
            ("baseline: paper gains, batches by plain vmap (pool_slots=0)", res["paper_gains_vmap"]),
            ("baseline: calibrated gains, batches by plain vmap (pool_slots=0)", res["calibrated_gains_vmap"]),
            ("baseline: calibrated gains, XLA's default CPU emitters (PARASIM_JAX_CPU_FAST_COMPILE=0)", res["calibrated_gains_new_emitters"]),
            ("baseline: paper gains, XLA:CPU loops kernel by kernel (PARASIM_JAX_CPU_FUSED_LOOPS=0)", res["paper_gains_kernel_by_kernel"])]
    lines = ["# SPSA study benchmark", "",
             f"{n_starts} starts x {n_it} iterations on `{DATA.name}` (121 samples, 1 Hz), {res['devices']} device(s); "
             f"{res['machine']['platform']}, {res['machine']['cpu_count']} CPUs, {res['machine']['date']}"
             f"{' (QUICK)' if args.quick else ''}.", "",
             "| run | study wall incl. compile [s] | compile [s] | iterations [s] | process wall incl. imports (first study) [s] | evaluations | median cost / noise floor | speed-up vs scipy (extrapolated) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, v in rows:
        lines.append(f"| {name} | {v['wall_s']:.1f} | {v['compile_s']:.1f} | {v['run_s']:.1f} | {v['process_wall_s']:.1f} | {v['n_evaluations']} | "
                     f"{v['median_final_cost_over_noise_floor']:.3f} | {v['speedup_vs_scipy_extrapolated']:.0f}x |")
    lines += ["", f"scipy RK45 per simulation (same vector field, jitted, via NumPy; {sc['samples']} samples): median "
              f"{sc['median_s_per_simulation'] * 1e3:.0f} ms (min {sc['min_s'] * 1e3:.0f}, max {sc['max_s'] * 1e3:.0f}; "
              f"median nfev {sc['median_nfev']:.0f}); x {n_eval} evaluations = {sc['extrapolated_study_s']:.0f} s (extrapolated).", "",
              f"Target: the full study in <= {TARGET_S:g} s wall including compile: paper gains "
              f"{'MET' if res['paper_gains']['target_wall_le_30s_met'] else 'NOT MET'} ({res['paper_gains']['wall_s']:.1f} s), "
              f"calibrated {'MET' if res['calibrated_gains']['target_wall_le_30s_met'] else 'NOT MET'} ({res['calibrated_gains']['wall_s']:.1f} s).", "",
              f"Issue 20's targets for the paper's study (paper gains): <= {TARGET_COLD_S:g} s cold (above, fresh "
              f"process) and <= {TARGET_WARM_S:g} s warm (a second study in the same process): cold "
              f"{res['paper_gains']['wall_s']:.1f} s ({'MET' if res['paper_gains']['wall_s'] <= TARGET_COLD_S else 'NOT MET'}), "
              f"warm {res['paper_gains']['warm']['wall_s']:.1f} s "
              f"({'MET' if res['paper_gains']['warm']['wall_s'] <= TARGET_WARM_S else 'NOT MET'}; compile "
              f"{res['paper_gains']['warm']['compile_s']:.1f} s, iterations {res['paper_gains']['warm']['run_s']:.1f} s); "
              f"calibrated gains warm {res['calibrated_gains']['warm']['wall_s']:.1f} s.", "",
              "The work pool (lanes that take a new simulation as soon as theirs ends, and stop a rejected "
              "candidate once its partial cost passes the current one) against plain vmap, same study: paper gains "
              f"{res['paper_gains']['wall_s']:.1f} s vs {res['paper_gains_vmap']['wall_s']:.1f} s "
              f"(x{res['paper_gains_vmap']['wall_s'] / res['paper_gains']['wall_s']:.2f}), calibrated "
              f"{res['calibrated_gains']['wall_s']:.1f} s vs {res['calibrated_gains_vmap']['wall_s']:.1f} s "
              f"(x{res['calibrated_gains_vmap']['wall_s'] / res['calibrated_gains']['wall_s']:.2f}); the estimates agree "
              f"(median cost / floor {res['paper_gains']['median_final_cost_over_noise_floor']:.4f} vs "
              f"{res['paper_gains_vmap']['median_final_cost_over_noise_floor']:.4f}).", "",
              f"parasim_jax's classic-emitter setting vs XLA's default emitters, same study: wall "
              f"{res['calibrated_gains']['wall_s']:.1f} s vs {res['calibrated_gains_new_emitters']['wall_s']:.1f} s "
              f"(x{res['calibrated_gains_new_emitters']['wall_s'] / res['calibrated_gains']['wall_s']:.2f}); compile "
              f"{res['calibrated_gains']['compile_s']:.1f} s vs {res['calibrated_gains_new_emitters']['compile_s']:.1f} s; iterations "
              f"{res['calibrated_gains']['run_s']:.1f} s vs {res['calibrated_gains_new_emitters']['run_s']:.1f} s.", "",
              "parasim_jax's fused-loop setting (each while loop compiled into one function) vs XLA:CPU's "
              "kernel-by-kernel loops, paper gains: cold "
              f"{res['paper_gains']['wall_s']:.1f} s vs {res['paper_gains_kernel_by_kernel']['wall_s']:.1f} s, warm "
              f"{res['paper_gains']['warm']['wall_s']:.1f} s vs {res['paper_gains_kernel_by_kernel']['warm']['wall_s']:.1f} s "
              f"(x{res['paper_gains_kernel_by_kernel']['warm']['wall_s'] / res['paper_gains']['warm']['wall_s']:.2f}); median "
              f"cost / floor {res['paper_gains']['median_final_cost_over_noise_floor']:.4f} vs "
              f"{res['paper_gains_kernel_by_kernel']['median_final_cost_over_noise_floor']:.4f}, evaluations "
              f"{res['paper_gains']['n_evaluations']} vs {res['paper_gains_kernel_by_kernel']['n_evaluations']}."]
    md = "\n".join(lines) + "\n"
    write_results(args.out, "study", res, md, args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
