"""Simulate the default G-12 drop through a wind table and write a run folder.

``python -m parasim_jax.simulate_cli`` (no options needed) simulates the representative G-12
cargo parachute released at 1,000 m through the bundled wind ``data/default_wind.csv`` and
writes

* ``summary.json`` -- machine-readable results with stable keys (see ``SUMMARY_KEYS``);
* ``trajectory.csv`` -- ``t`` and every output channel (``parasim_jax.OUTPUT_NAMES``);
* ``figures/*.png`` -- 3-D path, ground track, states, flight conditions, outputs;
* ``report.md`` -- a short human summary that links the figures.

The simulator is compiled once; the compile time is measured as the first call's wall
time minus a second, cached call's.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import sys
import time
from pathlib import Path

import numpy as np

from .. import datasets
from ._common import EXIT_INTERRUPTED, add_output_option, check_rules, new_parser, number

DATA_DIR = datasets.root()  # the bundled datasets (parasim_jax.datasets)
DEFAULT_WIND = datasets.path("default_wind.csv")
DEFAULT_DURATION = 120.0
DEFAULT_RATE = 10.0
DEFAULT_ALTITUDE = 1000.0
INITIAL_W = 8.4  # m/s, about the G-12's steady descent rate at sea level
INITIAL_THETA = 0.05  # rad, a small pitch so the run shows the pendulum mode

FIGURES = ("trajectory_3d", "ground_track", "states", "flight_angles", "outputs")
SUMMARY_KEYS = (
    "schema_version", "tool", "created_utc", "parasim_jax_version", "inputs", "system", "params",
    "y0", "final_time_s", "final_state", "landing_time_s", "landing", "descent_rate_m_s", "drift_m",
    "status", "status_message", "num_steps", "compile_time_s", "simulate_time_s", "wall_time_s", "files",
    "run_status", "figures_failed",
)
#: The most output samples one run may ask for (``duration * rate + 1``): beyond it the
#: request is refused before any work rather than ending in an out-of-memory traceback.
MAX_SAMPLES = 1_000_000
#: Every file a run writes (removed first when a folder is reused).
RUN_FILES = ("summary.json", "trajectory.csv", "report.md", *(f"figures/{f}.png" for f in FIGURES))

def default_y0(altitude: float) -> np.ndarray:
    """Initial state of the default drop: ``[0, 0, 8.4, 0, 0, 0, 0, 0.05, 0, 0, 0, -altitude]``."""
    return np.array([0.0, 0.0, INITIAL_W, 0.0, 0.0, 0.0, 0.0, INITIAL_THETA, 0.0, 0.0, 0.0, -float(altitude)])


def _offset(north: float, east: float) -> str:
    """'349 m north, 199 m west' from signed NED offsets."""
    return f"{abs(north):.0f} m {'north' if north >= 0 else 'south'}, {abs(east):.0f} m {'east' if east >= 0 else 'west'}"


def build_parser() -> argparse.ArgumentParser:
    p = new_parser(
        "parasim-simulate", "parasim_jax.simulate_cli",
        (
            "Simulate the default NPS G-12 drop (6-DOF model, ISA atmosphere, NED frame with Z down) "
            "through a time-tabulated wind and write a run folder with summary.json, trajectory.csv, "
            "figures/*.png and report.md. The initial state is "
            f"[u, v, w, p, q, r, phi, theta, psi, X, Y, Z] = [0, 0, {INITIAL_W}, 0, 0, 0, 0, {INITIAL_THETA}, "
            "0, 0, 0, -ALTITUDE]."
        ),
        (
            "Exit status: 0 on success; 1 when the solver reports a failure (the run folder is still "
            "written, see status_message in summary.json); 2 for bad options, a bad wind/system/atmosphere "
            f"file, more than {MAX_SAMPLES:,} samples or an --output that cannot be a folder (all checked "
            "before the work); 130 when Ctrl-C or SIGTERM stopped it."
        ),
    )
    p.add_argument(
        "--wind", type=Path, default=DEFAULT_WIND, metavar="PATH",
        help="wind CSV with columns t [s], wind_x (toward north), wind_y (toward east) [m/s] and optional "
        "wind_z (down) [m/s]; times strictly increasing; held at the end values outside the table",
    )
    add_output_option(p, "simulate", "simulation")
    p.add_argument("--duration", type=number(float, minimum=0, strict=True), default=DEFAULT_DURATION, metavar="SECONDS",
                   help="simulated time from release [s]; the model has no ground, so the flight continues "
                   "below altitude 0 and the landing time is interpolated where altitude crosses 0")
    p.add_argument("--rate", type=number(float, minimum=0, strict=True), default=DEFAULT_RATE, metavar="HZ",
                   help="output sample rate [Hz]; samples at t = 0, 1/rate, ..., duration "
                   "(duration * rate + 1 rows, rounded to whole samples)")
    p.add_argument("--altitude", type=number(float, minimum=0, strict=True), default=DEFAULT_ALTITUDE, metavar="METRES",
                   help="release altitude above the datum (sea level, ISA) [m], i.e. Z0 = -altitude")
    p.add_argument("--system", type=Path, default=None, metavar="JSON",
                   help="the parachute system ({mass_kg, nominal_diameter_m, cd} or {preset: G12}; "
                   "parasim_jax.read_system) (default: the G-12 preset). With a system other than the G-12 the "
                   "release descent rate is the system's steady one")
    p.add_argument("--atmosphere", type=Path, default=None, metavar="JSON",
                   help="the day's atmosphere ({model: isa|site|sounding, ...}; parasim_jax.read_atmosphere) "
                   "(default: the ISA); the datum (Z = 0) is then the site's elevation for a 'site' atmosphere")
    return p


#: The options that only act with others, or exclude each other (:func:`~._common.check_rules`,
#: checked right after parsing); none yet: a new rule goes here, not in ``main``.
OPTION_RULES: tuple = ()


def _jsonable(x):
    a = np.asarray(x)
    return float(a) if a.ndim == 0 else a.tolist()


def system_summary(system) -> dict:
    """ParachuteSystem fields as plain JSON values (tables as breakpoints and values)."""
    out = {}
    for f in dataclasses.fields(system):
        v = getattr(system, f.name)
        if hasattr(v, "x") and hasattr(v, "y"):  # a Table1D
            out[f.name] = {"x_rad": _jsonable(v.x), "value": _jsonable(v.y)}
        else:
            out[f.name] = _jsonable(v)
    return out


def landing_estimate(ts: np.ndarray, outputs: dict) -> dict | None:
    """First crossing of altitude 0 (``Z`` from < 0 to >= 0), linearly interpolated; None if none."""
    alt = -np.asarray(outputs["Z"])
    idx = np.flatnonzero((alt[:-1] > 0) & (alt[1:] <= 0))
    if idx.size == 0:
        return None
    i = int(idx[0])
    f = alt[i] / (alt[i] - alt[i + 1])

    def at(name):
        y = np.asarray(outputs[name])
        return float(y[i] + f * (y[i + 1] - y[i]))

    return {
        "time_s": float(ts[i] + f * (ts[i + 1] - ts[i])),
        "X_north_m": at("X"), "Y_east_m": at("Y"),
        "descent_rate_m_s": at("Zdot"),
        "ground_speed_m_s": float(np.hypot(at("Xdot"), at("Ydot"))),
    }


def descent_rate_stats(ts: np.ndarray, outputs: dict) -> dict:
    """Statistics of Zdot (down positive) over the airborne samples (altitude >= 0)."""
    alt = -np.asarray(outputs["Z"])
    zdot = np.asarray(outputs["Zdot"])
    air = alt >= 0
    if not np.any(air):
        air = np.ones_like(air)
    z = zdot[air]
    return {
        "samples": int(air.sum()),
        "mean": float(z.mean()), "std": float(z.std()), "min": float(z.min()), "max": float(z.max()),
        "initial": float(z[0]), "final_airborne": float(z[-1]),
        "time_of_final_airborne_sample_s": float(np.asarray(ts)[air][-1]),
    }


def _report_text(summary: dict, figures: dict) -> str:
    s = summary
    land = s["landing"]
    d = s["descent_rate_m_s"]
    lines = [
        "# G-12 drop simulation",
        "",
        f"Created {s['created_utc']} by `{s['tool']}` (parasim_jax {s['parasim_jax_version']}).",
        "",
        "## Inputs",
        "",
        f"- wind file: `{s['inputs']['wind_file']}`",
        f"- release altitude {s['inputs']['altitude_m']:.0f} m, duration {s['inputs']['duration_s']:.1f} s, "
        f"{s['inputs']['n_samples']} samples at {s['inputs']['rate_hz']:.3g} Hz",
        f"- system: {'G-12' if s['inputs'].get('system_file') is None else s['inputs']['system_file']}, mass {s['system']['mass']:.4g} kg, S_ref {s['system']['S_ref']:.1f} m^2; "
        "model parameters at their nominal values",
        "",
        "## Results",
        "",
        f"- solver status: **{s['status_message']}** ({s['num_steps']} steps)",
    ]
    if land is not None:
        lines.append(
            f"- lands (altitude 0) at t = {land['time_s']:.1f} s, {_offset(land['X_north_m'], land['Y_east_m'])} "
            f"of the release point, descending at {land['descent_rate_m_s']:.2f} m/s"
        )
    else:
        lines.append(f"- does not reach altitude 0 within {s['inputs']['duration_s']:.1f} s "
                     f"(final altitude {-s['final_state']['Z']:.1f} m)")
    lines += [
        f"- descent rate while airborne: mean {d['mean']:.2f} m/s (min {d['min']:.2f}, max {d['max']:.2f})",
        f"- horizontal drift at the end: {s['drift_m']:.0f} m",
        f"- compile {s['compile_time_s']:.2f} s, simulate {s['simulate_time_s'] * 1e3:.1f} ms, "
        f"whole run {s['wall_time_s']:.1f} s",
        "",
        "The model has no ground: samples after the landing time are below altitude 0.",
        "",
        "## Figures",
        "",
    ]
    for name, rel in figures.items():
        lines += [f"### {name.replace('_', ' ')}", "", f"![{name}]({rel})", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    wall0 = time.perf_counter()
    parser = build_parser()
    args = parser.parse_args(argv)
    check_rules(parser, args, OPTION_RULES)
    from ._common import run_folder

    out_dir = run_folder(parser, args.output, "simulate")  # before any work: a bad folder exits 2 now
    n = args.duration * args.rate
    if not (np.isfinite(n) and n + 1 <= MAX_SAMPLES):
        parser.error(f"--duration {args.duration:g} s at --rate {args.rate:g} Hz asks for {n + 1:.3g} samples; "
                     f"at most {MAX_SAMPLES:,} (lower --rate or --duration)")
    n_intervals = max(1, int(round(n)))

    import parasim_jax as ps
    from parasim_jax.data import load_wind_csv

    atmosphere = ps.ISA()
    system = ps.G12()
    if args.system is not None:
        try:
            system = ps.read_system(args.system)
        except (ValueError, FileNotFoundError) as e:
            parser.error(f"--system: {e}")
    if args.atmosphere is not None:
        from ..model._spec import _load_json_object

        try:  # every error names the file: bad JSON, too deeply nested, not UTF-8, not an object
            spec = _load_json_object(Path(args.atmosphere), "atmosphere file")
            datum = float(spec.get("elevation_m", 0.0)) if isinstance(spec, dict) and spec.get("model") == "site" else 0.0
            atmosphere = ps.read_atmosphere(args.atmosphere, datum)[0]
        except (ValueError, FileNotFoundError, OSError) as e:
            parser.error(f"--atmosphere: {e}")
    if not (0 < args.altitude <= atmosphere.h_max - float(atmosphere.datum_altitude)):
        parser.error(f"--altitude must be in (0, {atmosphere.h_max:.0f}] m, got {args.altitude}")
    try:
        wind = load_wind_csv(args.wind)
    except (ValueError, FileNotFoundError) as e:
        parser.error(f"bad --wind file: {e}")
    wind_t = np.asarray(wind.table.x)
    if args.duration > wind_t[-1]:
        print(f"note: the wind table ends at {wind_t[-1]:.1f} s; after that the wind is held at its last value",
              file=sys.stderr)

    from .._interrupt import StopSignals

    with StopSignals() as signals:  # SIGTERM acts like Ctrl-C; the numbers are written whatever comes after
        written = []  # set once the numbers are on disk: a later interrupt must not replace them
        try:
            return _run(args, n_intervals, out_dir, ps, system, atmosphere, wind, signals, wall0, written)
        except KeyboardInterrupt:
            from .._io import write_stopped_run

            if written:
                return EXIT_INTERRUPTED

            how = signals.received[0] if signals.received else "KeyboardInterrupt"
            with signals.hold():
                write_stopped_run(out_dir, "interrupted", f"{how} before the simulation finished",
                                  tool="python -m parasim_jax.simulate_cli", files=RUN_FILES)
            print(f"interrupted ({how}) before the simulation finished; wrote {out_dir.resolve()}/summary.json "
                  "(status interrupted, no results)", file=sys.stderr)
            return EXIT_INTERRUPTED
        except Exception as e:
            if not written:
                from .._io import write_stopped_run

                with signals.hold():
                    write_stopped_run(out_dir, "failed", f"{type(e).__name__}: {e}",
                                      tool="python -m parasim_jax.simulate_cli", files=RUN_FILES)
            raise


def _run(args, n_intervals, out_dir, ps, system, atmosphere, wind, signals, wall0, written: list) -> int:
    import jax.numpy as jnp

    from parasim_jax.report import (
        flight_condition_series, plot_flight_angles, plot_ground_track, plot_outputs, plot_states,
        plot_trajectory_3d,
    )

    from .._io import atomic_write_json, atomic_write_text, clear_run_folder, figures_failed_markdown, run_header, save_figures

    params = ps.ModelParams()
    y0 = default_y0(args.altitude)
    if args.system is not None:  # start at this system's steady descent rate
        y0[2] = float(ps.expected_descent_rate(system, atmosphere, float(atmosphere.datum_altitude) + args.altitude))
    ts = np.linspace(0.0, args.duration, n_intervals + 1)
    y0_j, ts_j = jnp.asarray(y0), jnp.asarray(ts)

    def run_once():
        t0 = time.perf_counter()
        tr = ps.simulate(system, y0_j, ts_j, params=params, wind=wind, atmosphere=atmosphere)
        tr.states.block_until_ready()
        return tr, time.perf_counter() - t0

    traj, first = run_once()  # compiles
    traj, simulate_time = run_once()  # cached: the run time alone
    compile_time = max(first - simulate_time, 0.0)

    outputs = {k: np.asarray(v) for k, v in traj.outputs.items()}
    states = np.asarray(traj.states)
    status = int(np.asarray(traj.status))
    land = landing_estimate(ts, outputs)
    summary = {
        **run_header("python -m parasim_jax.simulate_cli"),
        "inputs": {
            "wind_file": str(Path(args.wind).resolve()),
            "duration_s": float(args.duration), "rate_hz": float(n_intervals / args.duration),
            "altitude_m": float(args.altitude), "n_samples": int(ts.size),
            "atmosphere": ("ISA, datum at sea level" if args.atmosphere is None
                           else f"{Path(args.atmosphere).resolve()} (datum {float(atmosphere.datum_altitude):g} m MSL)"),
            "system_file": None if args.system is None else str(Path(args.system).resolve()),
            "frame": "NED (X north, Y east, Z down)",
        },
        "system": system_summary(system),
        "params": {n: float(getattr(params, n)) for n in ps.ModelParams.NAMES},
        "y0": dict(zip(ps.STATE_NAMES, map(float, y0))),
        "final_time_s": float(ts[-1]),
        "final_state": dict(zip(ps.STATE_NAMES, map(float, states[-1]))),
        "landing_time_s": None if land is None else land["time_s"],
        "landing": land,
        "descent_rate_m_s": descent_rate_stats(ts, outputs),
        "drift_m": float(np.hypot(states[-1, 9] - y0[9], states[-1, 10] - y0[10])),
        "status": status,
        "status_message": traj.message(),
        "num_steps": int(np.asarray(traj.num_steps)),
        "compile_time_s": compile_time,
        "simulate_time_s": simulate_time,
        "wall_time_s": None,  # filled below
        "files": {"trajectory": "trajectory.csv", "report": "report.md", "figures": {}},
        "run_status": "complete",
        "figures_failed": {},
    }
    assert tuple(summary) == SUMMARY_KEYS
    with signals.hold():  # the numbers first: trajectory.csv and summary.json
        out_dir.mkdir(parents=True, exist_ok=True)
        clear_run_folder(out_dir, RUN_FILES)
        cols = ["t", *ps.OUTPUT_NAMES]
        table = np.column_stack([ts] + [outputs[k] for k in ps.OUTPUT_NAMES])
        buf = io.StringIO()
        np.savetxt(buf, table, delimiter=",", header=",".join(cols), comments="", fmt="%.10g")
        atomic_write_text(out_dir / "trajectory.csv", buf.getvalue())
        summary["wall_time_s"] = time.perf_counter() - wall0
        atomic_write_json(out_dir / "summary.json", summary)
        written.append(True)

    fc = []  # the flight conditions, computed once for the figure that needs them

    def conditions():
        if not fc:
            fc.append(flight_condition_series(traj, system, wind, atmosphere))
        return fc[0]

    makers = {
        "trajectory_3d": lambda: plot_trajectory_3d(traj, title="G-12 drop: 3-D path"),
        "ground_track": lambda: plot_ground_track(traj, wind, title="G-12 drop: ground track and wind"),
        "states": lambda: plot_states(traj, title="G-12 drop: the 12 states"),
        "flight_angles": lambda: plot_flight_angles(traj, system, wind, atmosphere, conditions=conditions(),
                                                    title="G-12 drop: flight conditions"),
        "outputs": lambda: plot_outputs(traj, title="G-12 drop: positions and NED velocities"),
    }
    figures, failed = save_figures(out_dir / "figures", {n: makers[n] for n in FIGURES}, signals=signals, dpi=110)
    with signals.hold():
        summary["files"]["figures"] = figures
        summary["figures_failed"] = failed
        if signals.interrupted:
            summary["run_status"] = "interrupted"
        summary["wall_time_s"] = time.perf_counter() - wall0
        atomic_write_json(out_dir / "summary.json", summary)
        atomic_write_text(out_dir / "report.md", _report_text(summary, figures) + figures_failed_markdown(failed))

    d = summary["descent_rate_m_s"]
    print(f"wrote {out_dir.resolve()}")
    print(f"  status: {summary['status_message']} ({summary['num_steps']} solver steps, compile {compile_time:.1f} s, "
          f"simulate {simulate_time * 1e3:.1f} ms, total {summary['wall_time_s']:.1f} s)")
    if land is not None:
        print(f"  landing: t = {land['time_s']:.1f} s, {_offset(land['X_north_m'], land['Y_east_m'])} of release "
              f"(descent {land['descent_rate_m_s']:.2f} m/s)")
    else:
        print(f"  no landing within {args.duration:g} s: final altitude {-states[-1, 11]:.1f} m, "
              f"drift {summary['drift_m']:.0f} m")
    print(f"  descent rate: mean {d['mean']:.2f} m/s, range {d['min']:.2f}..{d['max']:.2f} m/s")
    if failed:
        print(f"  figures not drawn: {', '.join(f'{k} ({v})' for k, v in failed.items())}", file=sys.stderr)
    if summary["run_status"] == "interrupted":
        return EXIT_INTERRUPTED
    return 0 if status == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
