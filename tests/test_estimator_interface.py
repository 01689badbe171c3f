"""One entry point for every optimiser, and names that mean one thing (issue 21, item 3).

``fit`` / ``fit_multistart`` take an ``SPSA`` as the estimator (with ``key=``) and hand over to
SPSA's own ``minimize`` / ``multistart``, bit for bit; the starts of those are ``z0`` / ``z0s``
(``theta0=`` / ``theta0s=`` still work, with a DeprecationWarning); ``EFFECT_CLASSES`` (classes)
is the clearer name of ``EFFECT_LIBRARY``, beside ``effect_library()`` (instances).
"""

import warnings

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.estimate import SPSA, SPSAResult, minimize, multistart
from parasim_jax.estimate._gradient import ProjectedAdam, _start_keys, fit, fit_multistart

P = 4
TARGET = jnp.array([0.2, 0.7, 0.4, 0.9])
WEIGHTS = jnp.array([1.0, 3.0, 0.5, 2.0])
SPSA20 = SPSA(num_iterations=20)
Z0 = jnp.array([0.5, 0.1, 0.9, 0.3])
Z0S = jnp.array([[0.5, 0.1, 0.9, 0.3], [0.0, 1.0, 0.5, 0.5], [0.8, 0.2, 0.1, 0.6]])


def quadratic(z):
    return jnp.sum(WEIGHTS * (z - TARGET) ** 2)


def _same(a, b):
    """Every leaf of two results equal, bit for bit (NaNs in the same places)."""
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(la, lb):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jr.key_data(x), jr.key_data(y)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_fit_with_spsa_is_minimize_bit_for_bit():
    key = jr.key(7)
    via_fit = fit(SPSA20, quadratic, Z0, key=key, chunk_size=10, progress=False)
    direct = minimize(quadratic, Z0, key, 0, 1, spsa=SPSA20, chunk_size=10, progress=False)
    assert isinstance(via_fit, SPSAResult)
    _same(via_fit, direct)
    assert float(via_fit.best_cost) < float(quadratic(Z0))  # it did minimise
    # the public names are the same functions
    assert ps.fit is fit and ps.fit_multistart is fit_multistart


def test_fit_multistart_with_spsa_is_multistart_bit_for_bit():
    keys = jr.split(jr.key(3), Z0S.shape[0])
    direct = multistart(quadratic, Z0S, keys, 0, 1, spsa=SPSA20, progress=False)
    per_start = fit_multistart(SPSA20, quadratic, Z0S, key=keys, progress=False)
    one_key = fit_multistart(SPSA20, quadratic, Z0S, key=jr.key(3), progress=False)  # split per start
    assert isinstance(per_start, SPSAResult) and per_start.z.shape == Z0S.shape
    _same(per_start, direct)
    _same(one_key, direct)
    # legacy uint32 keys: one (split per start), or one per start (as they are)
    legacy = jr.PRNGKey(3)
    np.testing.assert_array_equal(_start_keys(legacy, 3), jr.split(legacy, 3))
    np.testing.assert_array_equal(_start_keys(jr.split(legacy, 3), 3), jr.split(legacy, 3))


def test_key_is_required_for_spsa_and_refused_by_gradient_estimators():
    with pytest.raises(TypeError, match="needs key="):
        fit(SPSA20, quadratic, Z0, progress=False)
    with pytest.raises(TypeError, match="needs key="):
        fit_multistart(SPSA20, quadratic, Z0S, progress=False)
    with pytest.raises(TypeError, match="deterministic"):
        fit(ProjectedAdam(max_iterations=2), quadratic, Z0, key=jr.key(0), progress=False)
    with pytest.raises(TypeError, match="deterministic"):
        fit_multistart(ProjectedAdam(max_iterations=2), quadratic, Z0S, key=jr.key(0), progress=False)
    with pytest.raises(ValueError, match="one per start"):
        fit_multistart(SPSA20, quadratic, Z0S, key=jr.split(jr.key(0), 2), progress=False)


def test_spsa_refuses_the_options_it_does_not_have():
    k = jr.key(0)
    with pytest.raises(TypeError, match="fn_axes"):
        fit_multistart(SPSA20, quadratic, Z0S, key=k, fn_axes=0, progress=False)
    with pytest.raises(ValueError, match="residual estimator"):
        fit(SPSA20, quadratic, Z0, key=k, loss="huber", progress=False)
    with pytest.raises(TypeError, match="f_scale"):
        fit(SPSA20, quadratic, Z0, key=k, f_scale=2.0, progress=False)
    with pytest.raises(ValueError, match="bound_tol"):
        fit(SPSA20, quadratic, Z0, key=k, bound_tol=0.01, progress=False)
    with pytest.raises(ValueError, match="one box for every start"):
        fit_multistart(SPSA20, quadratic, Z0S, jnp.zeros_like(Z0S), jnp.ones_like(Z0S), key=k, progress=False)
    with pytest.raises(TypeError, match="unexpected keyword"):
        fit(SPSA20, quadratic, Z0, key=k, chunksize=5)


def test_theta0_keywords_are_deprecated_aliases_giving_the_same_result():
    key, keys = jr.key(11), jr.split(jr.key(12), 3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new names and positional calls warn nothing
        new = minimize(quadratic, z0=Z0, key=key, lower=0, upper=1, spsa=SPSA20, progress=False)
        positional = minimize(quadratic, Z0, key, 0, 1, SPSA20, 10, False)
        new_m = multistart(quadratic, z0s=Z0S, keys=keys, lower=0, upper=1, spsa=SPSA20, progress=False)
    with pytest.warns(DeprecationWarning, match="theta0="):
        old = minimize(quadratic, theta0=Z0, key=key, lower=0, upper=1, spsa=SPSA20, progress=False)
    with pytest.warns(DeprecationWarning, match="theta0s="):
        old_m = multistart(quadratic, theta0s=Z0S, keys=keys, lower=0, upper=1, spsa=SPSA20, progress=False)
    _same(new, old)
    _same(new, positional)
    _same(new_m, old_m)
    with pytest.raises(TypeError, match="twice"):
        minimize(quadratic, Z0, key, theta0=Z0, progress=False)
    with pytest.raises(TypeError, match="'z0'"):
        minimize(quadratic, key=key, progress=False)
    with pytest.raises(TypeError, match="'keys'"):
        multistart(quadratic, Z0S, progress=False)


def test_effect_classes_and_effect_library_instances():
    from parasim_jax.model import _library

    assert ps.EFFECT_CLASSES is ps.EFFECT_LIBRARY is _library.EFFECT_CLASSES
    assert all(isinstance(c, type) and issubclass(c, ps.AbstractEffect) for c in ps.EFFECT_CLASSES.values())
    inst = ps.effect_library()
    assert list(inst) == list(ps.EFFECT_CLASSES)
    assert all(isinstance(e, ps.EFFECT_CLASSES[k]) and not isinstance(e, type) for k, e in inst.items())
    assert "instance" in ps.effect_library.__doc__.lower()
