"""What every command-line tool shares: argument types, the help formatter, exit codes, the
option rules (:func:`check_rules`).

The CLIs live in :mod:`parasim_jax.cli` (``python -m parasim_jax.<name>`` is kept for each).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path
from typing import Callable

from .. import datasets

#: The bundled datasets (:mod:`parasim_jax.datasets`: the package data of an installed
#: parasim_jax, or the repository's data/ folder in a checkout).
DATA_DIR = datasets.root()
DEFAULT_DATA = datasets.path("synthetic_g12.csv")
CHANNELS = ("X", "Y", "Z", "Xdot", "Ydot", "Zdot")


EXIT_BAD_INPUT = 2  # argparse's own status for a usage error
EXIT_INTERRUPTED = 130  # the shell's code for a run stopped by Ctrl-C (128 + SIGINT)


#: The largest seed a CLI accepts (JAX's PRNG keys take a signed 64-bit integer).
MAX_SEED = 2**63 - 1


def number(kind, *, minimum=None, strict: bool = False, maximum=None):
    """An argparse type: a finite ``kind`` (int/float) >= (or >, if strict) ``minimum`` and
    <= ``maximum`` (if given)."""

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {'an integer' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None
        if kind is float and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if minimum is not None and (v <= minimum if strict else v < minimum):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {minimum:g}, got {text!r}")
        if maximum is not None and v > maximum:
            raise argparse.ArgumentTypeError(f"must be <= {maximum}, got {text!r}")
        return v

    return parse


def comma_list(choices: tuple[str, ...], what: str):
    """An argparse type: a comma-separated, non-empty list of distinct names from ``choices``."""

    def parse(text: str) -> tuple[str, ...]:
        names = tuple(c.strip() for c in text.split(",") if c.strip())
        unknown = [c for c in names if c not in choices]
        if unknown:
            raise argparse.ArgumentTypeError(f"unknown {what}(s) {', '.join(unknown)}; choose from {','.join(choices)}")
        if not names:
            raise argparse.ArgumentTypeError(f"no {what}s given; choose from {','.join(choices)}")
        dup = sorted({c for c in names if names.count(c) > 1})
        if dup:
            raise argparse.ArgumentTypeError(f"{what}(s) {', '.join(dup)} given more than once")
        return names

    return parse


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Show defaults, except where the help text explains a computed default (None / False)."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


_PACKAGE_DIR = Path(__file__).resolve().parents[1]


def prog(command: str, module: str) -> str:
    """The name a CLI's usage and error lines show, as the user started it: the console command
    (``parasim-run``: ``sys.argv[0]`` is the script), ``python -m <the module run>`` (with
    ``-m``, ``sys.argv[0]`` is the module's file: ``parasim_jax/run.py``,
    ``parasim_jax/cli/run.py``, ``parasim_jax/diagnose/__main__.py``), else (``main()`` called
    from Python) ``python -m <module>``. argparse's own default, the basename of
    ``sys.argv[0]``, would read ``run.py`` or ``__main__.py`` under ``-m``."""
    import os
    import sys

    argv0 = sys.argv[0] if sys.argv and sys.argv[0] else ""
    if os.path.basename(argv0).removesuffix(".exe") == command:
        return command
    path = Path(argv0)
    if path.suffix == ".py":
        try:
            parts = path.resolve().relative_to(_PACKAGE_DIR.parent).with_suffix("").parts
        except (ValueError, OSError):
            parts = ()
        if parts and parts[0] == _PACKAGE_DIR.name:
            return "python -m " + ".".join(parts[:-1] if parts[-1] == "__main__" else parts)
    return f"python -m {module}"


def new_parser(command: str, module: str, description: str, epilog: str | tuple[str, ...]) -> argparse.ArgumentParser:
    """The parser every CLI starts from: its :func:`prog`, the description and the epilog (each
    paragraph of a tuple) filled to 88 columns, :class:`HelpFormatter`, no abbreviated options."""
    import textwrap

    paragraphs = (epilog,) if isinstance(epilog, str) else epilog
    return argparse.ArgumentParser(
        prog=prog(command, module), description=textwrap.fill(description, width=88),
        epilog="\n".join(textwrap.fill(t, width=88) for t in paragraphs),
        formatter_class=HelpFormatter, allow_abbrev=False,
    )


# the names the older CLI modules import
_number = number
_HelpFormatter = HelpFormatter


# --- option rules: a CLI's pure flag-combination checks, as a table beside its parser -------
#
# Each CLI keeps its rules in ``OPTION_RULES`` next to ``build_parser`` and checks them with
# :func:`check_rules` right after parsing; checks that read files or need computed values (the
# data's channels, a checkpoint) stay code. An option counts as given when its value differs
# from its default (so ``--block-tolerance 0`` is not given: 0 is the default).


@dataclasses.dataclass(frozen=True)
class Setting:
    """A state of the options that a rule tests, beyond one option being given: ``test(args)``,
    computed from ``options`` (named, so that a test can check that the parser has them).
    ``name`` is for reading the table (``"calibration"``)."""

    name: str
    options: tuple[str, ...]
    test: Callable[[argparse.Namespace], bool]


@dataclasses.dataclass(frozen=True)
class Requires:
    """``option`` only acts with ``needs`` (an option that must be given too, or a
    :class:`Setting` that must hold): ``option`` given without it exits 2 with ``message``
    (the text, or ``args -> text`` for one that quotes a value)."""

    option: str
    needs: str | Setting
    message: str | Callable[[argparse.Namespace], str]

    def fires(self, parser: argparse.ArgumentParser, args: argparse.Namespace) -> bool:
        return given(parser, args, self.option) and not holds(parser, args, self.needs)


@dataclasses.dataclass(frozen=True)
class Excludes:
    """``option`` and ``other`` (an option, or a :class:`Setting`) exclude each other: both
    given exits 2 with ``message`` (the text, or ``args -> text``)."""

    option: str
    other: str | Setting
    message: str | Callable[[argparse.Namespace], str]

    def fires(self, parser: argparse.ArgumentParser, args: argparse.Namespace) -> bool:
        return given(parser, args, self.option) and holds(parser, args, self.other)


def option_action(parser: argparse.ArgumentParser, option: str) -> argparse.Action:
    """The action of ``parser`` that takes ``option`` (``"--no-blocking"``); a name the parser
    does not have raises ``ValueError`` (a rule table out of step with its parser)."""
    for action in parser._actions:
        if option in action.option_strings:
            return action
    raise ValueError(f"{parser.prog} has no option {option}")


def given(parser: argparse.ArgumentParser, args: argparse.Namespace, option: str) -> bool:
    """Whether ``option`` was given: its value differs from its default."""
    action = option_action(parser, option)
    return getattr(args, action.dest) != parser.get_default(action.dest)


def holds(parser: argparse.ArgumentParser, args: argparse.Namespace, what: str | Setting) -> bool:
    """``what`` given (an option) or true (a :class:`Setting`)."""
    return bool(what.test(args)) if isinstance(what, Setting) else given(parser, args, what)


def rule_options(rule: Requires | Excludes) -> tuple[str, ...]:
    """Every option a rule names: its own, and the other one's or its setting's."""
    other = rule.needs if isinstance(rule, Requires) else rule.other
    return (rule.option, *(other.options if isinstance(other, Setting) else (other,)))


def check_rules(parser: argparse.ArgumentParser, args: argparse.Namespace, rules) -> None:
    """Check ``rules`` (:class:`Requires`, :class:`Excludes`) in their order: the first that
    fires exits through ``parser.error`` (status 2) with its message."""
    for rule in rules:
        if rule.fires(parser, args):
            parser.error(rule.message(args) if callable(rule.message) else rule.message)


def add_model_options(parser: argparse.ArgumentParser) -> None:
    """``--system FILE`` and ``--atmosphere FILE``, shared by every CLI that fits a model."""
    from pathlib import Path

    g = parser.add_argument_group("the model of your flight")
    g.add_argument("--system", type=Path, default=None, metavar="JSON",
                   help="the parachute system: {mass_kg, nominal_diameter_m, cd} scaled from the G-12, or "
                        "{preset: G12} with overrides (parasim_jax.read_system) (default: the G-12 preset)")
    g.add_argument("--atmosphere", type=Path, default=None, metavar="JSON",
                   help="the day's atmosphere: {model: isa|site|sounding, ...} (parasim_jax.read_atmosphere) "
                        "(default: the dataset's own, recorded by the ingest, else the ISA at its datum_altitude_m)")


def _file_error(path, e: BaseException) -> str:
    """The message of a JSON file's error, naming the file where the error does not."""
    if isinstance(e, UnicodeDecodeError):
        return f"{path}: not UTF-8 text (byte {e.start}); save it as UTF-8"
    if isinstance(e, RecursionError):
        return f"{path}: the JSON is nested too deeply"
    return str(e)


