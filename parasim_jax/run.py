"""``python -m parasim_jax.run``: see :mod:`parasim_jax.cli.run` (kept so that old imports work)."""

import sys

from .cli.run import build_parser as build_parser, main as main, study_config as study_config
from .cli.run import (  # noqa: F401 (their old home, kept importable)
    CHANNELS, DATA_DIR, DEFAULT_DATA, load_data_and_truth, truth_path_for,
)

if __name__ == "__main__":
    sys.exit(main())
