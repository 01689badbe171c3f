"""Peer check of parasim_jax.estimate's SPSA against noisyopt.minimizeSPSA (v0.2.3).

Problem: Spall's skewed quartic, p = 10, B = triu(ones(p, p)) / p,
    L(theta) = theta' B' B theta + 0.1 sum((B theta)^3) + 0.01 sum((B theta)^4),
theta0 = ones (L = 4.177833), minimum L = 0 at theta = 0. No noise, no bounds, no blocking.

Gains (identical for both): noisyopt uses a_k = a / (k + 1 + 0.01 niter)^alpha and
c_k = c / (k + 1)^gamma for k = 0 .. niter-1, which is ours (a / (A + k)^alpha, c / k^gamma,
k = 1 .. niter) with A = 0.01 niter. The configurations below were chosen so that the final
losses spread (neither diverging nor all near 0).

noisyopt runs with numpy's global seed 0 .. n-1 (paired=False: the loss is deterministic);
ours runs all seeds as ONE vmapped multistart call with keys jax.random.split(key(2024), n).
The two distributions of final losses are compared by: quantiles (25/50/75 %) with 95 %
distribution-free order-statistic CIs per sample, 99 % bootstrap CIs of the quantile
differences (should contain 0), and the two-sample Kolmogorov-Smirnov test (p > 0.01 expected).
Wall times of both are recorded (ours includes compilation; a ratio, not a target).
Sensitivity (negative controls, main configuration): ours with deliberately wrong gains
(A off by one iteration either way, a 10 % larger) against the same noisyopt sample; a test
that cannot tell these apart would not prove the conventions match.

Run:  .venv/bin/python benchmarks/spsa_peer_check.py [--seeds 400]
Writes benchmarks/results/spsa_peer_check.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, machine_info, write_json  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import jax.random as jr  # noqa: E402
import noisyopt  # noqa: E402
import scipy.stats  # noqa: E402

from parasim_jax.estimate import SPSA, GainSchedule, multistart  # noqa: E402

P = 10
B_NP = np.triu(np.ones((P, P))) / P
B = jnp.asarray(B_NP)
QS = (0.25, 0.5, 0.75)
CONFIGS = [
    dict(name="main (as tests/test_spsa.py)", niter=100, a=0.1, c=0.1, alpha=0.602, gamma=0.101),
    dict(name="larger step", niter=100, a=0.2, c=0.05, alpha=0.602, gamma=0.101),
    dict(name="longer run", niter=300, a=0.05, c=0.1, alpha=0.602, gamma=0.101),
]


def loss(theta):
    bt = B @ theta
    return bt @ bt + 0.1 * jnp.sum(bt**3) + 0.01 * jnp.sum(bt**4)


def loss_np(theta):
    bt = B_NP @ theta
    return bt @ bt + 0.1 * np.sum(bt**3) + 0.01 * np.sum(bt**4)


def order_statistic_ci(x, q, level=0.95):
    """Distribution-free CI [x_(j), x_(k)] for the q-quantile from binomial order statistics."""
    x = np.sort(x)
    n = x.size
    j = int(scipy.stats.binom.ppf((1 - level) / 2, n, q))  # 1-based rank of the lower end
    k = int(scipy.stats.binom.ppf((1 + level) / 2, n, q)) + 1
    return float(x[max(j, 1) - 1]), float(x[min(k, n) - 1])


def bootstrap_diff_ci(x, y, n_boot=4000, level=0.99, seed=0):
    rng = np.random.default_rng(seed)
    d = np.quantile(rng.choice(x, (n_boot, x.size)), QS, axis=1) - np.quantile(rng.choice(y, (n_boot, y.size)), QS, axis=1)
    return np.quantile(d, [(1 - level) / 2, (1 + level) / 2], axis=1)


def run_config(cfg, n_seeds):
    gains = {k: cfg[k] for k in ("a", "c", "alpha", "gamma")}
    t0 = time.perf_counter()
    theirs = []
    for seed in range(n_seeds):
        np.random.seed(seed)
        r = noisyopt.minimizeSPSA(loss_np, np.ones(P), niter=cfg["niter"], paired=False, **gains)
        theirs.append(loss_np(r.x))
    t_theirs = time.perf_counter() - t0
    theirs = np.asarray(theirs)

    spsa = SPSA(gains=GainSchedule(A=0.01 * cfg["niter"], **gains), num_iterations=cfg["niter"], blocking=False)
    t0 = time.perf_counter()
    res = multistart(loss, jnp.ones((n_seeds, P)), jr.split(jr.key(2024), n_seeds), spsa=spsa,
                     chunk_size=cfg["niter"], progress=False)
    ours = np.asarray(jax.block_until_ready(res.cost))
    t_ours = time.perf_counter() - t0

    lo, hi = bootstrap_diff_ci(theirs, ours)
    ks = scipy.stats.ks_2samp(theirs, ours)
    out = {"config": cfg, "n_seeds": n_seeds, "A": 0.01 * cfg["niter"],
           "wall_s": {"noisyopt_loop": t_theirs, "parasim_multistart_incl_compile": t_ours},
           "n_evaluations_ours_per_start": int(res.n_evaluations[0]),
           "ks_statistic": float(ks.statistic), "ks_pvalue": float(ks.pvalue),
           "n_nonfinite": {"noisyopt": int(np.sum(~np.isfinite(theirs))), "ours": int(np.sum(~np.isfinite(ours)))}}
    for label, x in (("noisyopt", theirs), ("parasim", ours)):
        out[label] = {
            "min": float(x.min()), "max": float(x.max()), "mean": float(x.mean()),
            "quantiles": {str(q): float(np.quantile(x, q)) for q in QS},
            "quantile_ci95": {str(q): order_statistic_ci(x, q) for q in QS},
        }
    out["quantile_diff_ci99_bootstrap"] = {str(q): [float(lo[i]), float(hi[i])] for i, q in enumerate(QS)}
    out["agree"] = bool(np.all(lo <= 0) and np.all(hi >= 0) and ks.pvalue > 0.01)
    return out


def sensitivity(cfg, n_seeds):
    """KS p-values of noisyopt (correct gains) against ours with deliberately mis-mapped gains."""
    gains = {k: cfg[k] for k in ("a", "c", "alpha", "gamma")}
    theirs = []
    for seed in range(n_seeds):
        np.random.seed(seed)
        theirs.append(loss_np(noisyopt.minimizeSPSA(loss_np, np.ones(P), niter=cfg["niter"], paired=False, **gains).x))
    theirs = np.asarray(theirs)
    A = 0.01 * cfg["niter"]
    out = []
    for label, A_wrong, a_wrong in (("A - 1 (k from 0)", A - 1, cfg["a"]), ("A + 1", A + 1, cfg["a"]),
                                    ("a x 1.1", A, 1.1 * cfg["a"])):
        spsa = SPSA(gains=GainSchedule(a=a_wrong, c=cfg["c"], A=A_wrong, alpha=cfg["alpha"], gamma=cfg["gamma"]),
                    num_iterations=cfg["niter"], blocking=False)
        res = multistart(loss, jnp.ones((n_seeds, P)), jr.split(jr.key(2024), n_seeds), spsa=spsa,
                         chunk_size=cfg["niter"], progress=False)
        ours = np.asarray(res.cost)
        out.append({"variant": label, "A": A_wrong, "a": a_wrong, "median_ours": float(np.median(ours)),
                    "median_noisyopt": float(np.median(theirs)),
                    "ks_pvalue": float(scipy.stats.ks_2samp(theirs, ours).pvalue)})
    return out


def markdown(results, info, sens):
    lines = ["# SPSA peer check: parasim_jax.estimate vs noisyopt.minimizeSPSA 0.2.3", "",
             "Spall's skewed quartic, p = 10, theta0 = ones (L = 4.177833), no bounds, no blocking; "
             "identical gains (ours with A = 0.01 niter, k from 1 = noisyopt's k from 0). "
             "Final losses over independent seeds (noisyopt: numpy seeds 0..n-1; ours: one vmapped multistart).", "",
             f"Date {info['date']}, {info['platform']}, jax {info['jax']}, {info['cpu_count']} CPUs.", ""]
    for r in results:
        c = r["config"]
        lines += [f"## {c['name']}: niter = {c['niter']}, a = {c['a']}, c = {c['c']}, alpha = {c['alpha']}, "
                  f"gamma = {c['gamma']}, A = {r['A']:g}; {r['n_seeds']} seeds each", "",
                  "| quantile | noisyopt (95 % CI) | parasim (95 % CI) | diff 99 % bootstrap CI |",
                  "|---|---|---|---|"]
        for q in map(str, QS):
            a, b = r["noisyopt"], r["parasim"]
            d = r["quantile_diff_ci99_bootstrap"][q]
            lines.append(f"| {float(q):.2f} | {a['quantiles'][q]:.4f} ({a['quantile_ci95'][q][0]:.4f}-{a['quantile_ci95'][q][1]:.4f}) "
                         f"| {b['quantiles'][q]:.4f} ({b['quantile_ci95'][q][0]:.4f}-{b['quantile_ci95'][q][1]:.4f}) "
                         f"| [{d[0]:+.4f}, {d[1]:+.4f}] |")
        lines += ["", f"min / mean / max: noisyopt {r['noisyopt']['min']:.4f} / {r['noisyopt']['mean']:.4f} / "
                  f"{r['noisyopt']['max']:.4f}; parasim {r['parasim']['min']:.4f} / {r['parasim']['mean']:.4f} / "
                  f"{r['parasim']['max']:.4f}", "",
                  f"KS two-sample: D = {r['ks_statistic']:.4f}, p = {r['ks_pvalue']:.3f}. "
                  f"Agree (all diff CIs contain 0 and p > 0.01): **{r['agree']}**.", "",
                  f"Wall time: noisyopt loop {r['wall_s']['noisyopt_loop']:.2f} s, parasim multistart "
                  f"{r['wall_s']['parasim_multistart_incl_compile']:.2f} s first call (compilation included unless already cached: gains are array leaves, so configurations with the same niter share one program) "
                  f"(ratio {r['wall_s']['noisyopt_loop'] / r['wall_s']['parasim_multistart_incl_compile']:.1f}x).", ""]
    lines += ["## Sensitivity: ours with deliberately wrong gains vs noisyopt (main configuration)", "",
              "| variant | A | a | median noisyopt | median ours | KS p |", "|---|---|---|---|---|---|"]
    lines += [f"| {v['variant']} | {v['A']:g} | {v['a']:g} | {v['median_noisyopt']:.4f} | {v['median_ours']:.4f} "
              f"| {v['ks_pvalue']:.2g} |" for v in sens]
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=400, help="seeds per implementation (default 400)")
    args = ap.parse_args()
    assert abs(loss_np(np.ones(P)) - 4.177833) < 1e-9
    info = machine_info()
    results = []
    for cfg in CONFIGS:
        r = run_config(cfg, args.seeds)
        results.append(r)
        print(f"{cfg['name']}: median noisyopt {r['noisyopt']['quantiles']['0.5']:.4f}, "
              f"parasim {r['parasim']['quantiles']['0.5']:.4f}, KS p = {r['ks_pvalue']:.3f}, agree {r['agree']}")
    sens = sensitivity(CONFIGS[0], args.seeds)
    for v in sens:
        print(f"sensitivity {v['variant']}: KS p = {v['ks_pvalue']:.2g}")
    write_json(RESULTS_DIR / "spsa_peer_check.json", {"machine": info, "results": results, "sensitivity": sens})
    (RESULTS_DIR / "spsa_peer_check.md").write_text(markdown(results, info, sens) + "\n")
    print(f"wrote {RESULTS_DIR / 'spsa_peer_check.md'}")


if __name__ == "__main__":
    main()