def load_model(parser: argparse.ArgumentParser, args, data):
    """``(system, atmosphere)`` from ``--system`` / ``--atmosphere`` (or their defaults), checked
    before any long work: a bad file exits with status 2; data that cannot be the system (its
    descent rate, :func:`parasim_jax.check_system`) gets a warning on stderr."""
    import sys

    from ..model._spec import data_atmosphere, read_system
    from ..model._system import G12

    try:
        system = read_system(args.system) if args.system is not None else G12()
    except (ValueError, FileNotFoundError, RecursionError) as e:
        parser.error(f"--system: {_file_error(args.system, e)}")
    try:
        atmosphere = data_atmosphere(data, args.atmosphere)
    except (ValueError, FileNotFoundError, RecursionError) as e:
        parser.error(f"--atmosphere: {_file_error(args.atmosphere, e)}")
    from ..estimate._descent import check_system

    try:
        chk = check_system(data, system, atmosphere)
    except Exception as e:  # noqa: BLE001 - a check that cannot run must not stop the run
        chk = {"plausible": True, "message": f"not checked ({type(e).__name__}: {e})"}
    if not chk["plausible"]:
        print(f"WARNING: {chk['message']}" + ("" if args.system is not None else " (give --system FILE)"), file=sys.stderr)
    return system, atmosphere, chk

