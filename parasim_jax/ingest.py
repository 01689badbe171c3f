"""``python -m parasim_jax.ingest``: see :mod:`parasim_jax.cli.ingest`."""

import sys

from .cli.ingest import build_parser as build_parser, main as main

if __name__ == "__main__":
    sys.exit(main())
