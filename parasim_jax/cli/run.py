"""The paper's SPSA parameter-estimation study as a batch job: ``python -m parasim_jax.run``.

With no options it estimates the 19 unknowns of Eqn 19 of the G-12 model from the bundled
synthetic flight test ``data/synthetic_g12.csv`` by constrained SPSA from 40 random starts
x 100 iterations, the paper's study, with Spall's calibrated gain and then at most 5
Levenberg-Marquardt iterations from every SPSA end point (``StudyConfig.recommended()``,
which reaches the noise floor); ``--paper`` runs the paper's literal settings instead
(``StudyConfig.paper()``: a = 1, no calibration, no polish, which stay far above the floor
on this flight). It shows a progress bar and writes a run folder (default
``runs/<UTC timestamp>-study``):

* ``summary.json`` -- every number, stable keys (``report._study_report.SUMMARY_KEYS``);
* ``table1.csv`` -- Table 1, ours beside the paper's; ``starts.csv`` -- one row per start;
* ``figures/*.png`` -- Figs 9-24 and the convergence of the starts;
* ``report.md`` -- a human summary that embeds the figures.

The output folder (and every option) is checked before any work. The folder is written
numbers first (``summary.json``, the CSVs), then the figures, each file atomically; a
figure that fails is listed under ``figures_failed``; ``status`` says complete, interrupted
or failed. Ctrl-C or SIGTERM during the iterations stops them at the end of the chunk in
flight; the run folder is then written from the iterations done (the report says so) and
the exit status is 130. Further signals while it is written are ignored for the numbers and
skip the figures.

When a truth file ``<stem>.truth.json`` sits next to the data (synthetic data), it is used
for the noise floor and the truth comparison. The single-drop simulator that used to live
here is ``python -m parasim_jax.simulate_cli``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from .._io import write_stopped_run
from ._common import (  # noqa: F401 (DATA_DIR .. load_data_and_truth: their old home, kept importable)
    CHANNELS, DATA_DIR, DEFAULT_DATA, MAX_SEED, _channels, _number, add_data_check_options, add_model_options,
    Excludes, Requires, Setting, add_output_option, check_data, check_rules, comma_list, load_data_and_truth,
    load_model, new_parser, truth_path_for,
)

EXIT_INTERRUPTED = 130  # the shell's code for a run stopped by Ctrl-C (128 + SIGINT)


def build_parser() -> argparse.ArgumentParser:
    p = new_parser(
        "parasim-run", "parasim_jax.run",
        "Estimate the G-12 parachute parameters (Eqn 19: C_d offset and scale, C_m scale, four apparent-mass "
        "scales and the 12 initial states) from flight-test data by constrained SPSA from many random starts, "
        "as in Kothandaraman & Rotea (2005), and write a run folder with summary.json, table1.csv, starts.csv, "
        "figures/*.png (Figs 9-24) and report.md. With no options it runs the paper's study (40 starts x 100 "
        "iterations) on the bundled synthetic dataset with the recommended settings: Spall's calibrated gain, "
        "then at most 5 Levenberg-Marquardt iterations from every SPSA end point. --paper runs the paper's "
        "literal settings instead (a = 1, no calibration, no polish).",
        (
            "Exit status: 0 on success; 1 when no start reached a finite cost (the run folder is still written); "
            "2 for bad options, a bad data/truth file or an --output that cannot be a folder (all checked before "
            "the work); 130 when Ctrl-C or SIGTERM stopped the iterations (the run folder is still written, with "
            "the estimates after the iterations done, status 'interrupted').",
            "Gains are in normalised units: each parameter is mapped to [0, 1] over its bounds. An SPSA or polish "
            "option left out takes the preset's value (the default's, or --paper's).",
        ),
    )
    io = p.add_argument_group("data and output")
    io.add_argument("--data", type=Path, default=DEFAULT_DATA, metavar="PATH",
                    help="flight-test dataset: <stem>.csv with its <stem>.json sidecar (SI units, NED frame)")
    io.add_argument("--truth", type=Path, default=None, metavar="PATH",
                    help="synthetic truth file for the noise floor and the truth comparison (default: "
                    "<stem>.truth.json next to the data, when it exists; real data have none)")
    io.add_argument("--resume", type=Path, default=None, metavar="RUN_DIR",
                    help="continue the interrupted (Ctrl-C, SIGTERM, or even killed) run in RUN_DIR from its last "
                    "checkpoint, with the options it was started with (only --quiet may be added); the result is "
                    "the same, bit for bit, as a run that was never stopped. Every run saves SPSA's state to "
                    "RUN_DIR/checkpoint.npz after each chunk and removes it when it completes")
    add_output_option(io, "study", "study")
    add_model_options(p)
    add_data_check_options(io)
    st = p.add_argument_group("study")
    st.add_argument("--paper", action="store_true",
                    help="the paper's literal settings (a = 1, c = 0.01, A = 10, alpha = 0.602, gamma = 0.101, "
                    "no calibration, no polish) instead of the recommended ones (calibration with a first step "
                    "of 0.1, A = 100, then at most 5 Levenberg-Marquardt iterations per start)")
    st.add_argument("--starts", type=_number(int, minimum=1), default=40, metavar="N",
                    help="number of SPSA starts, each from random theta_1..7 in their bounds")
    st.add_argument("--iterations", type=_number(int, minimum=0), default=100, metavar="N",
                    help="SPSA iterations per start")
    st.add_argument("--seed", type=_number(int, minimum=0, maximum=MAX_SEED), default=0, metavar="N",
                    help="seed of the initial guesses and of every start's perturbations")
    st.add_argument("--channels", type=_channels, default=",".join(CHANNELS), metavar="X,Y,Z,Xdot,Ydot,Zdot",
                    help="comma-separated measured channels in the cost (Eqn 21)")
    st.add_argument("--chunk-size", type=_number(int, minimum=1), default=10, metavar="N",
                    help="iterations per compiled chunk (the progress bar's step)")
    st.add_argument("--yaw-rate-bound", type=_number(float, minimum=0, strict=True), default=None,
                    metavar="RAD_S", help="half-width of the initial yaw rate r0's box [rad/s] (default: "
                    "the 0.3 of p0 and q0). The model conserves r, so r0 is a spin for the whole descent, "
                    "and SPSA iterates that wander to a large spin tend to stall above the floor (SPSA is slow along the "
                    "directions the spin couples; --polish finishes them)")
    st.add_argument("--polish", type=_number(int, minimum=0), default=None, metavar="N",
                    help="after SPSA, refine every start by at most N Levenberg-Marquardt iterations with exact "
                    "Jacobians (autodiff), to finish the descent along directions where SPSA is slow; 0: SPSA's "
                    "estimates as they are (default: 5; with --paper 0)")
    st.add_argument("--pool-slots", type=_number(int, minimum=0), default=None, metavar="N",
                    help="solver lanes per device that integrate SPSA's batches, each taking a new simulation "
                    "as soon as its own ends (default on a CPU: 2, or with PARASIM_JAX_CPU_FUSED_LOOPS=0 a fifth of "
                    "the batch, 2 to 8; on an accelerator the whole batch); 0: plain vmap, where a "
                    "batch waits for its slowest simulation. The estimates are the same")
    st.add_argument("--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group("SPSA gains (a_k = a / (A + k)^alpha, c_k = c / k^gamma)")
    g.add_argument("--a", type=_number(float, minimum=0, strict=True), default=None, metavar="A_GAIN",
                   help="step-size numerator a, used without calibration (the paper's: 1)")
    g.add_argument("--c", type=_number(float, minimum=0, strict=True), default=None, metavar="C",
                   help="perturbation size numerator c [normalised units] (default 0.01)")
    g.add_argument("--A", type=_number(float, minimum=0), default=None, metavar="A_STAB",
                   help="stability constant A [iterations] (default 100; with --paper 10)")
    g.add_argument("--alpha", type=_number(float, minimum=0, strict=True), default=None,
                   metavar="ALPHA", help="step-size decay exponent alpha (default 0.602)")
    g.add_argument("--gamma", type=_number(float, minimum=0, strict=True), default=None,
                   metavar="GAMMA", help="perturbation decay exponent gamma (default 0.101)")
    g.add_argument("--no-blocking", action="store_true",
                   help="turn off blocking (by default a step that raises the cost is rejected: the paper's "
                   "third cost evaluation per iteration)")
    g.add_argument("--block-tolerance", type=_number(float, minimum=0), default=0.0, metavar="H",
                   help="with blocking: accept a step that raises the cost by at most H [cost units] "
                   "(default 0: reject every increase)")
    g.add_argument("--calibrate", action=argparse.BooleanOptionalAction, default=None,
                   help="calibrate a from the initial gradient magnitude (Spall 1998) so the first step is "
                   "--target-step long (default: on; with --paper off, a as given)")
    g.add_argument("--target-step", type=_number(float, minimum=0, strict=True), default=None,
                   metavar="STEP", help="with calibration: the first step size [normalised units] (default 0.1; "
                   "with --paper --calibrate 0.05)")
    g.add_argument("--averaging", choices=("none", "tail"), default="none",
                   help="iterate averaging: none, or the average of the last iterates")
    g.add_argument("--gradient-averages", type=_number(int, minimum=1), default=1, metavar="Q",
                   help="average Q simultaneous-perturbation gradient estimates per iteration, each with "
                   "its own perturbation (Spall 1998): 2 Q simulations per iteration and start instead of 2 "
                   "(default 1, the paper's)")
    g.add_argument("--rescale-every", type=_number(int, minimum=1), default=None, metavar="N",
                   help="diagonal curvature scaling (this library's heuristic, not the paper's): every N "
                   "iterations each start measures the cost's curvature along each parameter (2 x 19 "
                   "simulations) and scales its perturbations and steps per parameter, the stiff ones down "
                   "and the soft ones up (at most --rescale-max), so that a_k times the curvature along a "
                   "perturbation is --rescale-rho; frees starts whose every step one stiff parameter (such "
                   "as a large initial spin) would block, and speeds the soft directions. Needs blocking "
                   "(default: off; 50 is a good value)")
    g.add_argument("--rescale-rho", type=_number(float, minimum=0, strict=True), default=None, metavar="RHO",
                   help="with --rescale-every: the bound rho (default 1)")
    g.add_argument("--rescale-max", type=_number(float, minimum=1), default=None, metavar="S",
                   help="with --rescale-every: the largest scale of a soft parameter (default 10; 1 only "
                   "shrinks the stiff ones)")
    return p


def _calibrates(args: argparse.Namespace) -> bool:
    """Whether the study calibrates a: ``--calibrate``/``--no-calibrate``, else the preset's."""
    if args.calibrate is not None:
        return args.calibrate
    from ..estimate._study import StudyConfig

    return (StudyConfig.paper if args.paper else StudyConfig.recommended)().calibrate


