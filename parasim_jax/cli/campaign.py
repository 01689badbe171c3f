"""Fit a campaign of drops jointly: ``python -m parasim_jax.campaign``.

Shared model factors (theta_1..theta_7), each drop's own initial state, by
:func:`parasim_jax.fit_campaign`. With no data it fits eight synthetic drops of 60 s made on the
spot (:func:`parasim_jax.make_synthetic_campaign`: one canopy, each drop with its own wind,
release attitude and body rates). Writes ``campaign.json``, ``report.md`` and
``figures/campaign.png``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ._common import (
    EXIT_BAD_INPUT, EXIT_INTERRUPTED, add_data_check_options, add_model_options, add_output_option, check_rules,
    new_parser, number,
)

TOOL = "python -m parasim_jax.campaign"


def build_parser():
    p = new_parser(
        "parasim-campaign", "parasim_jax.campaign",
        "Fit several drops of one canopy jointly: the seven model factors (C_d offset and scale, C_m scale, "
        "apparent-mass scales) shared, each drop's initial state its own; standard errors of the shared factors "
        "from all drops together.",
        "Exit status: 0 on success; 2 for bad options or bad files (before any fitting); 130 when interrupted "
        "(the numbers at the last accepted step are written).")
    p.add_argument("data", type=Path, nargs="*", metavar="FLIGHT.csv",
                   help="flight-test datasets (each flight.csv with its flight.json, e.g. from python -m "
                   "parasim_jax.ingest), all with the same number of samples unless --trim (default: eight "
                   "synthetic drops of 60 s made on the spot)")
    p.add_argument("--trim", action="store_true",
                   help="cut every drop to the shortest one's number of samples (one compiled program serves all)")
    p.add_argument("--iterations", type=number(int, minimum=1, maximum=100_000), default=60, metavar="N",
                   help="Levenberg-Marquardt steps at most")
    p.add_argument("--start", type=Path, default=None, metavar="JSON",
                   help="start of the shared factors, {name: value} (e.g. a single drop's estimate); the others "
                   "start at their nominal, clipped into the box (default: all nominal)")
    add_model_options(p)
    add_output_option(p, "campaign", "campaign fit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_data_check_options(p)
    return p


#: The options that only act with others, or exclude each other (:func:`~._common.check_rules`);
#: none yet: a new rule goes here, not in ``main``.
OPTION_RULES: tuple = ()


def _read(parser, path: Path):
    from ..data._flightdata import read_flight_data

    if not path.is_file():
        parser.error(f"{path}: no such file")
    try:
        return read_flight_data(path)
    except (ValueError, FileNotFoundError, RecursionError) as e:
        parser.error(f"{path}: {e}")


def _start(parser, path, shared):
    """The shared start (normalised) from ``--start``, checked: known names, finite numbers inside the box."""
    import math

    import numpy as np

    z = np.clip(np.asarray(shared.to_normalised(shared.nominal)), 0.0, 1.0)
    if path is None:
        return z
    try:
        from .._csv import read_json_text

        values = json.loads(read_json_text(path))
    except (OSError, ValueError, RecursionError) as e:
        parser.error(f"--start: {path}: {e}")
    if not isinstance(values, dict):
        parser.error(f"--start: {path}: expected a JSON object {{name: value}}, got {type(values).__name__}")
    for name, v in values.items():
        if name not in shared.names:
            parser.error(f"--start: {path}: unknown parameter {name!r}; the shared ones are {list(shared.names)}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            parser.error(f"--start: {path}: {name} must be a finite number, got {v!r}")
        p = shared[name]
        if not p.lower <= v <= p.upper:
            parser.error(f"--start: {path}: {name} = {v} lies outside its box [{p.lower}, {p.upper}]")
        z[shared.index(name)] = (v - p.lower) / (p.upper - p.lower)
    return z


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    check_rules(parser, args, OPTION_RULES)
    from ._common import check_data, load_model, run_folder

    out = run_folder(parser, args.output, "campaign")
    if args.data:
        flights = [_read(parser, p) for p in args.data]
        sources = [str(p) for p in args.data]
    else:
        from ..data._synthetic import make_synthetic_campaign

        flights = [d for d, _ in make_synthetic_campaign(8, 60.0)]
        sources = [f"synthetic: {d.name}" for d in flights]
    if args.trim:
        n = min(len(d) for d in flights)
        if n < 2:
            parser.error(f"--trim: the shortest drop has {n} sample(s)")
        flights = [d if len(d) == n else d.subset(t_max=float(d.t[n - 1])) for d in flights]
    else:
        lengths = {len(d) for d in flights}
        if len(lengths) > 1:
            short = min(range(len(flights)), key=lambda i: len(flights[i]))
            parser.error(f"{sources[short]}: {len(flights[short])} samples where {sources[0]} has {len(flights[0])}; "
                         "every drop needs the same number (give --trim to cut all to the shortest)")
    checked, records, systems, atmospheres = [], {}, [], []
    for d, src in zip(flights, sources):
        d, rec = check_data(d, src, args.spikes, quiet=False)
        system, atmosphere, chk = load_model(parser, args, d)
        checked.append(d)
        records[src] = {"data_check": rec, "system_check": chk}
        systems.append(system)
        atmospheres.append(atmosphere)

    from .._interrupt import Interrupted, StopSignals
    from ..estimate._campaign import fit_campaign, make_campaign
    from ..report._campaign_report import write_campaign_run

    try:
        campaign = make_campaign(checked, system=systems, atmosphere=atmospheres)
    except ValueError as e:
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    z0 = _start(parser, args.start, campaign.shared)
    command = " ".join([TOOL, *(argv if argv is not None else sys.argv[1:])])
    extra = {"sources": sources, "checks": records}
    with StopSignals() as signals:  # SIGTERM like Ctrl-C
        try:
            result = fit_campaign(campaign, z0, max_iterations=args.iterations, progress=not args.quiet)
        except ValueError as e:
            print(f"{parser.prog}: error: {e}", file=sys.stderr)
            return EXIT_BAD_INPUT
        except Interrupted as e:
            how = signals.received[0] if signals.received else "KeyboardInterrupt"
            with signals.hold():
                write_campaign_run(e.result, campaign, out, command=command, extra=extra, tool=TOOL,
                                   status="interrupted")
            print(f"interrupted ({how}); wrote {Path(out).resolve()} (the numbers at the last accepted step)",
                  file=sys.stderr)
            return EXIT_INTERRUPTED
        except KeyboardInterrupt:  # before the first step finished: nothing to keep
            from .._io import write_stopped_run
            from ..report._campaign_report import FILES

            how = signals.received[0] if signals.received else "KeyboardInterrupt"
            with signals.hold():
                write_stopped_run(out, "interrupted", f"{how} before the first step finished (run it again)",
                                  tool=TOOL, files=FILES[1:], extra=extra, summary_names=("campaign.json",))
            print(f"interrupted ({how}); wrote {Path(out).resolve()}/campaign.json (status interrupted)",
                  file=sys.stderr)
            return EXIT_INTERRUPTED
        with signals.hold():  # the numbers are written whatever signal comes now
            write_campaign_run(result, campaign, out, command=command, extra=extra, tool=TOOL)
    print(f"wrote {Path(out).resolve()}")
    print(result.table())
    return 0


if __name__ == "__main__":
    sys.exit(main())
