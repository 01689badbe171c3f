"""The run folder of the multistart SPSA study and its report text (the paper's Table 1 and Figs 9-24).

:func:`write_study_run` writes the whole folder: ``summary.json``, ``table1.csv``,
``starts.csv``, ``figures/*.png`` and ``report.md``. Its numbers come from the estimate layer
(``parasim_jax.estimate._study_summary``: :func:`study_summary`, :func:`median_model`, ...),
its figures from ``report/_study_plots.py`` (the ``plot_*`` functions); both are re-exported
here, where they lived before, so ``report._study_report.<name>`` keeps working.

The "median model" of the paper is the single parameter vector made of the per-parameter
medians of the inlier estimates (:meth:`StudyResult.median_theta`); Figs 10-24 show it.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
from pathlib import Path
from typing import Mapping

import numpy as np

from ..data._flightdata import MIN_SAMPLES as MIN_SAMPLES  # the minimum of wind_error_xcorr (and of the reader)
from ..data._synthetic import read_truth
from ..estimate._gradient import STOP_INTERRUPTED, STOP_MESSAGES
from ..estimate._xcorr import CrossCorrelation as CrossCorrelation, cross_correlation as cross_correlation
from ..estimate._study import PAPER_TABLE1, TABLE1_LABELS, StudyResult, outlier_threshold as outlier_threshold
from ..estimate._study_summary import (
    _alpha_t as _alpha_t,
    alpha_t_series as alpha_t_series,
    check_study,
    cost_history as cost_history,
    effective_cd as effective_cd,
    median_model as median_model,
    model_theta as model_theta,
    polish_summary,
    start_rows,
    study_summary as study_summary,
    wind_error_xcorr as wind_error_xcorr,
)
from ._study_plots import (
    PARACHUTE_LENGTH_M as PARACHUTE_LENGTH_M,
    plot_convergence as plot_convergence,
    plot_cost_histogram as plot_cost_histogram,
    plot_errors as plot_errors,
    plot_fit as plot_fit,
    plot_ground_track_fit as plot_ground_track_fit,
    plot_trajectory_3d_fit as plot_trajectory_3d_fit,
    plot_wind_error_xcorr as plot_wind_error_xcorr,
)

SCHEMA_VERSION = 1
#: Run-folder figures, in report order (file name stem -> what it shows).
FIGURES = {
    "fig09_cost_histogram": "Fig. 9: final cost of every start",
    "fig10_15_fit": "Figs 10-15: measured vs simulated positions and velocities",
    "fig16_ground_track": "Fig. 16: trajectory in the horizontal plane",
    "fig17_trajectory_3d": "Fig. 17: 3-D trajectory",
    "fig18_23_errors": "Figs 18-23: output errors",
    "fig24_wind_error_xcorr": "Fig. 24: cross-correlation of X-wind and X-position error",
    "convergence": "Convergence of the starts",
}
#: Top-level keys of ``summary.json``, in order (stable; new keys are appended).
SUMMARY_KEYS = (
    "schema_version", "tool", "created_utc", "parasim_jax_version", "data", "config", "parameter_space",
    "starts", "outlier_rule", "n_outliers", "median_theta", "table1", "paper_table1", "effective_cd",
    "noise_floor", "truth", "n_evaluations_total", "wall_s", "compile_s", "run_s", "files", "extra",
    "completed_iterations", "polish", "status", "status_reason", "figures_failed",
)
STARTS_CSV_FIXED = ("index", "outlier", "initial_cost", "final_cost", "n_evaluations", "n_blocked",
                    "effective_cd_initial", "effective_cd_final")
TABLE1_CSV_COLUMNS = (
    "parameter", "label",
    "initial_mean", "initial_median", "initial_std", "estimate_mean", "estimate_median", "estimate_std",
    "paper_initial_mean", "paper_initial_median", "paper_initial_std",
    "paper_estimate_mean", "paper_estimate_median", "paper_estimate_std",
)
# STD(estimate) / STD(initial) below this: the data pinned the parameter down (report wording).
IDENTIFIED_STD_RATIO = 0.7


# --- the run folder --------------------------------------------------------------------------


def _load_truth(truth):
    if truth is None or isinstance(truth, Mapping):
        return truth, None
    return read_truth(truth), str(Path(truth).resolve())


def _paper_table1() -> dict:
    out = {}
    for n, (ini, est) in PAPER_TABLE1.items():
        out[n] = {"label": TABLE1_LABELS[n], "initial": dict(zip(("mean", "median", "std"), ini)),
                  "estimate": dict(zip(("mean", "median", "std"), est))}
    return out


def _config_dict(config) -> dict:
    d = dataclasses.asdict(config)
    out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}
    out["preset"] = config.preset()  # "recommended" (the default), "paper" (--paper) or "custom"
    return out


def _fmt(x, p=4):
    return "n/a" if x is None else f"{x:.{p}g}"


def _gain_diagnosis(s: dict) -> list[str]:
    """Plain words on whether SPSA's gain ``a`` suited this cost (from the blocked-step counts)."""
    n_it = max(int(s["completed_iterations"]), 1)
    blocked = np.array([st["n_blocked"] for st in s["starts"]], dtype=float) / n_it
    if not s["config"]["blocking"] or blocked.size == 0:
        return []
    line = (f"- blocked steps: {100 * blocked.mean():.0f} % of all iterations on average; "
            f"{int((blocked >= 0.99).sum())} of {blocked.size} starts never moved")
    if blocked.mean() > 0.5:
        words = ("**Most steps were rejected by blocking: the gain `a` is too large for this cost in normalised "
                 "units, so the starts barely move and SPSA's estimates mostly repeat the initial guesses.")
        if s["config"].get("calibrate"):
            return [line, "", words + " Calibration was on: a shorter `--target-step` gives a smaller `a`.**"]
        if s.get("polish") is not None:
            return [line, "", words + " The Levenberg-Marquardt polish after SPSA did the descent (below).**"]
        return [line, "", words + " Rerun without `--paper` (the default calibrates `a` by Spall's rule and "
                "polishes every start by Levenberg-Marquardt), or add `--calibrate`.**"]
    return [line]


