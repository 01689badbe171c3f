"""Find what the model is missing: ``python -m parasim_jax.diagnose``.

With no options it diagnoses the bundled hidden-effect dataset
``data/hidden_effects/wind_shear.csv``: it fits the nominal model, analyses its residuals
(statistics, whiteness, cross-correlation with the wind and candidate regressors), its
identifiability, score-tests every effect of the library, refits the promising ones, ranks
them and says in plain words which effect is most likely missing; ``--add EFFECT``
(repeatable) switches effects on one after another and writes the cost ladder with the
residuals before and after. The run folder (default ``runs/<UTC timestamp>-diagnose``)
holds ``diagnosis.json`` (also as ``summary.json``), ``report.md``, ``ranking.csv`` and
``figures/*.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .. import datasets
from ..model._library import EFFECT_LIBRARY
from ._common import EXIT_INTERRUPTED, add_data_check_options, add_model_options, check_data, load_effects_file, load_model
from ._common import MAX_SEED, _channels, _number, add_output_option, check_rules, comma_list, load_data_and_truth, new_parser

DEFAULT_DATA = datasets.path("hidden_effects/wind_shear.csv")  # bundled (parasim_jax.datasets)
_effects = comma_list(tuple(EFFECT_LIBRARY), "effect")


def build_parser() -> argparse.ArgumentParser:
    p = new_parser(
        "parasim-diagnose", "parasim_jax.diagnose",
        "Diagnose what the parachute model is missing for a flight-test dataset: fit the nominal model, test "
        "its residuals, measure which parameters the data identify, test every candidate physical effect of "
        "the library (a score test at 'effect off', then refits of the promising ones with likelihood ratio, "
        "AIC and BIC), and report the most likely missing effect in plain words, with a library-independent "
        "hint from the equation-error force. --add switches effects on and writes the cost ladder.",
        "Effects: " + ", ".join(EFFECT_LIBRARY) + ". Exit status: 0 on success; 2 for bad options or a bad "
        "data/truth/estimate file.",
    )
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, metavar="PATH",
                   help="flight-test dataset: <stem>.csv with its <stem>.json sidecar")
    p.add_argument("--truth", type=Path, default=None, metavar="PATH",
                   help="synthetic truth file, for the report's comparison with the hidden effect "
                        "(default: <stem>.truth.json next to the data, if it exists)")
    add_output_option(p, "diagnose", "diagnosis")
    add_model_options(p)
    add_data_check_options(p)
    p.add_argument("--add", action="append", default=[], metavar="EFFECT",
                   help="switch this effect on (repeatable; in order) and write the cost ladder")
    p.add_argument("--effects", type=Path, action="append", default=[], metavar="FILE.py",
                   help="also test the AbstractEffect subclasses written in this Python file (repeatable; the "
                        "file is run as Python: pass only your own files). Labels: its EFFECTS dict, else the "
                        "class names in snake case")
    p.add_argument("--max-effects", type=_number(int, minimum=0), default=3, metavar="N",
                   help="the most effects the forward selection claims (0: rank only)")
    p.add_argument("--candidates", type=_effects, default=",".join(EFFECT_LIBRARY), metavar="E1,E2",
                   help="the candidate effects to test")
    p.add_argument("--estimate", type=Path, default=None, metavar="JSON",
                   help="current estimate of the base parameters: a JSON object {name: value} (default: "
                        "fit the nominal model by Levenberg-Marquardt)")
    p.add_argument("--top", type=_number(int, minimum=1), default=3, metavar="N",
                   help="candidates refitted whatever their score (the first N by score)")
    p.add_argument("--only-top", action="store_true",
                   help="refit only the --top candidates (default: also every other significant, "
                        "distinguishable one)")
    p.add_argument("--profile", action="append", default=[], metavar="PARAM",
                   help="also compute the profile likelihood of this base parameter (repeatable)")
    p.add_argument("--library-free", action="append", default=[], choices=("air", "force"),
                   help="after the search, also fit a library-free correction: 'air' a smoothing-spline air "
                        "velocity in height, 'force' a force in time, each with standard-error bands and an "
                        "AbstractEffect template (repeatable; ps.diagnose(profiles=...))")
    p.add_argument("--channels", type=_channels, default="X,Y,Z,Xdot,Ydot,Zdot", metavar="X,Y,...",
                   help="measured channels fitted")
    p.add_argument("--starts", type=_number(int, minimum=1), default=4, metavar="N",
                   help="starts of the nominal fit (the nominal model and random theta_1..7)")
    p.add_argument("--iterations", type=_number(int, minimum=1), default=40, metavar="N",
                   help="Levenberg-Marquardt steps per fit")
    p.add_argument("--seed", type=_number(int, minimum=0, maximum=MAX_SEED), default=0, metavar="N",
                   help="seed of the random starts")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


#: The options that only act with others, or exclude each other (:func:`~._common.check_rules`,
#: checked right after parsing); none yet: a new rule goes here, not in ``main``.
OPTION_RULES: tuple = ()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    check_rules(parser, args, OPTION_RULES)
    from ._common import run_folder

    out_dir = run_folder(parser, args.output, "diagnose")
    data, truth_path = load_data_and_truth(parser, args.data, args.truth)
    missing = [c for c in args.channels if c not in data.channels]
    if missing:
        parser.error(f"--channels: the data has no channel(s) {', '.join(missing)}")
    from ._common import memory_guard, study_bytes

    memory_guard(parser, "--starts/--iterations", study_bytes(args.starts, args.iterations, len(data)))
    system, atmosphere, system_check = load_model(parser, args, data)
    from ..model._library import effect_library

    candidates = effect_library(args.candidates)
    for f in args.effects:
        try:
            user = load_effects_file(f)
        except ValueError as e:
            parser.error(f"--effects: {e}")
        clash = [k for k in user if k in candidates]
        if clash:
            parser.error(f"--effects: {f}: label(s) {', '.join(clash)} already taken (library or another file)")
        candidates.update(user)
    not_candidates = [a for a in args.add if a not in candidates]
    if not_candidates:
        parser.error(f"--add: {', '.join(not_candidates)} not among the candidates ({', '.join(candidates)})")
    from ..estimate._parameters import paper_parameters
    from ..estimate._study import first_samples

    try:
        base_names = paper_parameters(first_samples(data)).names
    except Exception:  # noqa: BLE001 -- the diagnosis itself reports what is missing
        base_names = None
    bad = [n for n in args.profile if base_names is not None and n not in base_names]
    if bad:
        parser.error(f"--profile: {', '.join(map(repr, bad))} not base parameter(s) ({', '.join(base_names)})")
    theta = None
    if args.estimate is not None:
        from .._csv import read_json_text

        try:
            theta = json.loads(read_json_text(args.estimate, "estimate file"))
        except json.JSONDecodeError as e:
            parser.error(f"--estimate: cannot read {args.estimate}: {e}")
        except RecursionError:
            parser.error(f"--estimate: {args.estimate}: the JSON is nested too deeply")
        except ValueError as e:  # missing, unreadable or not UTF-8: the message names the file
            parser.error(f"--estimate: {e}")
        if not isinstance(theta, dict) or not all(isinstance(v, (int, float)) for v in theta.values()):
            parser.error("--estimate: expected a JSON object {parameter name: number}")
        unknown = [k for k in theta if base_names is not None and k not in base_names]
        if unknown:
            parser.error(f"--estimate: {args.estimate}: unknown parameter(s) {', '.join(map(repr, unknown))} (the "
                         f"base parameters: {', '.join(base_names)})")
    from .._interrupt import StopSignals
    from .._io import write_stopped_run
    from ..diagnose._search import diagnose
    import matplotlib

    matplotlib.use("Agg")  # figures go to files; no window, no display needed
    from ..report._diagnose_report import RUN_FILES, write_diagnosis_run

    data, data_check = check_data(data, args.data, args.spikes)
    extra = {"argv": list(sys.argv[1:] if argv is None else argv), "data_check": data_check}
    tool = "python -m parasim_jax.diagnose"
    finished: dict = {}  # the stages done, kept if it is interrupted
    with StopSignals() as signals:  # SIGTERM like Ctrl-C
        try:
            diag = diagnose(data, candidates, theta=theta, channels=tuple(args.channels), finished=finished,
                            top=args.top, refit_all_significant=not args.only_top, add=args.add,
                            n_starts=args.starts, iterations=args.iterations, seed=args.seed, progress=not args.quiet,
                            system=system, atmosphere=atmosphere, max_effects=args.max_effects,
                            profiles=tuple(args.library_free))
        except (ValueError, KeyError) as e:
            parser.error(f"the diagnosis cannot run on {args.data}: {e}")
        except KeyboardInterrupt:
            how = signals.received[0] if signals.received else "KeyboardInterrupt"
            if "nominal_theta" in finished:
                est = Path(out_dir) / "nominal_estimate.json"
                why = (f"{how} after the nominal fit (kept: extra.finished.nominal_theta and {est.name}; run again "
                       f"with --estimate {est} to skip that fit)")
            else:
                est, why = None, f"{how} during the nominal fit (nothing had finished: run it again)"
            with signals.hold():
                write_stopped_run(out_dir, "interrupted", why, tool=tool, files=RUN_FILES, extra={**extra, "finished":
                                  finished}, summary_names=("diagnosis.json", "summary.json"))
                if est is not None:
                    from .._io import atomic_write_json

                    atomic_write_json(est, finished["nominal_theta"])
            print(f"interrupted: {why}; wrote {Path(out_dir).resolve()}/summary.json (status interrupted)",
                  file=sys.stderr)
            return EXIT_INTERRUPTED
        profiles, status, reason = [], "complete", None
        try:
            for name in args.profile:
                if name not in diag.search.base.names:
                    parser.error(f"--profile: {name!r} is not a base parameter ({', '.join(diag.search.base.names)})")
                p = diag.search.base[name]
                import numpy as np

                profiles.append(diag.search.profile(diag.nominal.theta, name, np.linspace(p.lower, p.upper, 8)))
        except KeyboardInterrupt:  # the diagnosis is complete: write it, without the profiles left
            status = "interrupted"
            reason = (f"{signals.received[0] if signals.received else 'KeyboardInterrupt'} during the profiles: the "
                      f"diagnosis is complete; profiles computed: {len(profiles)} of {len(args.profile)}")
        with signals.hold():  # the numbers are written whatever comes now; a signal skips the figures left
            s = write_diagnosis_run(diag, out_dir, truth=truth_path, extra=extra, status=status,
                                    status_reason=reason, signals=signals, tool=tool)
            if profiles:
                from .._io import atomic_write_json

                s["profiles"] = profiles
                for nm in ("diagnosis.json", "summary.json"):
                    atomic_write_json(Path(out_dir) / nm, s)
    print(f"wrote {Path(out_dir).resolve()}")
    print(diag.verdict)
    if "truth" in s:
        t = s["truth"]
        print(f"truth: hidden {', '.join(t['hidden_effects']) or 'nothing'}; found: {t['found_hidden']}")
    if s["status"] == "interrupted":
        print(f"interrupted: {s.get('status_reason')}", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0


if __name__ == "__main__":
    sys.exit(main())