def _a_replaced(args: argparse.Namespace) -> str:
    which = "--paper's" if args.paper else "the default's"
    return (f"--a is replaced by the calibration, which is on here ({which} setting): add --no-calibrate to use "
            f"a = {args.a:g}, or drop --a")


CALIBRATION = Setting("calibration", ("--calibrate", "--paper"), _calibrates)

#: The options that only act with others, checked in this order (:func:`check_rules`) by
#: :func:`study_config` before the config is made: each would otherwise be ignored.
OPTION_RULES = (
    Excludes("--block-tolerance", "--no-blocking",
             "--block-tolerance only acts with blocking (drop --no-blocking or --block-tolerance)"),
    Excludes("--rescale-every", "--no-blocking", "--rescale-every needs blocking (drop --no-blocking or --rescale-every)"),
    Requires("--rescale-rho", "--rescale-every",
             "--rescale-rho only acts with --rescale-every (add --rescale-every N or drop --rescale-rho)"),
    Requires("--rescale-max", "--rescale-every",
             "--rescale-max only acts with --rescale-every (add --rescale-every N or drop --rescale-max)"),
    Requires("--target-step", CALIBRATION,
             "--target-step only acts with calibration, which is off here (add --calibrate or drop --target-step)"),
    Excludes("--a", CALIBRATION, _a_replaced),
)


