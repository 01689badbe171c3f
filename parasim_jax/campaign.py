"""``python -m parasim_jax.campaign``: see :mod:`parasim_jax.cli.campaign`."""

import sys

from .cli.campaign import build_parser as build_parser, main as main

if __name__ == "__main__":
    sys.exit(main())
