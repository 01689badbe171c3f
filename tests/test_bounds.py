"""The library's one bound rule (``estimate.active_mask``), as every report uses it."""

import warnings

import numpy as np
import pytest

from parasim_jax.estimate import _gradient, _uncertainty
from parasim_jax.estimate._uncertainty import BOUND_TOLERANCE, active_mask


def test_active_mask_marks_bounds_within_the_tolerance_of_the_box():
    lo = np.array([0.0, 0.0, -2.0, 5.0, 1.0])
    hi = np.array([1.0, 10.0, 2.0, 5.0, 3.0])  # the fourth parameter is frozen (lo == hi)
    z = np.array([0.0005, 10.0 - 0.01, -2.0 + 4 * BOUND_TOLERANCE * 1.01, 5.0, 2.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a frozen parameter must not divide by its zero span
        got = active_mask(z, lo, hi)
    assert got.tolist() == [-1, 1, 0, 0, 0]
    # the tolerance is a fraction of each box: 1e-3 of [0, 10] is 0.01, so 0.011 off is free
    assert active_mask(10.0 - 0.011, 0.0, 10.0) == 0
    assert active_mask(10.0 - 0.009, 0.0, 10.0) == 1


def test_active_mask_refuses_a_tolerance_outside_half_the_box():
    for bad in (-1e-3, 0.5, float("nan")):
        with pytest.raises(ValueError, match="bound_tol"):
            active_mask(0.5, 0.0, 1.0, bad)


def test_one_rule_everywhere():
    # the fits' old import path is the same function, and the diagnosis and the uncertainty
    # report call it (no second copy of the rule in their source)
    import inspect

    from parasim_jax.diagnose import _search

    assert _gradient.active_mask is active_mask
    assert _search.active_mask is active_mask
    for mod in (_search, _uncertainty):
        src = inspect.getsource(mod)
        assert "1 - 1e-3" not in src and "1 - BOUND_TOLERANCE" not in src and "1 - tol" not in src
