"""``python -m parasim_jax.descent``: see :mod:`parasim_jax.cli.descent`."""

import sys

from .cli.descent import build_parser as build_parser, main as main

if __name__ == "__main__":
    sys.exit(main())