_PRESET_WORDS = {
    "recommended": "the recommended settings (the default): the paper's 40 starts x 100 SPSA iterations with Spall's "
                   "calibrated gain instead of the paper's a = 1, then a short Levenberg-Marquardt polish of every start. "
                   "`--paper` runs the paper's literal settings (a = 1, no calibration, no polish), whose steps are "
                   "mostly blocked on this cost so that the starts end far above the noise floor; SPSA's own end point "
                   "is reported beside the polished one below",
    "paper": "the paper's literal settings (`--paper`). Without `--paper` the default calibrates the gain and "
             "polishes every start by Levenberg-Marquardt, which takes the starts to the noise floor",
    "custom": "custom settings (neither the default nor `--paper`)",
}


def _preset_line(s: dict) -> list[str]:
    preset = s["config"].get("preset")
    return [] if preset is None else [f"- settings: {_PRESET_WORDS[preset]}"]


def _interrupted_lines(s: dict) -> list[str]:
    done, asked = s["completed_iterations"], s["config"]["n_iterations"]
    if s.get("status") == "failed":
        return [f"**The study failed: {s['status_reason']}.**", ""]
    if done < asked:
        return [f"**Interrupted after {done} of {asked} iterations** (Ctrl-C or SIGTERM): everything below describes the "
                "estimates at that point, not a finished study.", ""]
    pol = s["polish"]
    if pol is not None and STOP_MESSAGES[STOP_INTERRUPTED] in pol["stop"]:
        return ["**The polish was interrupted** (Ctrl-C or SIGTERM): the estimates below are Levenberg-Marquardt's best "
                "points when it stopped.", ""]
    if s.get("status") == "interrupted":
        return [f"**Interrupted: {s['status_reason']}.**", ""]
    return []


