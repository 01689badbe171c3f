"""``python -m parasim_jax.compare``: see :mod:`parasim_jax.cli.compare` (kept so that old imports work)."""

import sys

from .cli.compare import build_parser as build_parser, compare_keeping_finished as compare_keeping_finished
from .cli.compare import main as main

if __name__ == "__main__":
    sys.exit(main())
