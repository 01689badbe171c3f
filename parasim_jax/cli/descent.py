"""Fit a canopy's drag to one logged descent: ``python -m parasim_jax.descent``.

With no options it fits the bundled real flight (the Prometheus 2022 TeleMetrum log, its
main-canopy descent) with the bundled description of that rocket. ``--data`` takes either a
flight-test dataset (``flight.csv`` + ``flight.json``, e.g. written by ``python -m
parasim_jax.ingest``) or a logger's raw file (ingested on the fly, ``--window``). The
atmosphere is the dataset's own (the day's, recorded by the ingest) unless ``--atmosphere``
is given. Writes ``descent.json``, ``report.md`` and ``figures/descent.png``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from .. import datasets
from ._common import EXIT_BAD_INPUT, EXIT_INTERRUPTED, add_output_option, check_rules, new_parser, number
from .ingest import _window

TOOL = "python -m parasim_jax.descent"  # the summary's "tool", however it was started

LOG_DIR = datasets.root() / "logs"  # the bundled real log (parasim_jax.datasets)
DEFAULT_LOG = datasets.path("logs/prometheus_2022_telemetrum.csv")
DEFAULT_SYSTEM = datasets.path("logs/prometheus_2022_system.json")


def build_parser():
    p = new_parser(
        "parasim-descent", "parasim_jax.descent",
        "Estimate the effective drag coefficient of a canopy, the initial state and a constant wind from one "
        "logged descent, with standard errors (inflated for coloured residuals), flags for estimates on their "
        "bounds, the cost against the noise floor and a check that the data can be the given system.",
        "Exit status: 0 on success; 2 for bad options or bad files (before any fitting).")
    p.add_argument("--data", type=Path, default=DEFAULT_LOG, metavar="PATH",
                   help="flight.csv (with its flight.json) or a logger's raw file")
    p.add_argument("--window", type=_window, default="main", metavar="main|drogue|T0:T1",
                   help="for a raw log: the descent to keep")
    p.add_argument("--system", type=Path, default=DEFAULT_SYSTEM, metavar="JSON",
                   help="the parachute system: {mass_kg, nominal_diameter_m, cd} or {preset: G12} (see read_system)")
    p.add_argument("--atmosphere", type=Path, default=None, metavar="JSON",
                   help="the day's atmosphere (isa, site or sounding; see read_atmosphere) (default: the dataset's own)")
    p.add_argument("--wind", choices=("constant", "profile", "none"), default="constant",
                   help="estimate a constant wind, or a wind profile in height (three knots), or use the data's "
                   "(still air without a record)")
    p.add_argument("--starts", type=number(int, minimum=1), default=2, metavar="N", help="Levenberg-Marquardt starts")
    p.add_argument("--iterations", type=number(int, minimum=1), default=40, metavar="N", help="steps per start")
    add_output_option(p, "descent", "descent fit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    from ._common import add_data_check_options

    add_data_check_options(p)
    return p


#: The options that only act with others, or exclude each other (:func:`~._common.check_rules`,
#: checked right after parsing); none yet: a new rule goes here, not in ``main``.
OPTION_RULES: tuple = ()


def load_data(parser, path: Path, window):
    """A FlightData from ``flight.csv`` or a raw log (ingested); errors exit with status 2."""
    from ..data._flightdata import read_flight_data

    if not path.is_file():
        parser.error(f"--data: {str(path)!r} does not exist")
    try:
        if path.with_suffix(".json").is_file() and path.suffix == ".csv":
            return read_flight_data(path), None
        from ..logs import IngestOptions, ingest

        ing = ingest(path, IngestOptions(window=window))
        return ing.flight, ing
    except (ValueError, FileNotFoundError) as e:
        parser.error(f"--data: {e}")


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    check_rules(parser, args, OPTION_RULES)
    from ._common import run_folder

    out = run_folder(parser, args.output, "descent")
    from ..model._spec import data_atmosphere, read_system

    try:
        system = read_system(args.system)
    except (ValueError, FileNotFoundError) as e:
        parser.error(f"--system: {e}")
    data, _ = load_data(parser, args.data, args.window)
    from ._common import check_data, memory_guard, study_bytes

    memory_guard(parser, "--starts/--iterations", study_bytes(args.starts, args.iterations, len(data), n_parameters=12))

    data, data_check = check_data(data, args.data, args.spikes)
    try:
        atmosphere = data_atmosphere(data, args.atmosphere)
    except (ValueError, FileNotFoundError) as e:
        parser.error(f"--atmosphere: {e}")
    import warnings

    from .._interrupt import StopSignals
    from .._io import write_stopped_run
    from ..estimate._descent import SystemMismatchWarning, fit_descent
    from ..report._descent_report import write_descent_run

    with warnings.catch_warnings(record=True) as caught, StopSignals() as signals:  # SIGTERM like Ctrl-C
        warnings.simplefilter("always", SystemMismatchWarning)
        try:
            fit = fit_descent(data, system, atmosphere, wind=args.wind, starts=args.starts, iterations=args.iterations,
                              progress=not args.quiet)
        except ValueError as e:
            print(f"{parser.prog}: error: {args.data}: {e}", file=sys.stderr)
            return EXIT_BAD_INPUT
        except KeyboardInterrupt:  # a descent fit has no partial result: say so, exit 130
            how = signals.received[0] if signals.received else "KeyboardInterrupt"
            with signals.hold():
                write_stopped_run(out, "interrupted", f"{how} during the fit (a descent fit has no partial result: "
                                  "run it again)", tool=TOOL, files=("report.md", "figures/descent.png"),
                                  extra={"data_check": data_check}, summary_names=("descent.json",))
            print(f"interrupted ({how}); wrote {Path(out).resolve()}/descent.json (status interrupted)", file=sys.stderr)
            return EXIT_INTERRUPTED
        for w in caught:
            print(f"WARNING: {w.message}", file=sys.stderr)
        with signals.hold():  # the numbers are written whatever signal comes now
            write_descent_run(fit, out, command=" ".join([TOOL, *(argv or sys.argv[1:])]),
                              extra={"data_check": data_check}, tool=TOOL)
    print(f"wrote {Path(out).resolve()}")
    print(fit.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
