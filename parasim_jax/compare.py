"""SPSA against exact-gradient estimators on the same data: ``python -m parasim_jax.compare``.

With no options it runs, on the bundled synthetic flight test and from the same 40 starts
as the study: SPSA with the paper's gains, SPSA with calibrated gains, projected Adam,
L-BFGS and Levenberg-Marquardt, and writes a run folder (default
``runs/<UTC timestamp>-compare``) with ``compare.json`` (stable keys), ``compare.md`` (the
table), ``costs.csv`` (one row per method and start) and ``figures/compare.png`` (median cost
with quartile bands against wall time and against simulation-equivalents).
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from datetime import datetime, timezone
from pathlib import Path

from .estimate._compare import METHODS
from .cli._common import add_model_options, load_model
from .run import DEFAULT_DATA, _HelpFormatter, _channels, _number, comma_list, load_data_and_truth

_methods = comma_list(METHODS, "method")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m parasim_jax.compare",
        description=textwrap.fill(
            "Fit the G-12 model to flight-test data with SPSA (paper gains and calibrated gains) and with "
            "gradient-based optimisers through autodiff (projected Adam, L-BFGS, Levenberg-Marquardt) from the "
            "same random starts, and report cost against model evaluations (gradients and Jacobians counted in "
            "measured simulation-equivalents) and against wall time, success rate, median final cost, the error "
            "against the truth (synthetic data) and the time each method needs to reach SPSA's median final "
            "cost.", width=88),
        epilog=textwrap.fill("Exit status: 0 on success; 1 when no method reached a finite cost; 2 for bad "
                             "options or a bad data/truth file.", width=88),
        formatter_class=_HelpFormatter, allow_abbrev=False,
    )
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, metavar="PATH",
                   help="flight-test dataset: <stem>.csv with its <stem>.json sidecar")
    p.add_argument("--truth", type=Path, default=None, metavar="PATH",
                   help="synthetic truth file (default: <stem>.truth.json next to the data, if it exists)")
    p.add_argument("--output", type=Path, default=None, metavar="DIR",
                   help="run folder (default: runs/<YYYYmmdd-HHMMSSZ>-compare, UTC)")
    add_model_options(p)
    p.add_argument("--methods", type=_methods, default=",".join(METHODS), metavar="M1,M2",
                   help=f"comma-separated methods from {','.join(METHODS)}")
    p.add_argument("--starts", type=_number(int, minimum=1), default=40, metavar="N", help="number of starts")
    p.add_argument("--seed", type=_number(int, minimum=0), default=0, metavar="N",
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


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    data_path = Path(args.data)
    from .estimate._compare import CompareConfig, compare_methods
    from .estimate._gradient import BoundedLBFGS, LeastSquaresFit, ProjectedAdam
    from .report._compare_report import compare_table, write_compare_run

    data, truth_path = load_data_and_truth(parser, data_path, args.truth)
    system, atmosphere, _ = load_model(parser, args, data)
    missing = [c for c in args.channels if c not in data.channels]
    if missing:
        parser.error(f"--channels: the data has no channel(s) {', '.join(missing)}")
    config = CompareConfig(
        methods=args.methods, n_starts=args.starts, seed=args.seed, spsa_iterations=args.spsa_iterations,
        adam=ProjectedAdam(max_iterations=args.adam_iterations),
        lbfgs=BoundedLBFGS(max_iterations=args.lbfgs_iterations),
        lm=LeastSquaresFit(max_iterations=args.lm_iterations),
        chunk_size=args.chunk_size, channels=tuple(args.channels),
    )
    out_dir = args.output or Path("runs") / f"{datetime.now(timezone.utc).strftime('%Y%m%d-%H%M%SZ')}-compare"
    try:
        result = compare_methods(data, config, system=system, atmosphere=atmosphere, progress=not args.quiet)
    except ValueError as e:
        parser.error(f"the comparison cannot start on {data_path}: {e}")
    s = write_compare_run(result, out_dir, truth=truth_path)
    print(f"wrote {Path(out_dir).resolve()}")
    print(compare_table(s))
    w = s["fastest_autodiff_to_spsa_median"]
    if w is not None:
        e = s["methods"][w]
        print(f"fastest autodiff method to SPSA's median final cost ({s['spsa_median_final_cost']:.4g}): "
              f"{e['label']}, {e['time_to_spsa_median_incl_compile_s']:.1f} s incl. compile")
    return 0 if any(e["n_failed"] < config.n_starts for e in s["methods"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
