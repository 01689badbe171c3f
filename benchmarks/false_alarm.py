"""False-alarm rates of the diagnosis' residual tests at their nominal levels, by simulation
(white Gaussian residuals; issue 18).

* Ljung-Box whiteness (``analyse_residuals``' per-channel test): the old chi-squared p-value and
  the Monte Carlo calibrated one (``_stats.ljung_box_p``), n = 121 and 600 samples, L = 20 lags;
* cross-correlation (largest of 2L+1 lags): the old Bonferroni p and the new p (exact per lag, union over lags by importance sampling)
  (``_stats.ccf_max_p``), white residual against a height ramp, a random-walk wind, a white
  regressor and a periodic heading (period 15 samples);
* localisation (``_localise.localise``): one channel and coordinate (the Monte Carlo test itself)
  and the family of 6 channels x 4 coordinates (Bonferroni);
* ``_periodic.spectral_peak``: the p-value of the highest Lomb-Scargle peak.

Each rate comes with its binomial 99.9 % range for the nominal level. Usage:
``.venv/bin/python benchmarks/false_alarm.py`` (about 3 min on the 2-core machine).
Writes ``benchmarks/results/false_alarm.json`` and ``false_alarm.md``.
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.stats import binom, chi2

from _common import RESULTS_DIR, machine_info, write_results

from parasim_jax.diagnose._localise import localise
from parasim_jax.diagnose._periodic import spectral_peak
from parasim_jax.diagnose._stats import acf, ccf, ccf_max_p, ljung_box, ljung_box_p

SEED = 20261216


def _range(a, trials):
    return [float(binom.ppf(0.0005, trials, a) / trials), float(binom.ppf(0.9995, trials, a) / trials)]


def _row(test, case, level, trials, hits, method):
    rate = hits / trials
    lo, hi = _range(level, trials)
    return {"test": test, "case": case, "method": method, "level": level, "trials": trials, "rejections": int(hits),
            "rate": rate, "ratio": rate / level, "range_999": [lo, hi], "inside": bool(lo <= rate <= hi)}


def whiteness(rows, rng):
    for n, trials in ((121, 20000), (600, 6000)):
        L = min(20, n // 5)
        X = rng.standard_normal((trials, n))
        Q = np.array([ljung_box(acf(x, L), n)[0] for x in X])
        p_old = chi2.sf(Q, L)
        p_new = np.array([ljung_box_p(q, n, L) for q in Q])
        for a in (0.05, 0.01, 0.01 / 6):
            rows.append(_row("whiteness (Ljung-Box)", f"n={n}, L={L}", a, trials, np.sum(p_old < a), "chi-squared (old)"))
            rows.append(_row("whiteness (Ljung-Box)", f"n={n}, L={L}", a, trials, np.sum(p_new < a), "Monte Carlo (new)"))


def cross_correlation(rows, rng):
    n, L, trials = 121, 20, 1000
    t = np.arange(n, dtype=float)
    cases = {"height ramp": lambda: 1000.0 - 8.0 * t, "random-walk wind": lambda: np.cumsum(rng.standard_normal(n)),
             "white regressor": lambda: rng.standard_normal(n), "periodic heading": lambda: np.sin(2 * np.pi * t / 15)}
    for case, make in cases.items():
        p_old, p_new = [], []
        for _ in range(trials):
            e, u = rng.standard_normal(n), make()
            r = ccf(e, u, L)
            z = float(np.max(np.abs(r))) * math.sqrt(n)
            p_old.append(min(1.0, (2 * L + 1) * math.erfc(z / math.sqrt(2))))
            p_new.append(ccf_max_p(e, u, L)[0])
        for a in (0.05, 0.01):
            rows.append(_row("cross-correlation", f"{case}, n={n}, L={L}", a, trials, np.sum(np.array(p_old) < a),
                             "Bonferroni over lags (old)"))
            rows.append(_row("cross-correlation", f"{case}, n={n}, L={L}", a, trials, np.sum(np.array(p_new) < a),
                             "importance sampling (new)"))


def localisation(rows, rng):
    n = 121
    t = np.linspace(0.0, 120.0, n)
    for a, trials in ((0.05, 2000), (0.01, 2000)):
        hits = sum(localise(rng.standard_normal((n, 1)), [1.0], ["Zdot"], {"height": 1000 - 8 * t}, level=a)
                   .findings[0].significant for _ in range(trials))
        rows.append(_row("localisation", "1 channel x height, n=121", a, trials, hits, "Monte Carlo, n_sim=999"))
    ch = ("X", "Y", "Z", "Xdot", "Ydot", "Zdot")
    for a, trials in ((0.05, 400), (0.01, 400)):
        hits = 0
        for _ in range(trials):
            coords = {"height": 1000 - 8 * t, "time": t, "airspeed": 8 + 0.3 * rng.standard_normal(n),
                      "heading": rng.uniform(-np.pi, np.pi, n)}
            hits += bool(localise(rng.standard_normal((n, 6)), np.ones(6), ch, coords, level=a).significant())
        rows.append(_row("localisation", "family 6 channels x 4 coordinates, n=121", a, trials, hits,
                         "Bonferroni over 24 tests (at most nominal)"))


def spectral(rows, rng):
    n, trials = 121, 500
    t = np.linspace(0.0, 120.0, n)
    p = np.array([spectral_peak(t, rng.standard_normal(n), n_sim=199, seed=i)["p_value"] for i in range(trials)])
    for a in (0.05, 0.01):
        rows.append(_row("spectral_peak", "n=121 over 120 s, periods 2-60 s", a, trials, np.sum(p < a),
                         "Monte Carlo, n_sim=199"))


def main():
    rng = np.random.default_rng(SEED)
    rows, times = [], {}
    for name, fn in (("whiteness", whiteness), ("cross_correlation", cross_correlation),
                     ("localisation", localisation), ("spectral_peak", spectral)):
        t0 = time.perf_counter()
        fn(rows, rng)
        times[name] = time.perf_counter() - t0
    # the timing of localise named in the issue: 6 channels x 4 coordinates x 121 samples, new null
    n = 121
    tt = np.linspace(0.0, 120.0, n)
    coords = {"height": 1000 - 8 * tt, "time": tt, "airspeed": 8 + 0.3 * rng.standard_normal(n),
              "heading": rng.uniform(-np.pi, np.pi, n)}
    e = rng.standard_normal((n, 6))
    t0 = time.perf_counter()
    localise(e, np.ones(6), ("X", "Y", "Z", "Xdot", "Ydot", "Zdot"), coords, seed=424242)
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    localise(e, np.ones(6), ("X", "Y", "Z", "Xdot", "Ydot", "Zdot"), coords, seed=424242)
    t_cached = time.perf_counter() - t0
    res = {"machine": machine_info(), "seed": SEED, "rows": rows, "section_times_s": times,
           "localise_6x4x121_s": {"first_call_with_null": t_first, "cached_null": t_cached}}
    md = ["# False-alarm rates of the residual tests at their nominal levels", "",
          f"Machine: {res['machine']['platform']}, {res['machine']['cpu_count']} CPUs, load "
          f"{res['machine']['load_average_1_5_15']}; git {res['machine']['git_commit']} "
          f"(dirty working tree: {res['machine']['git_dirty']}); {res['machine']['date']}.", "",
          "White Gaussian residuals; `range` is the binomial 99.9 % range of the rate for a test at its "
          "nominal level. Produced by `.venv/bin/python benchmarks/false_alarm.py`.", "",
          "| test | case | method | level | trials | rate | rate/level | 99.9 % range | inside |",
          "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['test']} | {r['case']} | {r['method']} | {r['level']:.4g} | {r['trials']} | {r['rate']:.4f} | "
                  f"{r['ratio']:.2f} | {r['range_999'][0]:.4f}-{r['range_999'][1]:.4f} | {'yes' if r['inside'] else 'no'} |")
    md += ["", f"localise, 6 channels x 4 coordinates x 121 samples, n_sim=999: {t_first:.2f} s with the null "
           f"simulated, {t_cached:.3f} s with it cached.", "",
           "Section times [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in times.items()), ""]
    write_results(RESULTS_DIR, "false_alarm", res, "\n".join(md))


if __name__ == "__main__":
    main()