def _fmt_cd(eff: dict, truth: dict | None) -> str:
    med = eff["estimate"]["median"]
    s = f"effective C_d at alpha_T = {eff['alpha_T_typical_deg']:.1f} deg: {med:.4f} (median of inliers)" \
        if med is not None else "effective C_d: no inlier"
    if truth is not None and truth.get("effective_cd", {}).get("error_percent") is not None:
        ec = truth["effective_cd"]
        s += f" vs truth {ec['truth']:.4f} ({ec['error_percent']:+.2f} %)"
    else:
        s += " (no truth)"
    return s


#: How the study options map onto :class:`StudyConfig` fields, in one table: ``(option's dest,
#: field, option value -> field value or None for "as is")``. An option whose value is ``None``
#: was left out, and the preset's value of its field stands.
STUDY_OPTIONS = (
    ("starts", "n_starts", None), ("iterations", "n_iterations", None), ("seed", "seed", None),
    ("channels", "channels", tuple), ("chunk_size", "chunk_size", None), ("pool_slots", "pool_slots", None),
    ("polish", "polish_iterations", None),
    ("a", "a", None), ("c", "c", None), ("A", "A", None), ("alpha", "alpha", None), ("gamma", "gamma", None),
    ("no_blocking", "blocking", lambda off: not off), ("block_tolerance", "block_tolerance", None),
    ("calibrate", "calibrate", None), ("target_step", "target_step", None),
    ("averaging", "averaging", lambda v: None if v == "none" else v),
    ("gradient_averages", "gradient_averages", None),
    ("rescale_every", "rescale_every", None), ("rescale_rho", "rescale_rho", None), ("rescale_max", "rescale_max", None),
)


