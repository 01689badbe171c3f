"""``python -m parasim_jax.simulate_cli``: see :mod:`parasim_jax.cli.simulate` (kept so that old imports work)."""

import sys

from .cli.simulate import FIGURES as FIGURES, RUN_FILES as RUN_FILES, SUMMARY_KEYS as SUMMARY_KEYS
from .cli.simulate import build_parser as build_parser, main as main

if __name__ == "__main__":
    sys.exit(main())
