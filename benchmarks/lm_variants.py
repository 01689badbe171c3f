"""Levenberg-Marquardt two ways on the paper's 19-parameter PEM fit, and scipy's optimum beside them.

``LeastSquaresFit()`` solves ordinary least squares with optimistix's ``LevenbergMarquardt``
(QR of the Jacobian); ``LeastSquaresFit(normal_equations=True)`` with the iteration written in
``estimate/_gradient.py`` for the robust losses (one forward-mode Jacobian per step, the damped
normal equations). Both run the diagnosis's settings (``ftol = 1e-4`` over 3 accepted steps,
at most 40 steps) from the same 4 starts of the diagnosis's nominal fit (the nominal model
and three with theta_1..7 drawn uniformly in the box), batched as ``fit_multistart`` batches them.

Each variant runs in a fresh process with no persistent compilation cache: call 1 (cold,
compiles included), call 2 (the same process, warm). The independent yardstick is scipy's
``least_squares`` (trust-region reflective, tolerances 1e-12, the same residuals and a
jitted forward-mode Jacobian) from the same starts: each variant's final cost is reported
relative to scipy's from that start.

Run:  python benchmarks/lm_variants.py [--data PATH ...]   (writes benchmarks/results/lm_variants.{json,md})
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

VARIANTS = ("optimistix", "normal_equations")
DEFAULT_DATA = ("data/discovery/control.csv", "data/hidden_effects/wind_shear.csv")


def _starts(space, n=4, seed=0):
    import numpy as np

    z0 = np.tile(np.asarray(space.to_normalised(space.nominal)), (n, 1))
    z0[1:, :7] = np.random.default_rng(seed).uniform(0.05, 0.95, (n - 1, 7))
    return z0


def _problem(path):
    import parasim_jax as ps

    data = ps.read_flight_data(REPO / path)
    space = ps.paper_parameters(data)
    return ps.make_pem_cost(data, space), space


def child(variant: str, path: str) -> dict:
    """One variant on one dataset, two calls in this process."""
    import jax
    import numpy as np

    import parasim_jax as ps
    from parasim_jax.estimate._gradient import LeastSquaresFit

    cost, space = _problem(path)
    est = LeastSquaresFit(max_iterations=40, ftol=1e-4, patience=3, patience_counts_rejected=False,
                          normal_equations=variant == "normal_equations")
    z0 = _starts(space)
    calls = []
    for _ in range(2):
        t0 = time.perf_counter()
        r = ps.fit_multistart(est, cost.normalised_residuals, z0, progress=False, chunk_size=10)
        jax.block_until_ready(r.cost)
        calls.append({"wall_s": time.perf_counter() - t0, "cost": np.asarray(r.cost).tolist(),
                      "iterations": np.asarray(r.n_iterations).tolist(), "stop": np.asarray(r.stop).tolist()})
    assert calls[0]["cost"] == calls[1]["cost"], "the two calls differ"
    return {"variant": variant, "data": path, "cold_s": calls[0]["wall_s"], "warm_s": calls[1]["wall_s"],
            "cost": calls[1]["cost"], "iterations": calls[1]["iterations"], "stop": calls[1]["stop"]}


def diagnose_child(variant: str, path: str) -> dict:
    """The default diagnosis of ``path`` with the diagnosis's fits on ``variant``."""
    import parasim_jax as ps
    from parasim_jax.data._synthetic import noise_floor
    from parasim_jax.diagnose import _models

    if variant == "normal_equations":
        plain = _models.LeastSquaresFit
        _models.LeastSquaresFit = lambda **kw: plain(**kw, normal_equations=True)
    data = ps.read_flight_data(REPO / path)
    truth = ps.read_truth((REPO / path).with_suffix(".truth.json"))
    t0 = time.perf_counter()
    diag = ps.diagnose(data, progress=False)
    wall = time.perf_counter() - t0
    floor = noise_floor(truth, diag.search.pem_weights, len(diag.nominal.residuals.t))
    return {"variant": variant, "data": path, "wall_s": wall, "found": diag.found,
            "nominal_over_floor": diag.nominal.pem_cost / floor,
            "best_over_floor": diag.best_fit.pem_cost / floor, "best_white": bool(diag.best_fit.residuals.passes),
            "refit_over_floor": {k: r.refit.pem_cost / floor for k, r in diag.candidates.items() if r.refit is not None}}


