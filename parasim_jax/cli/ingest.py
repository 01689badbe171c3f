"""Turn a flight logger's file into a flight-test dataset: ``python -m parasim_jax.ingest LOG``.

Reads an AltOS (TeleMetrum, TeleMega) CSV export, or any CSV through a column/unit mapping
(``--mapping``), finds the site, the day's atmosphere and the flight's events, selects one
canopy's descent (``--window main|drogue|T0:T1``) and writes a run folder (``--output``):

* ``flight.csv`` + ``flight.json`` -- the multi-rate FlightData (each channel at its own
  sensor's times, empty cells where a sensor did not sample), ready for ``run``/``diagnose``;
* ``ingest.json`` -- site, atmosphere, events, window, channels, and everything removed and why;
* ``figures/ingest.png`` -- the whole flight with the events and the window.

Every option is checked, and the output folder too, before the log is read.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ._common import EXIT_BAD_INPUT, EXIT_INTERRUPTED, check_rules, new_parser, number

TOOL = "python -m parasim_jax.ingest"  # the summary's "tool", however it was started


def _window(text: str):
    if text in ("main", "drogue"):
        return text
    try:
        a, b = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be main, drogue or T0:T1 in seconds, got {text!r}") from None
    if not a < b:
        raise argparse.ArgumentTypeError(f"T0:T1 needs T0 < T1, got {text!r}")
    return (a, b)


def _site(text: str):
    try:
        lat, lon = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be LAT,LON in degrees, got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 360):
        raise argparse.ArgumentTypeError(f"{text!r} is not a latitude,longitude in degrees")
    return (lat, lon)


def build_parser() -> argparse.ArgumentParser:
    p = new_parser(
        "parasim-ingest", "parasim_jax.ingest",
        "Read a flight logger's file (an AltOS CSV export, or any CSV through --mapping), detect launch, "
        "apogee, deployments and landing, convert pressure to height through the day's atmosphere and GPS to "
        "north/east at the launch site, select one canopy's descent and write it as a flight-test dataset "
        "with a report of what was done and removed.",
        "Exit status: 0 on success; 2 for bad options, an --output that cannot be a folder (checked before the log "
        "is read) or a log that cannot be ingested (the message names the file, column and row); 130 when Ctrl-C or "
        "SIGTERM stopped it (what was finished is written, status 'interrupted').",
    )
    p.add_argument("log", type=Path, help="the logger's CSV file")
    p.add_argument("--output", type=Path, required=True, metavar="DIR",
                   help="folder to write flight.csv, flight.json, ingest.json and figures/ into (created if missing)")
    p.add_argument("--window", type=_window, default="main", metavar="main|drogue|T0:T1",
                   help="the descent to keep: under the main canopy, under the drogue, or T0:T1 seconds of log time")
    p.add_argument("--mapping", type=Path, default=None, metavar="JSON",
                   help="column/unit mapping for a CSV that is not an AltOS export (see parasim_jax.logs.read_mapping)")
    p.add_argument("--elevation", type=number(float), default=None, metavar="M",
                   help="launch-site elevation [m above mean sea level] (default: the pad's median GPS altitude)")
    p.add_argument("--site", type=_site, default=None, metavar="LAT,LON",
                   help="the NED origin [deg] (default: the pad's median GPS fix)")
    p.add_argument("--temperature", type=number(float), default=None, metavar="DEG_C",
                   help="ground air temperature [deg C] (default: fitted so the baro heights match GPS)")
    p.add_argument("--settle", type=number(float, minimum=0), default=5.0, metavar="S",
                   help="seconds after a deployment before the window starts (opening shock, inflation)")
    p.add_argument("--min-height", type=number(float, minimum=0), default=20.0, metavar="M",
                   help="the window ends this far above the landing level [m]")
    p.add_argument("--name", default=None, help="the dataset's name (default: the log's stem and the window)")
    return p


#: The options that only act with others, or exclude each other (:func:`~._common.check_rules`,
#: checked right after parsing); none yet: a new rule goes here, not in ``main``.
OPTION_RULES: tuple = ()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    check_rules(parser, args, OPTION_RULES)
    from ._common import run_folder

    out = run_folder(parser, args.output, "ingest")  # before the log is read: a bad folder exits 2 now
    if not args.log.is_file():
        parser.error(f"the log file {str(args.log)!r} does not exist")
    mapping = None
    if args.mapping is not None:
        if not args.mapping.is_file():
            parser.error(f"--mapping: {str(args.mapping)!r} does not exist")
        from ..logs import read_mapping

        try:
            mapping = read_mapping(args.mapping)  # checked before the log is read
        except (ValueError, FileNotFoundError) as e:
            parser.error(f"--mapping: {e}")
    from .._interrupt import StopSignals
    from .._io import write_stopped_run
    from ..data._flightdata import MIN_SAMPLES
    from ..logs import IngestOptions, ingest, write_ingest
    from ..logs._write import RUN_FILES

    with StopSignals() as signals:  # SIGTERM acts like Ctrl-C; the numbers are written whatever comes after
        try:
            opts = IngestOptions(window=args.window, elevation_m=args.elevation, site=args.site,
                                 temperature_c=args.temperature, settle_s=args.settle, min_height_m=args.min_height)
            ing = ingest(args.log, opts, mapping=mapping, name=args.name)
        except (ValueError, FileNotFoundError) as e:
            print(f"{parser.prog}: error: {e}", file=sys.stderr)
            return EXIT_BAD_INPUT
        except KeyboardInterrupt:
            how = signals.received[0] if signals.received else "KeyboardInterrupt"
            with signals.hold():
                write_stopped_run(out, "interrupted", f"{how} before the ingest finished", tool=TOOL,
                                  files=RUN_FILES)
            print(f"interrupted ({how}) before the ingest finished; wrote {out.resolve()}/summary.json (status "
                  "interrupted, nothing ingested)", file=sys.stderr)
            return EXIT_INTERRUPTED
        short = {c: ing.flight.n_samples(c) for c in ing.flight.channels if ing.flight.n_samples(c) < MIN_SAMPLES}
        if short:
            print(f"{parser.prog}: error: {args.log}: the window {float(ing.flight.t[0]):.2f}..{float(ing.flight.t[-1]):.2f} s "
                  f"holds too few samples of {', '.join(f'{c} ({n})' for c, n in short.items())}; a flight-data file "
                  f"needs at least {MIN_SAMPLES} per channel (choose a longer --window)", file=sys.stderr)
            return EXIT_BAD_INPUT
        report = write_ingest(ing, out, signals=signals, tool=TOOL)
    if report["status"] == "interrupted":
        print(f"interrupted: wrote {out.resolve()} with the numbers; the figure was skipped", file=sys.stderr)
        return EXIT_INTERRUPTED
    ev = report["events"]["detected"]
    atm = report["atmosphere"]
    print(f"wrote {out.resolve()}")
    print(f"{ing.flight!r}")
    print("events: " + ", ".join(f"{k.replace('_', ' ')} {v:.2f} s" for k, v in ev.items() if v is not None))
    se = f" +- {atm['temperature_se_C']:.1f}" if "temperature_se_C" in atm else ""
    print(f"atmosphere: site {atm['elevation_m']:.0f} m, {atm['pressure_Pa']:.0f} Pa, {atm['temperature_C']:.1f}{se} deg C "
          f"({atm['temperature_from']}); density {atm['density_at_site_kg_m3']:.3f} kg/m^3 "
          f"(ISA {atm['isa_density_at_site_kg_m3']:.3f})")
    w = report["window"]
    print(f"window: {w['t0']:.2f}..{w['t1']:.2f} s ({w['rule']})")
    for r in report["removed"]:
        print(f"removed: {r['count']} {r['what']} ({r['reason']})")
    if "figure_error" in report:
        print(f"the figure failed: {report['figure_error']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
