"""SPSA against exact-gradient estimators on the same data: ``python -m parasim_jax.compare``.

With no options it runs, on the bundled synthetic flight test and from the same 40 starts
as the study: SPSA with the paper's gains, SPSA with calibrated gains, projected Adam,
L-BFGS and Levenberg-Marquardt, and writes a run folder (default
``runs/<UTC timestamp>-compare``) with ``compare.json`` (stable keys), ``compare.md`` (the
table), ``costs.csv`` (one row per method and start) and ``figures/compare.png`` (median cost
with quartile bands against wall time and against simulation-equivalents).

The output folder and every option are checked before any work. The methods run one after
another; Ctrl-C or SIGTERM stops the one in flight and the folder is written from those that
finished (``status: interrupted``, ``methods_not_run``), exit status 130.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..estimate._compare import METHODS
from ._common import EXIT_INTERRUPTED, MAX_SEED, add_data_check_options, add_model_options, check_data, check_rules, load_model
from ._common import DEFAULT_DATA, _channels, _number, add_output_option, comma_list, load_data_and_truth, new_parser

_methods = comma_list(METHODS, "method")


def build_parser() -> argparse.ArgumentParser:
    p = new_parser(
        "parasim-compare", "parasim_jax.compare",
        "Fit the G-12 model to flight-test data with SPSA (paper gains and calibrated gains) and with "
        "gradient-based optimisers through autodiff (projected Adam, L-BFGS, Levenberg-Marquardt) from the "
        "same random starts, and report cost against model evaluations (gradients and Jacobians counted in "
        "measured simulation-equivalents) and against wall time, success rate, median final cost, the error "
        "against the truth (synthetic data) and the time each method needs to reach SPSA's median final "
        "cost.",
        "Exit status: 0 on success; 1 when no method reached a finite cost; 2 for bad options, a bad data/truth "
        "file or an --output that cannot be a folder (all checked before the work); 130 when Ctrl-C or SIGTERM "
        "stopped it (the methods that finished are written, status 'interrupted').",
    )
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, metavar="PATH",
                   help="flight-test dataset: <stem>.csv with its <stem>.json sidecar")
    p.add_argument("--truth", type=Path, default=None, metavar="PATH",
                   help="synthetic truth file (default: <stem>.truth.json next to the data, if it exists)")
    add_output_option(p, "compare", "comparison")
    add_model_options(p)
    add_data_check_options(p)
    p.add_argument("--methods", type=_methods, default=",".join(METHODS), metavar="M1,M2",
                   help=f"comma-separated methods from {','.join(METHODS)}")
    p.add_argument("--starts", type=_number(int, minimum=1), default=40, metavar="N", help="number of starts")
    p.add_argument("--seed", type=_number(int, minimum=0, maximum=MAX_SEED), default=0, metavar="N",
                   help="seed of the initial guesses (the study's draw for the same seed)")
    p.add_argument("--spsa-iterations", type=_number(int, minimum=1), default=100, metavar="N",
                   help="SPSA iterations (both SPSA variants)")
    p.add_argument("--adam-iterations", type=_number(int, minimum=1), default=200, metavar="N",
                   help="Adam's iteration limit (it stops earlier on its ftol/gtol)")
    p.add_argument("--lbfgs-iterations", type=_number(int, minimum=1), default=60, metavar="N",
                   help="L-BFGS's iteration limit (stops earlier on ftol/gtol)")
    p.add_argument("--lm-iterations", type=_number(int, minimum=1), default=40, metavar="N",
                   help="Levenberg-Marquardt's step limit (stops earlier on its tolerances)")
    p.add_argument("--channels", type=_channels, default="X,Y,Z,Xdot,Ydot,Zdot", metavar="X,Y,...",
                   help="measured channels in the cost")
    p.add_argument("--chunk-size", type=_number(int, minimum=1), default=5, metavar="N",
                   help="iterations per compiled chunk (the resolution of the wall-time curves)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


#: The options that only act with others, or exclude each other (:func:`~._common.check_rules`,
#: checked right after parsing); none yet: a new rule goes here, not in ``main``.
OPTION_RULES: tuple = ()


def compare_keeping_finished(data, config, **kwargs):
    """:func:`~parasim_jax.estimate._compare.compare_methods` one method after another (the same
    starts and simulation-equivalents as one call), so that an interrupt (Ctrl-C, SIGTERM)
    keeps the methods that finished.

    Returns:
        ``(CompareResult or None, not_run)``: the result of the methods that finished (None if
        none did) and the methods interrupted or not started (empty when all finished).
    """
    import dataclasses

    from ..estimate._compare import CompareResult, _pad, compare_methods

    runs, eq, base, not_run = {}, None, None, ()
    for i, m in enumerate(config.methods):
        try:
            r = compare_methods(data, dataclasses.replace(config, methods=(m,)), equivalents=eq, **kwargs)
        except KeyboardInterrupt:
            not_run = tuple(config.methods[i:])
            break
        eq, base, runs[m] = r.equivalents, r, r.runs[m]
    if base is None:
        return None, not_run
    width = max(r.cost.shape[1] for r in runs.values())
    for r in runs.values():
        r.cost, r.evaluations = _pad(r.cost, width), _pad(r.evaluations, width)
        r.time_s = _pad(r.time_s[None], width)[0]
    return CompareResult(config=dataclasses.replace(config, methods=tuple(runs)), space=base.space, cost=base.cost,
                         z0=base.z0, equivalents=eq, runs=runs), not_run


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    check_rules(parser, args, OPTION_RULES)
    from ._common import run_folder

    out_dir = run_folder(parser, args.output, "compare")  # before any work: a bad folder exits 2 now
    data_path = Path(args.data)
    from ..estimate._compare import CompareConfig
    from ..estimate._gradient import BoundedLBFGS, LeastSquaresFit, ProjectedAdam
    from .._interrupt import StopSignals
    from .._io import write_stopped_run
    import matplotlib

    matplotlib.use("Agg")  # figures go to files; no window, no display needed
    from ..report._compare_report import RUN_FILES, compare_table, write_compare_run

    data, truth_path = load_data_and_truth(parser, data_path, args.truth)
    missing = [c for c in args.channels if c not in data.channels]
    if missing:
        parser.error(f"--channels: the data has no channel(s) {', '.join(missing)}")
    from ._common import memory_guard, study_bytes

    longest = max(args.spsa_iterations, args.adam_iterations, args.lbfgs_iterations, args.lm_iterations)
    memory_guard(parser, "--starts/--*-iterations", study_bytes(args.starts, longest, len(data)))
    system, atmosphere, _ = load_model(parser, args, data)
    config = CompareConfig(
        methods=args.methods, n_starts=args.starts, seed=args.seed, spsa_iterations=args.spsa_iterations,
        adam=ProjectedAdam(max_iterations=args.adam_iterations),
        lbfgs=BoundedLBFGS(max_iterations=args.lbfgs_iterations),
        lm=LeastSquaresFit(max_iterations=args.lm_iterations),
        chunk_size=args.chunk_size, channels=tuple(args.channels),
    )
    tool = "python -m parasim_jax.compare"
    data, data_check = check_data(data, data_path, args.spikes)
    extra = {"argv": list(sys.argv[1:] if argv is None else argv), "data_check": data_check}
    with StopSignals() as signals:  # SIGTERM acts like Ctrl-C; a second signal never stops the numbers
        try:
            result, not_run = compare_keeping_finished(data, config, system=system, atmosphere=atmosphere,
                                                       progress=not args.quiet)
        except ValueError as e:
            parser.error(f"the comparison cannot start on {data_path}: {e}")
        except Exception as e:
            with signals.hold():
                write_stopped_run(out_dir, "failed", f"{type(e).__name__}: {e}", tool=tool, files=RUN_FILES,
                                  extra=extra, summary_names=("compare.json", "summary.json"))
            raise
        how = signals.received[0] if signals.received else "KeyboardInterrupt"
        if result is None:
            with signals.hold():
                write_stopped_run(out_dir, "interrupted", f"{how} before the first method finished", tool=tool,
                                  files=RUN_FILES, extra=extra, summary_names=("compare.json", "summary.json"))
            print(f"interrupted ({how}) before any method finished; wrote {Path(out_dir).resolve()}/compare.json "
                  "(status interrupted, no results)", file=sys.stderr)
            return EXIT_INTERRUPTED
        reason = None
        if not_run:
            reason = f"{how} during {not_run[0]}: methods not run: {', '.join(not_run)}"
            print(f"interrupted ({how}): writing the run folder with the methods that finished "
                  f"({', '.join(result.runs)})", file=sys.stderr)
        s = write_compare_run(result, out_dir, truth=truth_path, status="interrupted" if not_run else "complete",
                              status_reason=reason, not_run=not_run, signals=signals, tool=tool)
    print(f"wrote {Path(out_dir).resolve()}")
    print(compare_table(s))
    w = s["fastest_autodiff_to_spsa_median"]
    if w is not None:
        e = s["methods"][w]
        print(f"fastest autodiff method to SPSA's median final cost ({s['spsa_median_final_cost']:.4g}): "
              f"{e['label']}, {e['time_to_spsa_median_incl_compile_s']:.1f} s incl. compile")
    if s["status"] == "interrupted":
        return EXIT_INTERRUPTED
    return 0 if any(e["n_failed"] < config.n_starts for e in s["methods"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
