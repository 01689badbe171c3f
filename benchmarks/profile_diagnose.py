"""Where ``ps.diagnose`` spends its time: wall time per stage and per call of its pieces, and
the XLA compilations (count, tracing + lowering + backend compile seconds) of each.

Usage: ``.venv/bin/python benchmarks/profile_diagnose.py [DATA.csv ...] [--warm] [--json OUT]``
(default ``data/discovery/control.csv``). ``--warm`` runs the diagnosis twice in the same
process and reports both calls (the second reuses every compiled program it can).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import functools
import json
import time
from pathlib import Path

import jax

import parasim_jax as ps
from parasim_jax.diagnose import _claims, _localise, _models, _periodic, _residuals, _search

REPO = Path(__file__).resolve().parents[1]

#: compile-time events of jax.monitoring (seconds each)
_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "/jax/core/compile/backend_compile_duration")


class Profile:
    def __init__(self):
        self.stack = ["(outside)"]
        self.wall = collections.defaultdict(float)
        self.calls = collections.Counter()
        self.compiles = collections.Counter()
        self.compile_s = collections.defaultdict(float)
        self.by_fun = collections.defaultdict(lambda: [0, 0.0])
        jax.monitoring.register_event_duration_secs_listener(self._on_event)

    def _on_event(self, event, duration, **kw):
        if event in _COMPILE_EVENTS:
            where = self.stack[-1]
            self.compile_s[where] += duration
            if event == "/jax/core/compile/backend_compile_duration":
                self.compiles[where] += 1
                self.by_fun[(where, kw.get("fun_name", "?"))][0] += 1
            self.by_fun[(where, kw.get("fun_name", "?"))][1] += duration

    @contextlib.contextmanager
    def section(self, name):
        self.stack.append(name)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            dt = time.perf_counter() - t0
            self.stack.pop()
            # exclusive time: a nested section's time is not counted in its parent
            self.wall[name] += dt
            self.calls[name] += 1
            if len(self.stack) > 1:
                self.wall[self.stack[-1]] -= dt

    def wrap(self, owner, attr, name=None, key=None):
        fn = getattr(owner, attr)

        @functools.wraps(fn)
        def wrapped(*a, **kw):
            label = name or attr
            if key is not None:
                label = f"{label}[{key(a, kw)}]"
            with self.section(label):
                return fn(*a, **kw)

        setattr(owner, attr, wrapped)

    def reset(self):
        for d in (self.wall, self.calls, self.compiles, self.compile_s, self.by_fun):
            d.clear()

    def table(self):
        rows = sorted(self.wall, key=lambda k: -self.wall[k])
        out = {k: {"wall_s": round(self.wall[k], 3), "calls": self.calls[k], "compiles": self.compiles[k],
                   "compile_s": round(self.compile_s[k], 3)} for k in rows}
        for k in self.compiles:
            if k not in out:
                out[k] = {"wall_s": 0.0, "calls": 0, "compiles": self.compiles[k], "compile_s": round(self.compile_s[k], 3)}
        return out


ITERATIONS = []  # per fit_multistart call: (desc, n_iterations of each start, chunks run)


def instrument(prof: Profile):
    CM = _search.CandidateModels
    fm = getattr(_search, "fit_multistart", None)
    if fm is not None:
        def counted(*a, **kw):
            res = fm(*a, **kw)
            ITERATIONS.append((kw.get("desc"), [int(v) for v in res.n_iterations], len(res.chunk_times) - 1))
            return res

        _search.fit_multistart = counted
    prof.wrap(CM, "fit", key=lambda a, kw: kw.get("desc", "fits"))
    prof.wrap(CM, "summarise")
    prof.wrap(CM, "predict")
    prof.wrap(CM, "score_tests")
    prof.wrap(CM, "identifiability")
    prof.wrap(CM, "whitened_jacobian")
    prof.wrap(CM, "regressors")
    prof.wrap(_models, "analyse_residuals")
    prof.wrap(_search, "tune_periods")
    prof.wrap(_search, "_periodic_residuals")
    prof.wrap(_search, "localise_fit")
    prof.wrap(_search, "_hint")
    prof.wrap(_claims, "judge")
    prof.wrap(_search, "verdict")
    prof.wrap(_localise, "localise")
    prof.wrap(_periodic, "spectral_peak")
    prof.wrap(_residuals, "ljung_box_p")
    prof.wrap(_residuals, "ccf_max_p")
    for name in ("fit_multistart", "fit_pooled"):  # the old code's driver, the new one's
        for mod in (_search, _models):
            if name in vars(mod):
                prof.wrap(mod, name)
    prof.wrap(_models, "make_pem_cost")


def load(path: str):
    if path == "real_log":
        ing = ps.ingest_log(str(REPO / "data/logs/prometheus_2022_telemetrum.csv"))
        return ing.flight, dict(system=ps.read_system(str(REPO / "data/logs/prometheus_2022_system.json")))
    return ps.read_flight_data(path), {}


def summary(diag):
    return {"found": list(diag.found), "partial": list(diag.partial), "ranking": list(diag.ranking),
            "nominal_chi2": diag.nominal.chi2, "best_chi2": diag.best_fit.chi2,
            "candidates": {k: {"lr": r.lr, "refitted": r.refit is not None, "claimable": r.claimable,
                               "chi2": None if r.refit is None else r.refit.chi2} for k, r in diag.candidates.items()},
            "verdict": diag.verdict}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data", nargs="*", default=[str(REPO / "data/discovery/control.csv")])
    ap.add_argument("--warm", action="store_true")
    ap.add_argument("--json")
    args = ap.parse_args()
    prof = Profile()
    instrument(prof)
    report = []
    for path in args.data:
        data, kw = load(path)
        for rep in range(2 if args.warm else 1):
            prof.reset()
            t0 = time.perf_counter()
            with prof.section("diagnose (rest)"):
                diag = ps.diagnose(data, progress=False, **kw)
            wall = time.perf_counter() - t0
            tab = prof.table()
            n_comp = sum(v["compiles"] for v in tab.values())
            c_s = sum(v["compile_s"] for v in tab.values())
            print(f"\n== {path} call {rep + 1}: {wall:.1f} s, {n_comp} compiles, {c_s:.1f} s compiling; "
                  f"found {diag.found}", flush=True)
            print(f"{'piece':45s} {'wall s':>8s} {'calls':>6s} {'compiles':>8s} {'compile s':>9s}")
            for k, v in tab.items():
                print(f"{k:45s} {v['wall_s']:8.2f} {v['calls']:6d} {v['compiles']:8d} {v['compile_s']:9.2f}")
            funs = sorted(prof.by_fun.items(), key=lambda kv: -kv[1][1])[:25]
            print("compiled functions (where, name): compiles, seconds")
            for (w, f), (c, sec) in funs:
                print(f"  {w:30s} {f:40s} {c:4d} {sec:7.2f}")
            for d, its, ch in ITERATIONS:
                print(f"  LM {d}: iterations {its}, chunks {ch}")
            ITERATIONS.clear()
            for e in getattr(diag.search, "fit_log", []):
                print(f"  pool {e['desc']}: {e['n_models']} models, iterations {e['iterations']}, "
                      f"{e.get('lane_iterations', '?')} lane-iterations, {e['seconds']:.1f} s")
            print("stages:", {k: round(v, 2) for k, v in diag.timings.items()})
            report.append({"data": path, "call": rep + 1, "wall_s": wall, "n_compiles": n_comp, "compile_s": c_s,
                           "pieces": tab, "compiled": [[w, f, c, sec] for (w, f), (c, sec) in prof.by_fun.items()], "stages": diag.timings, "answer": summary(diag)})
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, default=float))


if __name__ == "__main__":
    main()
