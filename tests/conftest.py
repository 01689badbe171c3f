"""Shared fixtures. x64 is switched on by importing parasim_jax; seeds are fixed.

The suite's compiled programs go to a persistent compilation cache of this checkout,
``.pytest_cache/jax`` (git-ignored), so the two xdist workers and later runs load what another
already compiled; ``PARASIM_JAX_CACHE`` set in the environment (``0`` for none, or a folder)
wins. It must be set before parasim_jax is imported (see ``parasim_jax/_cache.py``).
"""

import os
from pathlib import Path

os.environ.setdefault("PARASIM_JAX_CACHE", str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax"))

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import parasim_jax as ps  # noqa: E402

jax.config.update("jax_enable_x64", True)

RHO = 1.225

#: The longest files (measured on a fresh clone), first in the collection. xdist's loadfile
#: schedule sorts the files by their number of tests (its default reorder, which measured
#: faster than this order alone: see pyproject.toml), so this order only breaks its ties.
LONGEST_FIRST = ("test_notebooks_and_cli.py", "test_real_log_notebook.py", "test_robust_loss.py",
                 "test_study_cli.py", "test_cli_safety.py", "test_simulate_api.py", "test_pool.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order


@pytest.fixture(scope="session")
def g12():
    return ps.G12()


@pytest.fixture(scope="session")
def still_air():
    return ps.ConstantWind()


def steady_descent_speed(system, rho=RHO, cd=0.8):
    """sqrt(2 m g / (rho S_ref C_d)) -- the analytic terminal speed."""
    return float(np.sqrt(2 * float(system.mass) * float(system.gravity) / (rho * float(system.S_ref) * cd)))