def scipy_reference(path: str) -> list[float]:
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np
    from scipy.optimize import least_squares

    cost, space = _problem(path)
    f = eqx.filter_jit(lambda z: cost.normalised_residuals(z))
    jac = eqx.filter_jit(jax.jacfwd(lambda z: cost.normalised_residuals(z)))
    out = []
    for z0 in np.clip(_starts(space), 1e-12, 1 - 1e-12):  # scipy refuses a start on the box's edge
        res = least_squares(lambda z: np.asarray(f(jnp.asarray(z))), z0, jac=lambda z: np.asarray(jac(jnp.asarray(z))),
                            bounds=(0.0, 1.0), method="trf", ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=400)
        out.append(float(np.sum(res.fun**2)))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="*", default=list(DEFAULT_DATA))
    ap.add_argument("--diagnose", nargs="*", default=["data/discovery/coning.csv"],
                    help="also run the default diagnosis of these synthetic flights with each variant")
    ap.add_argument("--child", nargs=2, metavar=("VARIANT", "DATA"), help=argparse.SUPPRESS)
    ap.add_argument("--diagnose-child", nargs=2, metavar=("VARIANT", "DATA"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(*args.child)))
        return
    if args.diagnose_child:
        print(json.dumps(diagnose_child(*args.diagnose_child)))
        return
    from _common import RESULTS_DIR, machine_info, write_json

    env = {**os.environ, "PARASIM_JAX_CACHE": "0"}
    rows, refs = [], {}
    for path in args.data:
        for v in VARIANTS:
            p = subprocess.run([sys.executable, __file__, "--child", v, path], capture_output=True, text=True, env=env,
                               check=True)
            rows.append(json.loads(p.stdout.strip().splitlines()[-1]))
            print(f"{path} {v}: cold {rows[-1]['cold_s']:.1f} s, warm {rows[-1]['warm_s']:.1f} s", flush=True)
        refs[path] = scipy_reference(path)
    diags = []
    for path in args.diagnose:
        for v in VARIANTS:
            p = subprocess.run([sys.executable, __file__, "--diagnose-child", v, path], capture_output=True, text=True,
                               env=env, check=True)
            diags.append(json.loads(p.stdout.strip().splitlines()[-1]))
            print(f"diagnose {path} {v}: {diags[-1]['wall_s']:.1f} s, found {diags[-1]['found']}", flush=True)
    info = machine_info()
    res = {"machine": info, "command": "python benchmarks/lm_variants.py", "rows": rows, "scipy_cost": refs,
           "diagnoses": diags}
    md = ["# Levenberg-Marquardt: optimistix's against the normal equations, scipy's optimum beside them\n",
          f"Machine: {info['platform']}, {info['cpu_count']} cores, load {info['load_average_1_5_15']}; commit "
          f"{info['git_commit'][:10]} (dirty: {info['git_dirty']}); {info['date']}. Command: `{res['command']}`. "
          "Each variant in a fresh process with no compilation cache: cold = call 1 (compiles included), "
          "warm = call 2. 4 starts batched, the diagnosis's stopping rule (ftol 1e-4 over 3 accepted steps, "
          "<= 40 steps). Cost / scipy: the final cost over scipy least_squares' (trf, tol 1e-12) from the same "
          "start.\n",
          "| data | variant | cold s | warm s | steps per start | cost / scipy per start |",
          "|---|---|---|---|---|---|"]
    for r in rows:
        rel = ", ".join(f"{c / s:.5f}" for c, s in zip(r["cost"], refs[r["data"]]))
        md.append(f"| {Path(r['data']).stem} | {r['variant']} | {r['cold_s']:.1f} | {r['warm_s']:.1f} | "
                  f"{', '.join(map(str, r['iterations']))} | {rel} |")
    if diags:
        md += ["", "## The default diagnosis with each variant (cold, no compilation cache)", "",
               "| data | variant | wall s | found | nominal / floor | best model / floor | best white | "
               "refits / floor |", "|---|---|---|---|---|---|---|---|"]
        for d in diags:
            refit = ", ".join(f"{k} {v:.3f}" for k, v in d["refit_over_floor"].items())
            md.append(f"| {Path(d['data']).stem} | {d['variant']} | {d['wall_s']:.1f} | {', '.join(d['found']) or '-'} | "
                      f"{d['nominal_over_floor']:.2f} | {d['best_over_floor']:.3f} | {d['best_white']} | {refit} |")
    md = "\n".join(md) + "\n"
    print(md)
    write_json(RESULTS_DIR / "lm_variants.json", res)
    (RESULTS_DIR / "lm_variants.md").write_text(md)


if __name__ == "__main__":
    main()
