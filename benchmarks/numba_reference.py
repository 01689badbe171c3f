"""parasim_jax against a compiled reference of the same computation, timed side by side in one run.

The reference (``_numba_reference.py``) is a numba port of parasim_jax's G-12 vector field and of
diffrax's Tsit5 with the PID step-size controller as ``ps.simulate`` uses them (rtol = atol =
1e-6, the same first step, step-size rule, end clipping and dense output at the sample times):
it takes the same steps, accepted and rejected, and gives the same trajectory to rounding. So
a ratio parasim_jax / numba measured here, on the same cores and under the same load, says how
far the library is from what a compiled scalar loop does with the same arithmetic.

Rows (each measured alternately, numba then JAX, ``--repeats`` times; medians):

1. one RHS evaluation: ``n`` explicit-Euler updates ``y <- y + h f(t, y)`` in a compiled loop
   (numba loop; ``jax.lax.fori_loop`` in one jitted program), divided by ``n``;
2. one 120 s trajectory with 1201 outputs (numba ``solve``; ``jax.jit`` of a function of
   theta calling ``ps.simulate``; ``ps.simulate`` itself, Python-side checks and dispatch included);
3. a batch of 40 random theta (theta_1..7 uniform in the paper's bounds, ``_common.random_thetas``)
   on 1 core (numba: a serial loop; JAX: ``ps.batch_vmap`` on one XLA host device, which on a
   CPU maps one member after the other; baseline row: plain ``jax.jit(jax.vmap(.))``, whose
   members step in lock step) and on 2 cores (numba: ``prange`` over numba's threads, chunks of
   one member; JAX: ``ps.batch_vmap``, a ``shard_map`` over the XLA host devices, one per core);
4. the SPSA study's perturbed-point evaluations: 80 points ``P(z_0 +- c_1 Delta)`` as in the
   first iteration of the recommended 40-start study on ``data/synthetic_g12.csv`` (121 samples,
   6 channels): the study's starts ``z_0`` and ``c_1``, a Rademacher ``Delta`` per start drawn
   from its start key (not the very keys of iteration 1, which the calibration moves on),
   evaluated as the study evaluates them -- ``_spsa._evaluate`` (the cost's
   ``evaluate_batch``, the work pool of ``estimate/_pool.py``), inside ``batch_shard`` over the
   devices for "2 cores" -- against the numba PEM cost of each point (serial, ``prange``).
   Reported per simulation (batch time / 80).

On one thread the numba side is the faster of two forms of the same code, the plain function
and the function inside a ``prange``, which numba compiles into 2.3-2.9x faster code on the
project's machine with the same results bit for bit (see ``_numba_reference``).

Also: the solvers' step counts and the largest differences of the trajectories and costs.

Targets (issue 20, stated here, never adjusted): the random-theta batch of 40 within 2x of the
reference on the same cores; the study's cost per simulation within 1.5x.

Run:  python benchmarks/numba_reference.py            (writes benchmarks/results/numba_reference.{json,md})
      python benchmarks/numba_reference.py --quick    (smoke run: fewer repeats, *_quick.*)
Needs numba (``pip install -e '.[bench]'``).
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
    NOMINAL_THETA, RESULTS_DIR, T_END, Y0, machine_info, output_times, random_thetas, reference_wind, write_results,
)

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numba  # noqa: E402

import parasim_jax as ps  # noqa: E402
from parasim_jax._parallel import batch_shard, fused_loops  # noqa: E402
from parasim_jax.estimate._pool import default_slots, pooled_costs  # noqa: E402
from parasim_jax.estimate._spsa import _evaluate, _perturbed_points  # noqa: E402
from parasim_jax.estimate._study import StudyConfig, study_setup  # noqa: E402

import _numba_reference as nr  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / "data" / "synthetic_g12.csv"
BATCH = 40
RTOL = ATOL = 1e-6
MAX_STEPS = 8192
RHS_N = 200_000
TARGET_BATCH_RATIO = 2.0
TARGET_STUDY_RATIO = 1.5


def _load() -> float:
    return float(os.getloadavg()[0])


def _clock(fn):
    """``(wall [s], process CPU [s])`` of ``fn()`` (JAX results blocked on)."""
    c0, t0 = time.process_time(), time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t0, time.process_time() - c0


def side_by_side(fns: dict, repeats: int, inner: int = 1) -> dict:
    """Time every function of ``fns`` (already compiled) ``repeats`` times, alternating between
    them so that each sees the same load; ``inner`` calls per timing. Per function: median, min
    [s per call] and the process CPU time over the wall time (the cores it kept busy)."""
    walls = {k: [] for k in fns}
    cpus = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            w, c = _clock(lambda: [fn() for _ in range(inner)][-1])
            walls[name].append(w / inner)
            cpus[name].append(c / inner)
    return {k: {"median_s": statistics.median(walls[k]), "min_s": min(walls[k]), "repeats": repeats, "inner": inner,
                "cpu_over_wall": sum(cpus[k]) / sum(walls[k])} for k in fns}


def best_numba(t: dict) -> dict:
    """``t`` with ``"numba"`` set to the faster of its numba forms (keys ``numba_*``, e.g. the
    plain function and its ``prange`` form: see ``_numba_reference``'s docstring), which is
    the reference; each form's own timing stays under its key."""
    forms = {k: v for k, v in t.items() if k.startswith("numba_")}
    best = min(forms, key=lambda k: forms[k]["median_s"])
    return t | {"numba": forms[best] | {"form": best.removeprefix("numba_")}}


def _rel_diff(a: np.ndarray, ref: np.ndarray) -> dict:
    """Max |a - ref| per state over the trajectory, absolute and relative to the state's own
    largest magnitude (floored at 1e-3 for states that stay near 0)."""
    d = np.abs(a - ref).max(axis=0)
    scale = np.maximum(np.abs(ref).max(axis=0), 1e-3)
    return {"max_abs": float(d.max()), "max_abs_position_m": float(d[9:12].max()),
            "max_abs_velocity_m_s": float(d[0:3].max()), "max_abs_angle_rad": float(d[6:9].max()),
            "max_rel": float((d / scale).max()), "max_rel_state": ps.STATE_NAMES[int(np.argmax(d / scale))]}


# --- 1. one RHS evaluation -------------------------------------------------------------------
def bench_rhs(system, wind, atm, model, repeats):
    th = np.asarray(NOMINAL_THETA, dtype=float)
    h = 1e-6

    @eqx.filter_jit
    def jax_loop(y0, h, params, system, wind, atm):
        body = lambda i, y: y + h * ps.vector_field(i * 1e-3, y, system, params, wind, atm)
        return jax.lax.fori_loop(0, RHS_N, body, y0)

    params = ps.ModelParams.from_array(jnp.asarray(th))
    y0j = jnp.asarray(Y0)
    out = np.empty(12)
    fns = {
        "numba_plain": lambda: nr.rhs_loop(RHS_N, h, Y0, th, model),
        "numba_prange": lambda: nr.rhs_loop_parallel(RHS_N, h, Y0, th, model, out),
        "jax": lambda: jax_loop(y0j, h, params, system, wind, atm),
    }
    a, b = fns["numba_plain"](), np.asarray(fns["jax"]())
    fns["numba_prange"]()
    assert np.array_equal(out, a), "the numba forms disagree"
    numba.set_num_threads(1)
    t = best_numba(side_by_side(fns, repeats))
    return {k: v | {"per_eval_us": 1e6 * v["median_s"] / RHS_N} for k, v in t.items()} | {
        "n": RHS_N, "final_state_max_abs_diff": float(np.abs(a - b).max())}


# --- 2. one trajectory -----------------------------------------------------------------------
def bench_single(system, wind, atm, model, ts, repeats):
    ts_np = np.asarray(ts)
    th = np.asarray(NOMINAL_THETA, dtype=float)
    floor = nr.end_floor(ts_np[-1])
    ys = np.empty((ts_np.shape[0], 12))
    y0j = jnp.asarray(Y0)
    jit_sim = jax.jit(lambda th: ps.simulate(system, y0j, ts, params=ps.ModelParams.from_array(th), wind=wind,
                                             atmosphere=atm, rtol=RTOL, atol=ATOL))
    thj = jnp.asarray(th)
    params = ps.ModelParams.from_array(thj)
    ys_p, st_p = np.empty_like(ys), np.empty(4, dtype=np.int64)
    fns = {
        "numba_plain": lambda: nr.solve(ts_np, Y0, th, model, RTOL, ATOL, MAX_STEPS, floor, ys),
        "numba_prange": lambda: nr.solve_parallel(ts_np, Y0, th, model, RTOL, ATOL, MAX_STEPS, floor, ys_p, st_p),
        "jax_jit": lambda: jit_sim(thj),
        "ps_simulate": lambda: ps.simulate(system, y0j, ts, params=params, wind=wind, atmosphere=atm, rtol=RTOL,
                                           atol=ATOL),
    }
    numba.set_num_threads(1)
    t_compile = {k: _clock(f)[0] for k, f in fns.items()}  # first calls (numba compiled at warm-up)
    status, n_steps, n_acc, n_rej = fns["numba_plain"]()
    ys_numba = ys.copy()
    assert np.array_equal(ys_p, ys_numba) and list(st_p) == [status, n_steps, n_acc, n_rej], "numba forms disagree"
    tr_jit, tr_sim = fns["jax_jit"](), fns["ps_simulate"]()
    t = best_numba(side_by_side(fns, repeats, inner=5))
    agree = {
        "numba_steps": {"num_steps": int(n_steps), "accepted": int(n_acc), "rejected": int(n_rej), "status": int(status)},
        "jax_num_steps": int(tr_sim.num_steps), "jax_status": int(tr_sim.status),
        "jit_num_steps": int(tr_jit.num_steps),
        "numba_vs_ps_simulate": _rel_diff(ys_numba, np.asarray(tr_sim.states)),
        "jit_vs_ps_simulate": _rel_diff(np.asarray(tr_jit.states), np.asarray(tr_sim.states)),
    }
    return t, agree, t_compile


# --- 3. a batch of 40 random theta -----------------------------------------------------------
def bench_batch(system, wind, atm, model, ts, repeats):
    ts_np = np.asarray(ts)
    thetas = np.ascontiguousarray(random_thetas(BATCH))
    y0s = np.ascontiguousarray(np.tile(Y0, (BATCH, 1)))
    floor = nr.end_floor(ts_np[-1])
    ys = np.empty((BATCH, ts_np.shape[0], 12))
    stats = np.empty((BATCH, 4), dtype=np.int64)
    y0j = jnp.asarray(Y0)
    one = lambda th: ps.simulate(system, y0j, ts, params=ps.ModelParams.from_array(th), wind=wind, atmosphere=atm,
                                 rtol=RTOL, atol=ATOL)
    vm = jax.jit(jax.vmap(one))
    bv1 = jax.jit(ps.batch_vmap(one, devices=jax.local_devices()[:1]))
    bv = jax.jit(ps.batch_vmap(one))
    thj = jnp.asarray(thetas)
    ys_p, stats_p = np.empty_like(ys), np.empty_like(stats)
    fns1 = {"numba_plain": lambda: nr.solve_batch(ts_np, y0s, thetas, model, RTOL, ATOL, MAX_STEPS, floor, ys, stats),
            "numba_prange": lambda: nr.solve_batch_parallel(ts_np, y0s, thetas, model, RTOL, ATOL, MAX_STEPS, floor,
                                                            ys_p, stats_p),
            "jax": lambda: bv1(thj), "jax_vmap": lambda: vm(thj)}
    fns2 = {"numba": lambda: nr.solve_batch_parallel(ts_np, y0s, thetas, model, RTOL, ATOL, MAX_STEPS, floor, ys,
                                                     stats),
            "jax": lambda: bv(thj)}
    compile_s = {"jax_batch_vmap_1": _clock(fns1["jax"])[0], "jax_vmap": _clock(fns1["jax_vmap"])[0],
                 "jax_batch_vmap": _clock(fns2["jax"])[0]}
    numba.set_num_threads(1)
    numba.set_parallel_chunksize(1)  # dynamic scheduling: a thread takes the next member when it is done
    t1 = best_numba(side_by_side(fns1, repeats))
    numba.set_num_threads(2)
    fns2["numba"]()
    t2 = side_by_side(fns2, repeats)
    fns1["numba_plain"]()
    ys_nb, st_nb = ys.copy(), stats.copy()
    fns1["numba_prange"]()
    assert np.array_equal(ys_p, ys_nb) and np.array_equal(stats_p, st_nb), "the numba forms disagree"
    tr = bv1(thj)
    tr_vm = vm(thj)
    n_jax = np.asarray(tr.num_steps)
    diffs = [_rel_diff(ys_nb[i], np.asarray(tr.states[i])) for i in range(BATCH)]
    worst = max(range(BATCH), key=lambda i: diffs[i]["max_rel"])
    agree = {
        "numba_num_steps": st_nb[:, 1].tolist(), "jax_num_steps": n_jax.tolist(),
        "num_steps_equal": int(np.sum(st_nb[:, 1] == n_jax)),
        "numba_rejected_total": int(st_nb[:, 3].sum()),
        "steps_sum": int(n_jax.sum()), "steps_max": int(n_jax.max()), "steps_median": float(np.median(n_jax)),
        "vmap_lane_utilisation": float(n_jax.sum() / (BATCH * n_jax.max())),
        "numba_status": sorted({int(s) for s in st_nb[:, 0]}), "jax_status": sorted({int(s) for s in np.asarray(tr.status)}),
        "worst_member": int(worst), "worst_member_diff": diffs[worst],
        "max_abs_position_diff_m": max(d["max_abs_position_m"] for d in diffs),
        "batch_vmap_vs_vmap_max_rel": max(_rel_diff(np.asarray(tr.states[i]), np.asarray(tr_vm.states[i]))["max_rel"]
                                          for i in range(BATCH)),
        "batch_vmap_vs_vmap_steps_equal": bool(np.array_equal(n_jax, np.asarray(tr_vm.num_steps))),
    }
    return t1, t2, agree, compile_s


# --- 4. the study's perturbed points ---------------------------------------------------------
def study_points():
    data = ps.read_flight_data(DATA)
    cfg = StudyConfig.recommended()
    space, cost, z0, keys = study_setup(data, cfg.channels, cfg.n_starts, cfg.seed, pool_slots=cfg.pool_slots)
    spsa = cfg.spsa()
    c1 = spsa.gains.perturbation_size(1)
    p = len(space)
    subs = jax.vmap(lambda k: jax.random.split(k)[1])(keys)
    delta = jax.vmap(lambda k: spsa.perturbation.sample(k, (p,), jnp.float64))(subs)
    points = _perturbed_points(jnp.asarray(z0), delta, c1, jnp.zeros(p), jnp.ones(p))  # (n, 2, p)
    return data, cfg, space, cost, points


def bench_study(repeats):
    data, cfg, space, cost, points = study_points()
    n, m, p = points.shape
    objective = cost.normalised
    flat = points.reshape(n * m, p)

    @eqx.filter_jit
    def study_1(obj, pts):
        return _evaluate(obj, pts)

    @eqx.filter_jit
    def study_2(obj, pts):
        return batch_shard(lambda q: _evaluate(obj, q))(pts)

    theta_flat = jax.vmap(space.from_normalised)(flat)
    pem_args = nr.pem_arguments(cost, theta_flat)
    ts = pem_args[0]
    costs = np.empty(n * m)
    steps = np.empty(n * m, dtype=np.int64)
    thrs = np.full(n * m, np.inf)  # the perturbed points: exact costs
    args = pem_args + (thrs, costs, steps)
    costs_p, steps_p = np.empty_like(costs), np.empty_like(steps)
    args_p = args[:-2] + (costs_p, steps_p)
    fns1 = {"numba_plain": lambda: nr.pem_costs(*args), "numba_prange": lambda: nr.pem_costs_parallel(*args_p),
            "jax": lambda: study_1(objective, points)}
    fns2 = {"numba": lambda: nr.pem_costs_parallel(*args), "jax": lambda: study_2(objective, points)}
    compile_s = {"jax_1": _clock(fns1["jax"])[0], "jax_2": _clock(fns2["jax"])[0]}
    numba.set_num_threads(2)
    numba.set_parallel_chunksize(1)  # dynamic scheduling: a thread takes the next point when it is done
    fns2["numba"]()
    numba.set_num_threads(1)
    t1 = best_numba(side_by_side(fns1, repeats))
    numba.set_num_threads(2)
    t2 = side_by_side(fns2, repeats)
    fns1["numba_plain"]()
    c_nb, s_nb = costs.copy(), steps.copy()
    fns1["numba_prange"]()
    assert np.array_equal(costs_p, c_nb) and np.array_equal(steps_p, s_nb), "the numba forms disagree"
    c_jax = np.asarray(study_2(objective, points)).ravel()
    c_pool, s_pool = pooled_costs(cost, theta_flat, return_steps=True)
    c_pool, s_pool = np.asarray(c_pool), np.asarray(s_pool)
    fin = np.isfinite(c_jax) & np.isfinite(c_nb)
    rel = np.abs(c_nb[fin] - c_jax[fin]) / np.abs(c_jax[fin])
    agree = {
        "n_points": int(n * m), "n_samples": int(ts.shape[0]), "channels": list(cost.channels),
        "c_1": float(cfg.spsa().gains.perturbation_size(1)),
        "numba_steps": s_nb.tolist(), "pool_steps": s_pool.tolist(),
        "steps_equal": int(np.sum(s_nb == s_pool)),
        "steps_sum": int(s_pool.sum()), "steps_max": int(s_pool.max()), "steps_median": float(np.median(s_pool)),
        "n_finite_numba": int(np.isfinite(c_nb).sum()), "n_finite_jax": int(np.isfinite(c_jax).sum()),
        "cost_max_rel_diff": float(rel.max()) if rel.size else None,
        "cost_pool_vs_study_max_rel_diff": float(np.max(np.abs(c_pool[fin] - c_jax[fin]) / np.abs(c_jax[fin]))),
    }
    n_dev = len(jax.local_devices())
    agree["pool_slots_per_device"] = {"1 core": default_slots(n * m), "2 cores": default_slots(-(-n // n_dev) * m)}
    per = lambda t: {k: v | {"per_simulation_ms": 1e3 * v["median_s"] / (n * m)} for k, v in t.items()}
    return per(t1), per(t2), agree, compile_s


# --- the report ------------------------------------------------------------------------------
def _row(name, nb, jx, unit_scale, unit, how):
    r = jx / nb
    return {"case": name, "numba": nb * unit_scale, "parasim_jax": jx * unit_scale, "unit": unit,
            "ratio": r, "how": how}


def build_rows(res):
    rh, s, b1, b2, st1, st2 = (res[k] for k in ("rhs", "single", "batch_1core", "batch_2cores", "study_1core",
                                                "study_2cores"))
    rows = [
        _row("one RHS evaluation (compiled loop)", rh["numba"]["median_s"] / RHS_N, rh["jax"]["median_s"] / RHS_N,
             1e6, "us", f"numba loop ({rh['numba']['form']}) vs jax.lax.fori_loop in one jit"),
        _row("one trajectory, 120 s, 1201 outputs (jit)", s["numba"]["median_s"], s["jax_jit"]["median_s"], 1e3, "ms",
             f"numba solve ({s['numba']['form']}) vs jax.jit(theta -> ps.simulate)"),
        _row("one trajectory, 120 s, 1201 outputs (ps.simulate)", s["numba"]["median_s"],
             s["ps_simulate"]["median_s"], 1e3, "ms", f"numba solve ({s['numba']['form']}) vs ps.simulate called from "
             "Python"),
        _row("batch of 40 random theta, 1 core", b1["numba"]["median_s"], b1["jax"]["median_s"], 1e3, "ms",
             f"numba on 1 thread ({b1['numba']['form']}) vs ps.batch_vmap on 1 XLA device (lanes 'auto': "
             f"{'one member at a time' if res['fused_loops'] else 'vmap'})"),
        _row("batch of 40 random theta, 2 cores", b2["numba"]["median_s"], b2["jax"]["median_s"], 1e3, "ms",
             "prange on 2 threads vs ps.batch_vmap over 2 XLA devices"),
        _row("study perturbed points, per simulation, 1 core", st1["numba"]["median_s"] / 80,
             st1["jax"]["median_s"] / 80, 1e3, "ms", f"numba on 1 thread ({st1['numba']['form']}) vs the study's "
             "_evaluate (work pool) on 1 device"),
        _row("study perturbed points, per simulation, 2 cores", st2["numba"]["median_s"] / 80,
             st2["jax"]["median_s"] / 80, 1e3, "ms", "prange on 2 threads vs batch_shard(_evaluate) over 2 devices, "
             "as the study runs it"),
        _row("baseline: batch of 40, 1 core, plain jax.vmap (lock step)", b1["numba"]["median_s"],
             b1["jax_vmap"]["median_s"], 1e3, "ms", f"numba on 1 thread ({b1['numba']['form']}) vs "
             "jax.jit(jax.vmap) on 1 XLA device"),
    ]
    cpu = [(rh["numba"], rh["jax"]), (s["numba"], s["jax_jit"]), (s["numba"], s["ps_simulate"]), (b1["numba"], b1["jax"]),
           (b2["numba"], b2["jax"]), (st1["numba"], st1["jax"]), (st2["numba"], st2["jax"]),
           (b1["numba"], b1["jax_vmap"])]
    for r, (a, b) in zip(rows, cpu):
        r["cpu_over_wall"] = [a["cpu_over_wall"], b["cpu_over_wall"]]
    return rows


def targets(rows):
    out = {}
    for i, key in ((3, "batch40_1core"), (4, "batch40_2cores")):
        out[f"{key}_within_{TARGET_BATCH_RATIO:g}x"] = {"ratio": rows[i]["ratio"], "limit": TARGET_BATCH_RATIO,
                                                        "met": bool(rows[i]["ratio"] <= TARGET_BATCH_RATIO)}
    for i, key in ((6, "study_per_simulation_2cores"), (5, "study_per_simulation_1core")):
        out[f"{key}_within_{TARGET_STUDY_RATIO:g}x"] = {"ratio": rows[i]["ratio"], "limit": TARGET_STUDY_RATIO,
                                                        "met": bool(rows[i]["ratio"] <= TARGET_STUDY_RATIO)}
    return out


def to_markdown(res) -> str:
    m, a_s, a_b, a_st = res["machine"], res["agreement_single"], res["agreement_batch"], res["agreement_study"]
    rows = res["rows"]
    lines = [
        "# parasim_jax against a numba reference of the same computation", "",
        "`python benchmarks/numba_reference.py` -- the reference is `benchmarks/_numba_reference.py`, a numba port "
        "of the G-12 vector field and of diffrax's Tsit5 + PIDController loop as `ps.simulate` runs it "
        f"(rtol = atol = {RTOL:g}); both sides timed alternately in one process, on the same cores. "
        f"Scenario: {res['scenario']}", "",
        f"Machine: {m['platform']}, {m['cpu_count']} CPUs ({m['processor'] or m['machine']}); jax {m['jax']}, "
        f"diffrax {m['diffrax']}, numba {res['numba_version']} (threading layer {res['numba_threading_layer']}); "
        f"commit {m['git_commit'][:10]}{' (library files modified)' if m['git_dirty'] else ''}; {m['date']}"
        f"{' (QUICK run)' if res['quick'] else ''}.",
        f"XLA_FLAGS: `{res['xla_flags']}` (while loops compiled into one function each: "
        f"{'yes' if res['fused_loops'] else 'no'}; see `parasim_jax._xla_flags`).",
        f"Load average (1 min): {res['load_start']:.2f} at the start, {res['load_end']:.2f} at the end "
        f"(per section: {', '.join(f'{k} {v:.2f}' for k, v in res['load_sections'].items())}). "
        "The machine is shared: other people's work runs beside this benchmark, so absolute times are "
        "noisy; the two sides of each row were measured alternately, under the same load.", "",
        "| case | numba | parasim_jax | parasim_jax / numba | CPU/wall numba, JAX | how |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['case']} | {r['numba']:.3g} {r['unit']} | {r['parasim_jax']:.3g} {r['unit']} | "
                     f"{r['ratio']:.2f}x | {r['cpu_over_wall'][0]:.2f}, {r['cpu_over_wall'][1]:.2f} | {r['how']} |")
    ns = a_s["numba_steps"]
    lines += [
        "", "Times are medians over the repeats (one RHS: the loop's time over its "
        f"{RHS_N:,} evaluations). CPU/wall is the process CPU time over the wall time: the cores a row kept busy.",
        "The one-thread numba reference is the faster of two forms of the same compiled code: the plain function "
        "(`plain`) and the function as the body of a `prange` on one thread (`prange`), which numba compiles into "
        "faster code on this machine with the same results bit for bit (checked here on every row): "
        + "; ".join(f"{name} {fm['numba_plain']['median_s'] * sc:.3g} against {fm['numba_prange']['median_s'] * sc:.3g} "
                    f"{unit}" for name, fm, sc, unit in (
                        ("one RHS", res["rhs"], 1e6 / RHS_N, "us"), ("one trajectory", res["single"], 1e3, "ms"),
                        ("batch of 40", res["batch_1core"], 1e3, "ms"),
                        ("study point", res["study_1core"], 1e3 / 80, "ms"))) + ".", "",
        "## Agreement", "",
        f"- One trajectory (nominal theta): numba {ns['num_steps']} steps ({ns['accepted']} accepted, "
        f"{ns['rejected']} rejected), ps.simulate {a_s['jax_num_steps']} steps (jit: {a_s['jit_num_steps']}). "
        f"Max |difference| of the states at the 1201 outputs: {a_s['numba_vs_ps_simulate']['max_abs_position_m']:.2g} m "
        f"in position, {a_s['numba_vs_ps_simulate']['max_abs_velocity_m_s']:.2g} m/s in velocity, "
        f"{a_s['numba_vs_ps_simulate']['max_abs_angle_rad']:.2g} rad in angle; relative to each state's largest "
        f"magnitude {a_s['numba_vs_ps_simulate']['max_rel']:.2g} ({a_s['numba_vs_ps_simulate']['max_rel_state']}).",
        f"- Batch of 40 random theta: step counts equal in {a_b['num_steps_equal']}/40 (total {a_b['steps_sum']}, "
        f"max {a_b['steps_max']}, median {a_b['steps_median']:g}; vmap lane utilisation "
        f"{a_b['vmap_lane_utilisation']:.2f}); largest position difference {a_b['max_abs_position_diff_m']:.2g} m; "
        f"worst member's relative difference {a_b['worst_member_diff']['max_rel']:.2g} "
        f"({a_b['worst_member_diff']['max_rel_state']}). Status codes numba {a_b['numba_status']}, "
        f"JAX {a_b['jax_status']}. ps.batch_vmap against plain jax.vmap: step counts "
        f"{'equal' if a_b['batch_vmap_vs_vmap_steps_equal'] else 'NOT equal'}, largest relative difference "
        f"{a_b['batch_vmap_vs_vmap_max_rel']:.2g}.",
        f"- Study points ({a_st['n_points']} simulations of {a_st['n_samples']} samples, channels "
        f"{', '.join(a_st['channels'])}): step counts equal to the work pool's in {a_st['steps_equal']}/"
        f"{a_st['n_points']} (total {a_st['steps_sum']}, max {a_st['steps_max']}, median {a_st['steps_median']:g}); "
        f"costs finite {a_st['n_finite_numba']} (numba) and {a_st['n_finite_jax']} (JAX), largest relative "
        f"difference of the costs {a_st['cost_max_rel_diff']:.2g}. Pool slots per device: "
        f"{a_st['pool_slots_per_device']}.", "",
        "## Targets (issue 20; never adjusted)", "",
    ]
    for k, v in res["targets"].items():
        lines.append(f"- {k}: parasim_jax / numba = {v['ratio']:.2f}x against <= {v['limit']:g}x -> "
                     f"{'MET' if v['met'] else 'MISSED'}")
    lines += ["", "The study target is stated for the study as it runs (2 cores); the 1-core row is given for "
              "comparison.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 3 repeats, results to *_quick.{json,md}")
    ap.add_argument("--repeats", type=int, default=None, help="repeats per row (default 15, quick 3)")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR, help="results folder")
    args = ap.parse_args(argv)
    repeats = args.repeats or (3 if args.quick else 15)

    load_start = _load()
    system, wind, atm, ts = ps.G12(), reference_wind(), ps.ISA(), output_times()
    model = nr.pack_model(system, wind, atm)
    res = {
        "scenario": (f"G-12, {T_END:g} s descent from 1000 m, y0 = {Y0.tolist()}, time-table wind (13 knots), "
                     f"{ts.shape[0]} outputs, Tsit5 + PIDController rtol = atol = {RTOL:g}, max_steps {MAX_STEPS}; "
                     f"batch of {BATCH} theta uniform in the paper's bounds (seed of _common)."),
        "quick": bool(args.quick), "machine": machine_info(), "numba_version": numba.__version__,
        "jax_devices": len(jax.local_devices()), "load_start": load_start, "load_sections": {},
        "xla_flags": os.environ.get("XLA_FLAGS", ""), "fused_loops": fused_loops(),
    }
    print(f"numba reference benchmark ({'quick' if args.quick else 'full'}): {os.cpu_count()} CPUs, "
          f"{len(jax.local_devices())} XLA devices, load {load_start:.2f}", flush=True)

    t0 = time.perf_counter()
    nr.rhs_loop(10, 1e-6, Y0, np.asarray(NOMINAL_THETA, dtype=float), model)  # compile (or load the cache)
    res["numba_compile_or_load_s"] = time.perf_counter() - t0

    sections = [
        ("rhs", lambda: {"rhs": bench_rhs(system, wind, atm, model, repeats)}),
        ("single", lambda: dict(zip(("single", "agreement_single", "first_calls_s"),
                                    bench_single(system, wind, atm, model, ts, repeats)))),
        ("batch", lambda: dict(zip(("batch_1core", "batch_2cores", "agreement_batch", "batch_compile_s"),
                                   bench_batch(system, wind, atm, model, ts, repeats)))),
        ("study", lambda: dict(zip(("study_1core", "study_2cores", "agreement_study", "study_compile_s"),
                                   bench_study(repeats)))),
    ]
    for name, fn in sections:
        t0 = time.perf_counter()
        res.update(fn())
        res["load_sections"][name] = _load()
        print(f"  {name}: {time.perf_counter() - t0:.1f} s, load {_load():.2f}", flush=True)
    res["numba_threading_layer"] = nr.threading_layer()
    res["rows"] = build_rows(res)
    res["targets"] = targets(res["rows"])
    res["load_end"] = _load()
    write_results(args.out, "numba_reference", res, to_markdown(res), quick=args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