def study_config(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """The :class:`StudyConfig` the options ask for: ``--paper``'s or the recommended preset,
    with every option given on the command line overriding its field (:data:`STUDY_OPTIONS`).
    Options that would be ignored (:data:`OPTION_RULES`: ``--a`` under calibration,
    ``--target-step`` without it, ...) exit 2, checked first."""
    from ..estimate._study import StudyConfig

    check_rules(parser, args, OPTION_RULES)
    preset = StudyConfig.paper if args.paper else StudyConfig.recommended
    given = {}
    for dest, field, convert in STUDY_OPTIONS:
        value = getattr(args, dest)
        value = value if value is None or convert is None else convert(value)
        if value is not None:
            given[field] = value
    try:
        return preset(**given)
    except ValueError as e:
        parser.error(str(e))


CHECKPOINT = "checkpoint.npz"  # SPSA's state after the last finished chunk (removed when the run completes)
CHECKPOINT_ARGS = "checkpoint.json"  # the options the run was started with, for --resume


def _resumed_argv(parser: argparse.ArgumentParser, argv: list[str], run_dir: Path) -> list[str]:
    """The options of the run in ``run_dir`` (from its checkpoint.json), with ``--output
    run_dir`` and ``--quiet`` if it is given now; anything else given with ``--resume`` exits 2."""
    extra = [a for a in argv if a not in ("--quiet",)]
    i = extra.index("--resume") if "--resume" in extra else None
    rest = extra[:i] + extra[i + 2:] if i is not None else [a for a in extra if not a.startswith("--resume=")]
    if rest:
        parser.error(f"--resume continues a run with its own options; drop {' '.join(rest)} (only --quiet may be added)")
    meta = Path(run_dir) / CHECKPOINT_ARGS
    if not (Path(run_dir) / CHECKPOINT).is_file() or not meta.is_file():
        parser.error(f"--resume: {run_dir} holds no checkpoint of an unfinished run ({CHECKPOINT} and "
                     f"{CHECKPOINT_ARGS}); a run that completed removes them")
    try:
        old = json.loads(meta.read_text())["argv"]
        if not (isinstance(old, list) and all(isinstance(a, str) for a in old)):
            raise ValueError("argv is not a list of strings")
    except (ValueError, KeyError, TypeError, OSError) as e:
        parser.error(f"--resume: {meta} is not readable ({e})")
    keep, skip = [], False
    for a in old:  # the folder is where it is now
        if skip:
            skip = False
        elif a == "--output":
            skip = True
        elif not a.startswith("--output=") and a != "--quiet":
            keep.append(a)
    return keep + ["--output", str(run_dir)] + (["--quiet"] if "--quiet" in argv else [])


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    resume = args.resume is not None
    if resume:
        argv = _resumed_argv(parser, argv, args.resume)
        args = parser.parse_args(argv)
    config = study_config(parser, args)  # OPTION_RULES first: an option that would be ignored exits 2
    from ._common import run_folder

    out_dir = run_folder(parser, args.output, "study")  # before any work: a bad folder exits 2 now
    data_path = Path(args.data)
    from .._interrupt import Interrupted, StopSignals
    from ..estimate._study import run_study
    from ..report._study_report import RUN_FILES, outlier_threshold, write_study_run

    data, truth_path = load_data_and_truth(parser, data_path, args.truth)
    missing = [c for c in args.channels if c not in data.channels]
    if missing:
        parser.error(f"--channels: the data {data_path} has no channel(s) {', '.join(missing)} "
                     f"(it has {', '.join(data.channels)})")
    from ._common import memory_guard, study_bytes

    memory_guard(parser, "--starts/--iterations", study_bytes(
        args.starts, args.iterations, len(data), evaluations_at_once=2 * args.gradient_averages + 1))
    system, atmosphere, system_check = load_model(parser, args, data)
    space = None
    if args.yaw_rate_bound is not None:
        from ..estimate._parameters import paper_parameters

        try:
            space = paper_parameters(data, yaw_rate_bound=args.yaw_rate_bound)  # each channel's first present sample
        except ValueError as e:
            parser.error(f"--yaw-rate-bound: {e}")

    tool = "python -m parasim_jax.run"
    data, data_check = check_data(data, data_path, args.spikes)
    extra = {"argv": argv, "resumed": resume, "system_check": system_check, "data_check": data_check,
             "truth_path": None if truth_path is None else str(Path(truth_path).resolve())}
    wall0 = time.perf_counter()
    # SIGTERM acts like Ctrl-C for the run; a second signal never stops the writing of the numbers
    with StopSignals() as signals:
        status, reason = "complete", None
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
            if not resume:  # a new run: its own options, and no checkpoint of an earlier one
                (out_dir / CHECKPOINT).unlink(missing_ok=True)
                (out_dir / CHECKPOINT_ARGS).write_text(json.dumps({"argv": argv}) + "\n")
            result = run_study(data, config, space=space, system=system, atmosphere=atmosphere,
                               progress=not args.quiet, checkpoint=out_dir / CHECKPOINT, resume=resume)
        except ValueError as e:  # e.g. a nominal prediction that fails on this data
            parser.error(f"the study cannot start on {data_path}: {e}")
        except Interrupted as stop:  # keep the iterations done
            result = stop.result
            phase = "the Levenberg-Marquardt polish" if result.polish is not None else "SPSA"
            how = signals.received[0] if signals.received else "KeyboardInterrupt"
            status, reason = "interrupted", f"{how} during {phase}, after {stop.completed} of {stop.requested} iterations"
            print(f"interrupted {phase} ({how}) after {stop.completed} of {stop.requested} iterations: writing the "
                  "run folder with the estimates so far", file=sys.stderr)
        except KeyboardInterrupt:  # before the first chunk finished: nothing to keep but the facts
            how = signals.received[0] if signals.received else "KeyboardInterrupt"
            with signals.hold():
                write_stopped_run(out_dir, "interrupted", f"{how} before the first chunk of iterations finished",
                                  tool=tool, files=RUN_FILES, extra=extra)
            print(f"interrupted ({how}) before any iteration finished; wrote {Path(out_dir).resolve()}/summary.json "
                  "(status interrupted, no results)", file=sys.stderr)
            return EXIT_INTERRUPTED
        except Exception as e:
            with signals.hold():
                write_stopped_run(out_dir, "failed", f"{type(e).__name__}: {e}", tool=tool, files=RUN_FILES, extra=extra)
            raise
        out = write_study_run(result, data, out_dir, truth=truth_path, extra=extra, data_path=data_path, tool=tool,
                              status=status, status_reason=reason, signals=signals)
    s = json.loads((out / "summary.json").read_text())
    if s["status"] == "complete":  # nothing left to resume
        for name in (CHECKPOINT, CHECKPOINT_ARGS):
            (out / name).unlink(missing_ok=True)
    elif (out / CHECKPOINT).is_file():
        print(f"  the run can be continued: {parser.prog} --resume {out}", file=sys.stderr)
    total = time.perf_counter() - wall0
    if s["effective_cd"] is None:  # the statistics failed; the per-start numbers are written
        print(f"wrote {out.resolve()}")
        print(f"  status: {s['status']} ({s['status_reason']})")
        return 1

    n = len(s["starts"])
    finite = [st["final_cost"] for st in s["starts"] if st["final_cost"] is not None]
    inl = sorted(st["final_cost"] for st in s["starts"] if not st["outlier"] and st["final_cost"] is not None)
    med = statistics.median(inl) if inl else None
    nf = s["noise_floor"]
    cost_line = f"median final cost {med:.4g} (inliers)" if med is not None else "no inlier reached a finite cost"
    if nf is not None and med is not None:
        cost_line += f" = {med / nf['value']:.3g} x the expected noise floor {nf['value']:.4g}"
        if nf.get("realised"):
            cost_line += (f", {med / nf['realised']['value']:.3g} x the realised floor {nf['realised']['value']:.4g} "
                          "(the true model's cost on this record)")
    elif med is not None:
        cost_line += ", noise floor unknown (no truth file)"
    print(f"wrote {out.resolve()}")
    print(f"  starts: {n} x {result.completed_iterations} iterations"
          + (f" (interrupted; {config.n_iterations} asked)" if result.completed_iterations < config.n_iterations else "")
          + f", {len(s['parameter_space'])} parameters, "
          f"{s['n_evaluations_total']} cost evaluations")
    preset = s["config"].get("preset")
    print("  settings: " + {"recommended": "recommended (Spall's calibrated gain, then a Levenberg-Marquardt polish); "
                            "--paper runs the paper's literal settings",
                            "paper": "the paper's literal settings (--paper); the default calibrates and polishes",
                            "custom": "custom"}.get(preset, str(preset)))
    pol_ratio = ((s.get("polish") or {}).get("spsa_final_cost_ratio") or {}).get("realised")
    if pol_ratio is not None:
        print(f"  SPSA alone ended at a median {pol_ratio['median']:.3g} x the realised floor; the polish took it to "
              "the numbers below")
    thr = outlier_threshold([c for c in finite], config.outlier_factor)
    rule = "a non-finite cost" + ("" if thr is None else f" or a final cost above {thr:.4g}")
    print(f"  outliers: {s['n_outliers']} of {n} removed ({rule}; rule in summary.json)")
    print(f"  {cost_line}")
    print(f"  {_fmt_cd(s['effective_cd'], s['truth'])}")
    polish = "" if result.polish is None else f", Levenberg-Marquardt polish {result.polish_s:.1f} s"
    print(f"  time: study {s['wall_s']:.1f} s wall (compile about {s['compile_s']:.1f} s, SPSA {s['run_s']:.1f} s"
          f"{polish}), with the report {total:.1f} s")
    if s["figures_failed"]:
        print(f"  figures not drawn: {', '.join(f'{k} ({v})' for k, v in s['figures_failed'].items())}",
              file=sys.stderr)
    if result.interrupted or s["status"] == "interrupted":
        return EXIT_INTERRUPTED
    return 0 if finite else 1


if __name__ == "__main__":
    sys.exit(main())