def _polish_lines(s: dict) -> list[str]:
    pol = s["polish"]
    if pol is None:
        return []
    its = np.asarray(pol["iterations"])
    line = (f"- polish: after SPSA, every start refined by Levenberg-Marquardt (at most {pol['max_iterations']} "
            f"iterations, exact Jacobians by forward-mode autodiff): median {np.median(its):.0f} iterations "
            f"(max {its.max()}), {pol['wall_s']:.1f} s. The estimates, costs and outliers below are the polished ones")
    r = (pol["spsa_final_cost_ratio"] or {}).get("realised")
    if r is not None:
        line += (f"; SPSA's own final cost / realised floor over the same inliers: median {r['median']:.3g} "
                 f"(max {r['max']:.3g}), {r['fraction_within_10_percent']:.0%} within 10 %")
    return [line + "."]


def _report_text(s: dict, figures: dict) -> str:
    cfg, data = s["config"], s["data"]
    n_starts = len(s["starts"])
    n_out = s["n_outliers"]
    lines = [
        "# SPSA parameter-estimation study",
        "",
        f"Created {s['created_utc']} by `{s['tool']}` (parasim_jax {s['parasim_jax_version']}). "
        "Follows the Results section of Kothandaraman & Rotea (2005): Table 1 and Figs 9-24.",
        "",
        "## What was run",
        "",
        *_interrupted_lines(s),
        f"- data: `{data['name']}` ({data['n_samples']} samples, t = {data['t0']:g}..{data['t1']:g} s"
        + (f", `{data['path']}`" if data.get("path") else "") + ")",
        f"- cost: PEM (Eqns 20-22) on channels {', '.join(cfg['channels'])}; "
        f"{len(s['parameter_space'])} parameters estimated (Eqn 19), optimised in the normalised box [0, 1]",
        f"- SPSA: {n_starts} starts x {cfg['n_iterations']} iterations, seed {cfg['seed']}; gains a = {cfg['a']:g}, "
        f"c = {cfg['c']:g}, A = {cfg['A']:g}, alpha = {cfg['alpha']:g}, gamma = {cfg['gamma']:g}; "
        f"blocking {'on' if cfg['blocking'] else 'off'}; calibration "
        + (f"on (target step {cfg['target_step']:g})" if cfg["calibrate"] else "off")
        + f"; averaging {cfg['averaging'] or 'none'}"
        + (f"; {cfg['gradient_averages']} gradient estimates averaged per iteration"
           if cfg.get("gradient_averages", 1) > 1 else "")
        + (f"; diagonal curvature scaling every {cfg['rescale_every']} iterations (rho = {cfg['rescale_rho']:g}, "
           f"scales at most {cfg['rescale_max']:g})" if cfg.get("rescale_every") else ""),
        *_preset_line(s),
        f"- {s['n_evaluations_total']} cost evaluations (simulations) in all",
        f"- time: {s['wall_s']:.1f} s wall, of which about {s['compile_s']:.1f} s compiling and "
        f"{s['run_s']:.1f} s running SPSA",
        *_polish_lines(s),
        *_gain_diagnosis(s),
        "",
        "## Outliers",
        "",
        f"{n_out} of {n_starts} starts removed. Rule: {s['outlier_rule']}.",
        "",
        "## Table 1: ours beside the paper's",
        "",
        "Each cell is mean / median / STD over the inlier starts (the paper: its 38 of 40).",
        "",
    ]
    truth = s["truth"]
    head = ("| Parameter | Initial (ours) | Estimate (ours) | STD ratio | Initial (paper) | Estimate (paper) "
            "| STD ratio (paper) |")
    sep = "|---|---|---|---|---|---|---|"
    if truth is not None:
        head += " Truth |"
        sep += "---|"
    lines += [head, sep]

    def cell(d):
        return f"{_fmt(d['mean'])} / {_fmt(d['median'])} / {_fmt(d['std'])}"

    ident, not_ident = [], []
    for n, row in s["table1"].items():
        r_ours = (row["estimate"]["std"] / row["initial"]["std"]) if row["initial"]["std"] else None
        pap = s["paper_table1"].get(n)
        r_pap = pap["estimate"]["std"] / pap["initial"]["std"] if pap else None
        line = (f"| {row['label']} | {cell(row['initial'])} | {cell(row['estimate'])} | {_fmt(r_ours, 2)} | "
                f"{cell(pap['initial']) if pap else ''} | {cell(pap['estimate']) if pap else ''} | {_fmt(r_pap, 2)} |")
        if truth is not None:
            line += f" {_fmt(truth['params'].get(n))} |"
        lines.append(line)
        if r_ours is not None:
            (ident if r_ours < IDENTIFIED_STD_RATIO else not_ident).append(f"{row['label']} ({r_ours:.2f})")
    lines += [
        "",
        "## Identifiability",
        "",
        f"A parameter counts as identified when the STD of its estimates is below {IDENTIFIED_STD_RATIO:g} x the "
        "STD of the initial guesses (the paper's criterion: SPSA reduced the initial uncertainty).",
        "",
        f"- STD shrank: {', '.join(ident) if ident else 'none'}",
        f"- STD did not shrink: {', '.join(not_ident) if not_ident else 'none'}",
        "",
        "For comparison, in the paper only the C_d offset and scale factor were identified; C_m and the "
        "apparent-mass factors were not, which it attributes to the cost having no attitude or rate measurements.",
        "",
        "## Cost against the noise floor",
        "",
    ]
    nf = s["noise_floor"]
    if nf is None:
        lines.append("No truth file, so the noise floor (the cost of the true model under the measurement noise) "
                     "is unknown.")
    else:
        q = nf["final_cost_ratio"]
        lines.append(f"Noise floor (expected cost of the true parameters, N sum P_ii sigma_i^2): **{nf['value']:.4g}** "
                     f"(about {nf['expected_after_fit']:.4g} expected after fitting {len(s['parameter_space'])} "
                     "parameters).")
        if q is not None:
            lines.append(f"Final cost / noise floor over the inliers: median **{q['median']:.3g}**, quartiles "
                         f"{q['q25']:.3g}..{q['q75']:.3g} (range {q['min']:.3g}..{q['max']:.3g}).")
        real = nf.get("realised")
        if real is not None:
            lines.append(f"The cost of the true parameters on these data (the realised floor, this record's draw of "
                         f"the noise) is {real['value']:.4g} = {real['over_expected']:.3g} x the expected floor.")
            rq = real["final_cost_ratio"]
            if rq is not None:
                lines.append(f"Final cost / realised floor over the inliers: median **{rq['median']:.3g}**, quartiles "
                             f"{rq['q25']:.3g}..{rq['q75']:.3g} (range {rq['min']:.3g}..{rq['max']:.3g}); "
                             f"{rq['fraction_within_10_percent']:.0%} of the inliers are within 10 % of it.")
        elif truth is not None and truth.get("cost_at_truth") is not None:
            lines.append(f"The cost at the true parameters on this data is {truth['cost_at_truth']:.4g}.")
    eff = s["effective_cd"]
    lines += [
        "",
        "## Effective drag coefficient",
        "",
        f"C_d offset and scale trade off against each other; their combination at the flight's typical total "
        f"angle of attack, alpha_T = {eff['alpha_T_typical_deg']:.2f} deg ({eff['alpha_T_source']}), "
        f"C_d*(alpha_T) = {eff['cd_star_at_alpha_T']:.4f}, is what the descent rate constrains:",
        "",
        f"- estimates (inliers): C_d,eff = {cell(eff['estimate'])} (mean / median / STD)",
        f"- initial guesses (same starts): {cell(eff['initial'])}",
    ]
    if truth is not None:
        ec = truth["effective_cd"]
        lines.append(f"- truth: C_d,eff = {ec['truth']:.4f}; median estimate error "
                     f"**{_fmt(ec['error_percent'], 3)} %**")
    lines += ["", "## Figures", ""]
    for stem, rel in figures.items():
        lines += [f"### {FIGURES.get(stem, stem)}", "", f"![{stem}]({rel})", ""]
    lines += ["Files: `summary.json` (all numbers), `table1.csv`, `starts.csv` (one row per start).", ""]
    return "\n".join(lines)


