"""The SPSA-vs-autodiff comparison: summary numbers, table, plot, run folder."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Mapping

import matplotlib.pyplot as plt
import numpy as np

from .._io import clean_json  # noqa: E402,F401 (imported from here by the diagnosis report)
from ._study_report import _alpha_t, _load_truth, effective_cd  # noqa: E402

#: Parameters the position/velocity data identify (Table 1 and the study): the effective
#: drag and the initial position and descent rate.
IDENTIFIABLE = ("X0", "Y0", "Z0", "w0")


def compare_summary(result, truth: Mapping | str | None = None) -> dict:
    """The numbers of ``compare.json`` (stable keys).

    Per method: median and quartiles of the final cost, success rate (final cost within
    ``success_rtol`` of the best found by any method), failed starts, wall and compile time,
    median evaluations (simulation-equivalents), time and evaluations to reach the SPSA
    study's median final cost, and -- with a truth file -- the error of the effective drag
    coefficient and of the identifiable initial conditions.
    """
    truth = _load_truth(truth)[0]
    sp = result.space
    target = result.spsa_target
    best = result.best_cost
    theta_true = None
    if truth is not None:
        tv = {**{k: float(v) for k, v in truth.get("params", {}).items()},
              **{k: float(v) for k, v in truth.get("y0", {}).items()}}
        theta_true = sp.vector({n: tv[n] for n in sp.names if n in tv})
    # alpha_T along the best fit (the truth is unknown to a user)
    runs = list(result.runs.values())
    i_best = int(np.argmin([np.nanmin(np.where(np.isfinite(r.final_cost), r.final_cost, np.inf)) for r in runs]))
    rb = runs[i_best]
    z_best = rb.z_final[int(np.argmin(np.where(np.isfinite(rb.final_cost), rb.final_cost, np.inf)))]
    th_best = np.asarray(sp.from_normalised(z_best))
    traj = result.cost.predict(th_best)
    _, _, effects = sp.assemble(th_best, result.cost.fixed, result.cost.effects)
    alpha = np.asarray(_alpha_t(traj.ts, traj.states, result.cost.system, result.cost.wind,
                                result.cost.atmosphere, effects))
    alpha_typ = float(np.median(np.abs(alpha)))

    methods = {}
    for m, r in result.runs.items():
        fin = r.final_cost
        ok = np.isfinite(fin)
        q = np.percentile(fin[ok], [25, 50, 75]) if ok.any() else [math.inf] * 3
        theta = np.asarray(sp.from_normalised(r.z_final))
        entry = {
            "label": r.label,
            "final_cost": {"q25": float(q[0]), "median": float(q[1]), "q75": float(q[2]),
                           "min": float(fin[ok].min()) if ok.any() else math.inf},
            "success_rate": result.success_rate(m),
            "n_failed": int(np.sum(~ok)),
            "wall_s": r.wall_s, "compile_s": r.compile_s, "steady_s": float(r.time_s[-1]),
            "evaluations_median": float(np.median(r.evaluations[:, -1])),
            "time_to_spsa_median_s": r.time_to_reach(target) if target is not None else None,
            "time_to_within_10pct_of_best_s": r.time_to_reach(1.1 * best),
            "evaluations_to_spsa_median": r.evaluations_to_reach(target) if target is not None else None,
            "stop_reasons": {s: int(n) for s, n in zip(*np.unique(np.asarray(r.stop), return_counts=True))},
            "median_curve": {"time_s": r.time_s.tolist(), "evaluations": np.median(r.evaluations, axis=0).tolist(),
                             "cost": r.median_curve().tolist()},
            "effective_cd_median": float(np.median(effective_cd(result, theta[ok], alpha_typ))) if ok.any() else None,
        }
        if theta_true is not None:
            cd_true = float(effective_cd(result, theta_true, alpha_typ))
            err = {"effective_cd_rel": float(np.median(np.abs(effective_cd(result, theta[ok], alpha_typ) / cd_true - 1)))}
            for n in IDENTIFIABLE:
                if n in sp.names:
                    j = sp.index(n)
                    err[n] = float(np.median(np.abs(theta[ok, j] - theta_true[j])))
            entry["median_abs_error_vs_truth"] = err
        methods[m] = entry
    spsa_wall = result.runs["spsa-paper"].wall_s if "spsa-paper" in result.runs else None
    for m, e in methods.items():
        t = e["time_to_spsa_median_s"]
        r = result.runs[m]
        e["time_to_spsa_median_incl_compile_s"] = (t + r.compile_s) if t is not None else None
        t10 = e["time_to_within_10pct_of_best_s"]
        e["time_to_within_10pct_of_best_incl_compile_s"] = (t10 + r.compile_s) if t10 is not None else None
        e["fraction_of_spsa_wall"] = (e["time_to_spsa_median_incl_compile_s"] / spsa_wall
                                      if (t is not None and spsa_wall) else None)
    auto = {m: e for m, e in methods.items() if not m.startswith("spsa") and e["time_to_spsa_median_s"] is not None}
    winner = min(auto, key=lambda m: auto[m]["time_to_spsa_median_incl_compile_s"]) if auto else None
    reach = {m: e for m, e in methods.items() if e["time_to_within_10pct_of_best_incl_compile_s"] is not None}
    winner10 = min(reach, key=lambda m: reach[m]["time_to_within_10pct_of_best_incl_compile_s"]) if reach else None
    return {
        "config": {"methods": list(result.config.methods), "n_starts": result.config.n_starts,
                   "seed": result.config.seed, "spsa_iterations": result.config.spsa_iterations,
                   "adam_max_iterations": result.config.adam.max_iterations,
                   "lbfgs_max_iterations": result.config.lbfgs.max_iterations,
                   "lm_max_iterations": result.config.lm.max_iterations,
                   "success_rtol": result.config.success_rtol, "channels": list(result.config.channels)},
        "simulation_equivalents": result.equivalents,
        "best_cost": best,
        "spsa_median_final_cost": target,
        "spsa_paper_wall_s": spsa_wall,
        "alpha_T_typical_rad": alpha_typ,
        "fastest_autodiff_to_spsa_median": winner,
        "fastest_to_within_10pct_of_best": winner10,
        "methods": methods,
    }


def _fmt(x, spec=".4g"):
    if x is None:
        return "-"
    if isinstance(x, float) and not math.isfinite(x):
        return "inf"
    return format(x, spec)


def compare_table(summary: dict) -> str:
    """A markdown table of the comparison."""
    has_truth = any("median_abs_error_vs_truth" in e for e in summary["methods"].values())
    head = ["method", "median final cost", "quartiles", "success", "failed", "median evals (sim-eq.)",
            "wall s (compile)", "s to SPSA median (incl. compile)", "s to 1.1 x best (incl. compile)"]
    if has_truth:
        head += ["|C_d,eff err|", "|Z0 err| m"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, e in summary["methods"].items():
        fc = e["final_cost"]
        row = [e["label"], _fmt(fc["median"]), f"{_fmt(fc['q25'])} - {_fmt(fc['q75'])}",
               f"{100 * e['success_rate']:.0f} %", str(e["n_failed"]), _fmt(e["evaluations_median"], ".0f"),
               f"{e['wall_s']:.1f} ({e['compile_s']:.1f})",
               f"{_fmt(e['time_to_spsa_median_s'], '.2f')} ({_fmt(e['time_to_spsa_median_incl_compile_s'], '.1f')})",
               f"{_fmt(e['time_to_within_10pct_of_best_s'], '.2f')} "
               f"({_fmt(e['time_to_within_10pct_of_best_incl_compile_s'], '.1f')})"]
        if has_truth:
            err = e.get("median_abs_error_vs_truth", {})
            row += [f"{100 * err['effective_cd_rel']:.2f} %" if "effective_cd_rel" in err else "-",
                    _fmt(err.get("Z0"), ".3g")]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def plot_compare(result, noise_floor: float | None = None):
    """Median cost (quartile bands) of every method against steady wall time and against
    simulation-equivalents."""
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8))
    for r in result.runs.values():
        c = np.where(np.isfinite(r.cost), r.cost, np.nan)
        med = np.nanmedian(c, axis=0)
        q25, q75 = np.nanpercentile(c, 25, axis=0), np.nanpercentile(c, 75, axis=0)
        ev = np.median(r.evaluations, axis=0)
        for ax, x in ((axes[0], r.time_s), (axes[1], ev)):
            (line,) = ax.plot(x, med, label=r.label, lw=1.6)
            ax.fill_between(x, q25, q75, color=line.get_color(), alpha=0.18, lw=0)
    target = result.spsa_target
    for ax in axes:
        if target is not None:
            ax.axhline(target, color="k", ls=":", lw=1, label="SPSA study median final cost")
        if noise_floor is not None:
            ax.axhline(noise_floor, color="grey", ls="--", lw=1, label="noise floor")
        ax.set_yscale("log")
        ax.set_ylabel("best cost so far H (median, quartile band)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_xscale("log")
    axes[0].set_xlabel("steady wall time [s] (compile excluded; all starts in one batch)")
    axes[1].set_xscale("log")
    axes[1].set_xlabel("model evaluations per start [measured simulation-equivalents]")
    axes[1].legend(fontsize=8, loc="upper right")
    fig.suptitle(f"SPSA vs autodiff: {result.config.n_starts} starts, same data, same initial guesses")
    fig.tight_layout()
    return fig


#: Every file :func:`write_compare_run` writes (removed first when a folder is reused).
RUN_FILES = ("compare.json", "summary.json", "costs.csv", "compare.md", "figures/compare.png")


def write_compare_run(result, out, truth: Mapping | str | None = None, *, status: str = "complete",
                      status_reason: str | None = None, not_run=(), signals=None,
                      tool: str = "parasim_jax.report.write_compare_run") -> dict:
    """Write the comparison's run folder, the numbers first: ``compare.json`` (also as
    ``summary.json``, the run-folder contract's name) and ``costs.csv``, then
    ``figures/compare.png``, then ``compare.md``; returns the summary.

    Every file is written under a temporary name and renamed; the files of an earlier run
    (:data:`RUN_FILES`) are removed first; a figure that fails is listed under
    ``figures_failed`` (the numbers are kept). ``status`` is ``"complete"`` or
    ``"interrupted"`` (``not_run``: the methods that did not finish, in
    ``methods_not_run``); ``signals`` (a :class:`~parasim_jax._interrupt.StopSignals`) are held
    while the numbers are written.
    """
    from .._interrupt import NoSignals
    from .._io import (STATUSES, atomic_write_json, atomic_write_text, clear_run_folder, figures_failed_markdown,
                       run_header, save_figures)

    if status not in STATUSES:
        raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
    out = Path(out)
    guard = NoSignals() if signals is None else signals
    with guard.hold():
        out.mkdir(parents=True, exist_ok=True)
        clear_run_folder(out, RUN_FILES)
        truth_d = _load_truth(truth)[0]
        s = {**run_header(tool), **compare_summary(result, truth_d)}
        floor = None
        if truth_d is not None:
            from ..data._synthetic import noise_floor

            weights = dict(zip(result.cost.channels, map(float, np.asarray(result.cost.weights))))
            floor = noise_floor(truth_d, weights, int(np.asarray(result.cost.ts).shape[0]),
                                channels=result.cost.channels)
            s["noise_floor"] = floor
            for e in s["methods"].values():
                e["median_final_cost_over_noise_floor"] = e["final_cost"]["median"] / floor
        s["status"], s["status_reason"], s["methods_not_run"] = status, status_reason, list(not_run)
        s["figures_failed"] = {}

        def write_json():
            for name in ("compare.json", "summary.json"):
                atomic_write_json(out / name, s)

        write_json()
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(["method", "start", "final_cost", "evaluations", "stop"])
        for m, r in result.runs.items():
            for i in range(len(r.final_cost)):
                w.writerow([m, i, repr(float(r.final_cost[i])), repr(float(r.evaluations[i, -1])), r.stop[i]])
        atomic_write_text(out / "costs.csv", buf.getvalue())
    _, failed = save_figures(out / "figures", {"compare": lambda: plot_compare(result, floor)}, signals=guard, dpi=120)
    with guard.hold():
        if failed:
            s["figures_failed"] = failed
            if s["status"] == "complete" and any(v == "skipped: interrupted" for v in failed.values()):
                s["status"], s["status_reason"] = "interrupted", "interrupted while drawing the figure"
            write_json()
        try:
            text = _compare_markdown(result, s, floor, failed)
        except Exception as e:  # noqa: BLE001 -- the report never loses the numbers
            s["figures_failed"]["report"] = f"{type(e).__name__}: {e}"
            write_json()
            text = f"# SPSA vs autodiff estimators\n\nThe report failed ({type(e).__name__}: {e}); the numbers are in compare.json.\n"
        atomic_write_text(out / "compare.md", text + figures_failed_markdown(failed))
    return s


def _compare_markdown(result, s: dict, floor, failed) -> str:
    eq = s["simulation_equivalents"]
    lines = ["# SPSA vs autodiff estimators", ""]
    if s["status"] != "complete":
        lines += [f"**Interrupted: {s['status_reason']}.** The table holds the methods that finished.", ""]
    lines += [
        f"{result.config.n_starts} starts (seed {result.config.seed}), the same initial guesses for every method.",
        "", compare_table(s), "",
        f"- Best cost found by any method: {s['best_cost']:.6g}; success = final cost within "
        f"{100 * result.config.success_rtol:.0f} % of it.",
        f"- SPSA study's median final cost (paper gains): {_fmt(s['spsa_median_final_cost'], '.6g')}; "
        f"SPSA wall time {_fmt(s['spsa_paper_wall_s'], '.1f')} s.",
        f"- Simulation-equivalents, measured on a batch of {eq['batch']}: one gradient = "
        f"{eq['grad_equivalents']:.2f} evaluations ({1e3 * eq['t_grad_s']:.0f} ms vs {1e3 * eq['t_eval_s']:.0f} ms), "
        f"one Jacobian = {eq['jac_equivalents']:.2f} ({1e3 * eq['t_jac_s']:.0f} ms).",
    ]
    if floor is not None:
        lines.append(f"- Noise floor (expected cost of the true model): {floor:.6g}.")
    w = s["fastest_autodiff_to_spsa_median"]
    if w is not None:
        e = s["methods"][w]
        lines.append(f"- Fastest autodiff method to the SPSA median: **{e['label']}**, "
                     f"{e['time_to_spsa_median_incl_compile_s']:.1f} s including compile "
                     f"({100 * e['fraction_of_spsa_wall']:.1f} % of SPSA's wall time).")
    w10 = s["fastest_to_within_10pct_of_best"]
    if w10 is not None:
        e = s["methods"][w10]
        lines.append(f"- Fastest method to a median cost within 10 % of the best: **{e['label']}**, "
                     f"{e['time_to_within_10pct_of_best_incl_compile_s']:.1f} s including compile.")
    else:
        lines.append("- No method's median start came within 10 % of the best cost.")
    if "compare" not in failed:
        lines += ["", "![compare](figures/compare.png)"]
    lines += ["",
              "How to read it: the left panel is what a user waits for (compile excluded, see the table for it); "
              "the right panel is the work per start, with a gradient or Jacobian counted as the measured "
              "number of cost evaluations it costs. Pick the method whose median curve reaches a low cost "
              "first and whose success rate is high."]
    return "\n".join(lines) + "\n"
