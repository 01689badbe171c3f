import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

import parasim_jax as ps


def test_spline_matches_scipy_clamped_spline():
    x = np.array([0.0, 1.0, 2.5, 3.0, 5.0])
    y = np.array([1.0, 3.0, -1.0, 0.5, 2.0])
    tab = ps.Table1D.from_points(x, y)
    ref = CubicSpline(x, y, bc_type="clamped")  # zero end slopes, an independent implementation
    xq = np.linspace(0, 5, 101)
    got = jax.vmap(tab)(jnp.asarray(xq))
    np.testing.assert_allclose(got, ref(xq), rtol=0, atol=1e-12)
    np.testing.assert_allclose(jax.vmap(tab.derivative)(jnp.asarray(xq[1:-1])), ref(xq[1:-1], 1), atol=1e-11)


def test_held_constant_and_c1_outside_range():
    tab = ps.Table1D.from_points([0.0, 1.0, 2.0], [0.0, 1.0, 0.5])
    assert float(tab(-3.0)) == pytest.approx(0.0)
    assert float(tab(9.0)) == pytest.approx(0.5)
    # zero slope at the ends: no kink where the hold begins
    g = jax.grad(tab)
    assert abs(float(g(0.0))) < 1e-12 and abs(float(g(2.0))) < 1e-12


def test_vector_valued_table():
    tab = ps.Table1D.from_points([0.0, 10.0, 20.0], [[1.0, 2.0, 0.0], [2.0, 0.0, 0.0], [3.0, -1.0, 0.5]])
    np.testing.assert_allclose(tab(10.0), [2.0, 0.0, 0.0], atol=1e-12)
    assert tab(5.0).shape == (3,)


def test_even_and_odd_symmetry():
    even = ps.Table1D.from_points([0.0, 0.3, 1.0], [0.8, 0.7, 0.3], symmetry="even")
    odd = ps.Table1D.from_points([0.0, 0.3, 1.0], [0.0, 0.1, 0.3], symmetry="odd")
    for a in (0.1, 0.25, 0.7):
        assert float(even(-a)) == pytest.approx(float(even(a)), abs=1e-14)
        assert float(odd(-a)) == pytest.approx(-float(odd(a)), abs=1e-14)
    assert abs(float(jax.grad(even)(0.0))) < 1e-12  # smooth drag at alpha_T = 0


@pytest.mark.parametrize(
    "x, y, match",
    [
        ([0.0, 2.0, 1.0], [1.0, 2.0, 3.0], "decreasing"),
        ([0.0, 1.0, 1.0], [1.0, 2.0, 3.0], "duplicate"),
        ([0.0], [1.0], "at least 2"),
        ([0.0, 1.0], [1.0, 2.0, 3.0], "shape"),
        ([0.0, 1.0], [1.0, np.nan], "NaN"),
    ],
)
def test_bad_tables_raise(x, y, match):
    with pytest.raises(ValueError, match=match):
        ps.Table1D.from_points(x, y)


def test_odd_table_must_vanish_at_zero():
    with pytest.raises(ValueError, match="odd"):
        ps.Table1D.from_points([0.0, 1.0], [0.1, 0.2], symmetry="odd")


def test_equally_spaced_breakpoints_find_the_same_interval_as_counting():
    """A wind table sampled at a fixed rate computes its interval; the values are unchanged."""
    x = 3.0 + 0.1 * np.arange(121)  # 0.1 is not a binary fraction: quotients land on both sides
    rng = np.random.default_rng(0)
    y = rng.normal(size=(121, 3))
    fast = ps.Table1D.from_points(x, y)
    assert fast.inverse_spacing == pytest.approx(10.0)
    counting = ps.Table1D(x=fast.x, y=fast.y, m=fast.m)  # no spacing: compares every breakpoint
    assert counting.inverse_spacing is None
    assert ps.Table1D.from_points([0.0, 1.0, 3.0, 4.0], [0.0, 1.0, 0.0, 1.0]).inverse_spacing is None
    q = np.concatenate([np.asarray(fast.x), np.asarray(fast.x) + 1e-12, np.asarray(fast.x) - 1e-12,
                        rng.uniform(2.0, 16.0, 500), [-np.inf, np.inf]])
    q = jnp.asarray(q)
    for f in ("__call__", "derivative"):
        a = jax.jit(jax.vmap(getattr(fast, f)))(q)
        b = jax.jit(jax.vmap(getattr(counting, f)))(q)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