def _snake(name: str) -> str:
    import re

    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def load_effects_file(path) -> dict:
    """The user-written effects of a Python file, for ``--effects FILE.py``.

    The file is run as a Python module (it is the user's own code: pass only files you
    trust). If it defines ``EFFECTS = {label: effect instance}`` that dict is used; otherwise
    every :class:`~parasim_jax.AbstractEffect` subclass defined in the file with a non-empty
    ``parameters`` table, at its defaults ("no effect"), labelled by its class name in
    snake case (``MyGust`` -> ``my_gust``).

    Raises:
        ValueError: the file is missing, is not Python, fails to run (the error names the
            file and line), or defines no estimable effect.
    """
    import importlib.util
    import traceback
    from pathlib import Path

    from ..model._effects import AbstractEffect

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    if path.suffix != ".py":
        raise ValueError(f"{path}: expected a Python file (.py) defining AbstractEffect subclasses")
    name = f"parasim_user_effects_{abs(hash(str(path.resolve())))}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as e:  # the user's code: report where it failed, not a traceback
        tb = [f for f in traceback.extract_tb(e.__traceback__) if Path(f.filename) == path]
        where = f" (line {tb[-1].lineno})" if tb else (f" (line {e.lineno})" if getattr(e, "lineno", None) else "")
        raise ValueError(f"{path}{where}: {type(e).__name__}: {e}") from None
    effects = getattr(module, "EFFECTS", None)
    if effects is not None:
        if not isinstance(effects, dict) or not all(isinstance(k, str) and isinstance(v, AbstractEffect)
                                                    for k, v in effects.items()):
            raise ValueError(f"{path}: EFFECTS must be a dict {{label: AbstractEffect instance}}")
        found = dict(effects)
    else:
        found = {}
        for obj in vars(module).values():
            if (isinstance(obj, type) and issubclass(obj, AbstractEffect) and obj.__module__ == name
                    and getattr(obj, "parameters", None)):
                try:
                    found[_snake(obj.__name__)] = obj()
                except Exception as e:
                    raise ValueError(f"{path}: {obj.__name__}() at its defaults fails: {e}") from None
    empty = [k for k, v in found.items() if not getattr(v, "parameters", None)]
    if empty:
        raise ValueError(f"{path}: effect(s) {', '.join(empty)} declare no estimable `parameters`")
    if not found:
        raise ValueError(f"{path}: defines no AbstractEffect subclass with a `parameters` table (or an EFFECTS dict)")
    return found


def add_output_option(parser, kind: str, what: str) -> None:
    """``--output DIR``, the run folder (default ``runs/<UTC timestamp>-<kind>``, as
    :func:`run_folder` makes it), where an earlier ``what``'s files are replaced."""
    parser.add_argument("--output", type=Path, default=None, metavar="DIR",
                        help=f"run folder to write (created if missing; the files of an earlier {what} there are "
                        f"replaced) (default: runs/<YYYYmmdd-HHMMSSZ>-{kind} in the current directory, UTC)")


def run_folder(parser, output, kind: str, *, option: str = "--output"):
    """The run folder of a CLI: ``output``, or ``runs/<UTC timestamp>-<kind>``, checked before
    any work (:func:`parasim_jax._io.check_output_dir`: not a file, no file among its parents,
    writable); a bad one exits through ``parser.error`` (status 2) naming ``option``. Nothing
    is created here."""
    from datetime import datetime, timezone
    from pathlib import Path

    from .._io import check_output_dir

    out = Path(output) if output else Path("runs") / f"{datetime.now(timezone.utc).strftime('%Y%m%d-%H%M%SZ')}-{kind}"
    try:
        check_output_dir(out)
    except ValueError as e:
        parser.error(f"{option}: {e}")
    return out