#: Every file :func:`write_study_run` writes (removed first when a folder is reused).
RUN_FILES = ("summary.json", "table1.csv", "starts.csv", "report.md", *(f"figures/{stem}.png" for stem in FIGURES))


def write_study_run(
    result: StudyResult,
    data,
    out_dir: str | os.PathLike,
    truth: Mapping | str | os.PathLike | None = None,
    extra: Mapping | None = None,
    *,
    data_path: str | os.PathLike | None = None,
    tool: str = "parasim_jax.report.write_study_run",
    dpi: int = 110,
    status: str = "complete",
    status_reason: str | None = None,
    signals=None,
) -> Path:
    """Write the study's run folder, the numbers first: ``summary.json``, ``table1.csv`` and
    ``starts.csv``, then ``figures/*.png``, then ``report.md``.

    Every file is written under a temporary name and renamed; the files of an earlier run in
    the same folder (:data:`RUN_FILES`) are removed first, so a reused folder never mixes two
    runs. A figure that fails is listed under ``summary["figures_failed"]`` and in the
    report, and never loses the numbers. ``summary["status"]`` is ``"complete"``,
    ``"interrupted"`` (the run, or the drawing of the figures, was stopped by a signal) or
    ``"failed"`` (no start reached a finite cost, or the summary's numbers could not be
    computed; ``status_reason`` says why).

    Args:
        result: the :class:`StudyResult` of :func:`run_study` on ``data``.
        data: the :class:`~parasim_jax.data.FlightData` the study was run on.
        out_dir: the folder (created if missing).
        truth: the synthetic truth (a dict from :func:`~parasim_jax.data.read_truth`, or its
            path), for the noise floor and the truth comparison; None for real data.
        extra: JSON-serialisable facts stored under ``summary["extra"]`` (e.g. CLI options).
        data_path: where ``data`` was read from (recorded in the summary).
        tool: who wrote the folder (``summary["tool"]``).
        dpi: resolution of the PNGs.
        status, status_reason: how the run ended (``"interrupted"`` for a result carried by
            :class:`~parasim_jax.Interrupted`) and why.
        signals: the CLI's :class:`~parasim_jax._interrupt.StopSignals`: signals are held
            while the numbers are written, and a signal during the figures skips the rest.

    Returns:
        The folder's path.

    Raises:
        ValueError: ``result`` is not a StudyResult or does not match ``data``; bad truth file.
    """
    from .._interrupt import NoSignals
    from .._io import (STATUSES, atomic_write_json, atomic_write_text, clear_run_folder, figures_failed_markdown,
                       run_header, save_figures)

    if status not in STATUSES:
        raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
    check_study(result, data)
    truth, truth_path = _load_truth(truth)
    out = Path(out_dir)
    guard = NoSignals() if signals is None else signals
    sp = result.space
    with guard.hold():  # the numbers: a signal now is recorded, not raised
        out.mkdir(parents=True, exist_ok=True)
        clear_run_folder(out, RUN_FILES)
        try:
            traj = median_model(result)
            nums = study_summary(result, data, traj, truth)
        except Exception as e:  # noqa: BLE001 -- keep the per-start numbers whatever fails
            traj = None
            nums = {"starts": start_rows(result), "effective_cd": None, "noise_floor": None, "truth": None,
                    "median_theta": None}
            status, status_reason = "failed", f"the summary's statistics failed ({type(e).__name__}: {e})"
        if status == "complete" and not np.any(np.isfinite(np.asarray(result.final_cost, dtype=float))):
            status, status_reason = "failed", "no start reached a finite cost"
        floor = None if nums["noise_floor"] is None else nums["noise_floor"]["value"]
        table = result.table1()
        if nums["truth"] is not None:
            nums["truth"]["file"] = truth_path  # None when the truth was passed as a dict
        summary = {
            **run_header(tool, SCHEMA_VERSION),
            "data": {"name": data.name, "path": None if data_path is None else str(Path(data_path).resolve()),
                     "n_samples": len(data), "t0": float(data.t[0]), "t1": float(data.t[-1]),
                     "channels": list(data.channels), "inputs": list(data.inputs)},
            "config": _config_dict(result.config),
            "parameter_space": [{"name": p.name, "unit": p.unit, "nominal": float(p.nominal),
                                 "lower": float(p.lower), "upper": float(p.upper)} for p in sp.parameters],
            "starts": nums["starts"],
            "outlier_rule": result.outlier_rule,
            "n_outliers": int(np.sum(result.outlier)),
            "median_theta": nums["median_theta"],
            "table1": table,
            "paper_table1": _paper_table1(),
            "effective_cd": nums["effective_cd"],
            "noise_floor": nums["noise_floor"],
            "truth": nums["truth"],
            "n_evaluations_total": int(result.n_evaluations),
            "wall_s": float(result.wall_s), "compile_s": float(result.compile_s), "run_s": float(result.run_s),
            "files": {"summary": "summary.json", "table1": "table1.csv", "starts": "starts.csv",
                      "report": "report.md", "figures": {}},
            "extra": json.loads(json.dumps(dict(extra or {}), default=str)),
            "completed_iterations": int(result.completed_iterations),  # < config.n_iterations: interrupted
            "polish": None if traj is None else polish_summary(result, nums["noise_floor"]),
            "status": status,
            "status_reason": status_reason,
            "figures_failed": {},
        }
        assert tuple(summary) == SUMMARY_KEYS
        atomic_write_json(out / "summary.json", summary)

        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(TABLE1_CSV_COLUMNS)
        for n, row in table.items():
            pap = PAPER_TABLE1.get(n, ((None,) * 3, (None,) * 3))
            w.writerow([n, row["label"], *(row["initial"][k] for k in ("mean", "median", "std")),
                        *(row["estimate"][k] for k in ("mean", "median", "std")), *pap[0], *pap[1]])
        atomic_write_text(out / "table1.csv", buf.getvalue())

        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow([*STARTS_CSV_FIXED, *(f"initial_{n}" for n in sp.names), *(f"final_{n}" for n in sp.names)])
        for st in nums["starts"]:
            w.writerow([*(("" if st[k] is None else st[k]) for k in STARTS_CSV_FIXED),
                        *(st["initial_theta"][n] for n in sp.names), *(st["final_theta"][n] for n in sp.names)])
        atomic_write_text(out / "starts.csv", buf.getvalue())

    makers = {}
    if traj is not None:
        makers = {
            "fig09_cost_histogram": lambda: plot_cost_histogram(result, noise_floor=floor),
            "fig10_15_fit": lambda: plot_fit(result, data, traj),
            "fig16_ground_track": lambda: plot_ground_track_fit(result, data, traj),
            "fig17_trajectory_3d": lambda: plot_trajectory_3d_fit(result, data, traj),
            "fig18_23_errors": lambda: plot_errors(result, data, traj),
            "fig24_wind_error_xcorr": lambda: plot_wind_error_xcorr(result, data, traj),
            "convergence": lambda: plot_convergence(result, noise_floor=floor, truth=truth),
        }
        if "wind_x" not in data.inputs or "X" not in data.channels:
            del makers["fig24_wind_error_xcorr"]
    figures, failed = save_figures(out / "figures", makers, signals=guard, dpi=dpi)
    with guard.hold():
        if summary["status"] == "complete" and any(v == "skipped: interrupted" for v in failed.values()):
            summary["status"], summary["status_reason"] = "interrupted", "interrupted while drawing the figures"
        summary["files"]["figures"] = figures
        summary["figures_failed"] = failed
        try:
            text = _report_text(summary, figures) if nums["effective_cd"] is not None else _short_report(summary)
        except Exception as e:  # noqa: BLE001 -- the report never loses the numbers
            failed["report"] = f"{type(e).__name__}: {e}"
            text = _short_report(summary)
        atomic_write_json(out / "summary.json", summary)
        atomic_write_text(out / "report.md", text + figures_failed_markdown(failed))
    return out


def _short_report(s: dict) -> str:
    """The report of a run whose statistics could not be computed: what happened, where the numbers are."""
    return "\n".join([
        "# SPSA parameter-estimation study", "",
        f"Created {s['created_utc']} by `{s['tool']}` (parasim_jax {s['parasim_jax_version']}).", "",
        f"**Status: {s['status']}**" + (f" -- {s['status_reason']}." if s["status_reason"] else "."), "",
        f"{len(s['starts'])} starts x {s['completed_iterations']} iterations. The per-start numbers are in "
        "`summary.json` and `starts.csv`.", ""])
