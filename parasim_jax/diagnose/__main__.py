"""``python -m parasim_jax.diagnose`` (see :mod:`parasim_jax.cli.diagnose`)."""

import sys

from ..cli.diagnose import main

sys.exit(main())
