"""``python -m parasim_jax.diagnose`` (see :mod:`parasim_jax.diagnose._cli`)."""

import sys

from ._cli import main

sys.exit(main())
