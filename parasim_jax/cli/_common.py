"""What every command-line tool shares: argument types, the help formatter, exit codes.

The CLIs live in :mod:`parasim_jax.cli` (``python -m parasim_jax.<name>`` is kept for each).
"""

from __future__ import annotations

import argparse
import math

EXIT_BAD_INPUT = 2  # argparse's own status for a usage error
EXIT_INTERRUPTED = 130  # the shell's code for a run stopped by Ctrl-C (128 + SIGINT)


def number(kind, *, minimum=None, strict: bool = False):
    """An argparse type: a finite ``kind`` (int/float) >= (or >, if strict) ``minimum``."""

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




# the names the older CLI modules import
_number = number
_HelpFormatter = HelpFormatter