def physical_memory_bytes() -> int | None:
    """This machine's physical memory [bytes], or None where the system does not say."""
    import os

    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def memory_guard(parser, options: str, nbytes: float) -> None:
    """Refuse (``parser.error``, exit 2) a request whose arrays alone would need more than
    this machine's physical memory, before any work, instead of an out-of-memory traceback
    (or a swapping machine) later. ``options`` names what to lower, ``nbytes`` is a lower
    estimate of what the request holds in memory."""
    mem = physical_memory_bytes()
    if mem is not None and nbytes > mem:
        parser.error(f"{options}: this request needs at least {nbytes / 2**30:.3g} GiB of memory, more than this "
                     f"machine's {mem / 2**30:.3g} GiB; ask for less")


def study_bytes(n_starts: int, n_iterations: int, n_samples: int, n_parameters: int = 19,
                evaluations_at_once: int = 3) -> float:
    """A lower estimate of a multistart fit's memory [bytes]: the per-iteration history of
    every start (its iterate and six numbers, float64) and one batch of simulations (12
    states and 12 outputs at every sample, ``evaluations_at_once`` per start)."""
    history = float(n_starts) * (float(n_iterations) + 1) * (n_parameters + 6) * 8
    batch = float(n_starts) * n_samples * 24 * 8 * evaluations_at_once
    return history + batch


def truth_path_for(data_path: Path) -> Path:
    """``<dir>/<stem>.truth.json`` next to ``<dir>/<stem>.csv`` (where synthetic truth is kept)."""
    return Path(data_path).with_suffix(".truth.json")


_channels = comma_list(CHANNELS, "channel")


def load_data_and_truth(parser: argparse.ArgumentParser, data_path, truth_path):
    """Read and check ``--data`` and ``--truth`` (default: the truth file next to the data,
    if any) before any long work; bad files exit through ``parser.error`` (status 2).

    Returns:
        ``(FlightData, truth path or None)``.
    """
    data_path = Path(data_path)
    if not data_path.is_file():
        parser.error(f"--data: the data file {str(data_path)!r} does not exist")
    if truth_path is not None and not Path(truth_path).is_file():
        parser.error(f"--truth: the truth file {str(truth_path)!r} does not exist")
    from ..data import read_flight_data, read_truth

    try:
        data = read_flight_data(data_path)
    except (ValueError, FileNotFoundError) as e:
        parser.error(f"--data: {e}")
    if truth_path is None and truth_path_for(data_path).is_file():
        truth_path = truth_path_for(data_path)
    if truth_path is not None:
        try:
            read_truth(truth_path)  # check it now rather than after the long run
        except (ValueError, FileNotFoundError, RecursionError) as e:
            parser.error(f"--truth: {_file_error(truth_path, e)}")
    return data, truth_path


def add_data_check_options(parser: argparse.ArgumentParser) -> None:
    """``--spikes {mask,keep}``: what to do with the spikes the plausibility check finds."""
    parser.add_argument("--spikes", choices=("mask", "keep"), default="mask",
                        help="the data are checked before any fitting (spikes, impossible values, dead channels, a "
                        "flight below the datum, feet/ms/sign/wind-convention mistakes; printed and recorded in the "
                        "summary): mask the spikes it finds (they count as not sampled) or keep them")


def check_data(data, path, spikes: str = "mask", *, quiet: bool = False):
    """The plausibility check of a CLI's dataset (:func:`parasim_jax.data.check_plausibility`),
    before the long work: every finding printed to stderr, the spikes masked (``"mask"``) or
    kept (``"keep"``).

    Returns:
        ``(data, record)``: the data to fit, and the JSON-ready record for the run's summary
        (the report, and ``spikes: "masked" | "kept"``).
    """
    import sys

    from ..data import check_plausibility, mask_spikes

    report = check_plausibility(data, source=str(path))
    record = {**report.to_dict(), "spikes_action": None}
    if report.ok:
        return data, record
    if not quiet:
        print(f"data check of {path}: {len(report.findings)} finding(s):\n{report.summary()}", file=sys.stderr)
    if report.spikes:
        record["spikes_action"] = "masked" if spikes == "mask" else "kept"
        if spikes == "mask":
            data = mask_spikes(data, report)
            if not quiet:
                print(f"  masked {report.n_spikes} spike(s) (not sampled from here on; --spikes keep keeps them)",
                      file=sys.stderr)
        elif not quiet:
            print(f"  kept {report.n_spikes} spike(s) (--spikes keep)", file=sys.stderr)
    return data, record
