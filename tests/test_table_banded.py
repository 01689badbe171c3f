"""Table1D's tridiagonal spline solve: equal to the dense solve, differentiable, and O(n)."""

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

import parasim_jax as ps
from parasim_jax.model._table import _clamped_spline_second_derivatives


def _dense_second_derivatives(x, y):
    """The clamped-spline system assembled as a dense n x n matrix and solved by LU (the
    previous implementation, written out independently here)."""
    n = len(x)
    h = np.diff(x)
    s = np.diff(y, axis=0) / h.reshape((-1,) + (1,) * (y.ndim - 1))
    A = np.zeros((n, n))
    A[0, 0], A[0, 1] = 2 * h[0], h[0]
    A[-1, -2], A[-1, -1] = h[-1], 2 * h[-1]
    for i in range(1, n - 1):
        A[i, i - 1], A[i, i], A[i, i + 1] = h[i - 1], 2 * (h[i - 1] + h[i]), h[i]
    rhs = np.concatenate([6 * s[:1], 6 * (s[1:] - s[:-1]), -6 * s[-1:]], axis=0)
    return np.linalg.solve(A, rhs.reshape(n, -1)).reshape(y.shape)


@pytest.mark.parametrize("n, k", [(2, None), (3, None), (7, 3), (50, None), (200, 2)])
@pytest.mark.parametrize("seed", [0, 1])
def test_banded_solve_equals_dense_solve(n, k, seed):
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.uniform(0.05, 3.0, n))  # uneven spacing, ratios up to 60
    y = rng.normal(size=(n,) if k is None else (n, k))
    ref = _dense_second_derivatives(x, y)
    scale = np.max(np.abs(ref))
    got_np = _clamped_spline_second_derivatives(x, y)  # SciPy banded path
    assert isinstance(got_np, np.ndarray)
    np.testing.assert_allclose(got_np, ref, rtol=1e-12, atol=1e-12 * scale)
    got_jax = jax.jit(_clamped_spline_second_derivatives)(jnp.asarray(x), jnp.asarray(y))  # traced path
    np.testing.assert_allclose(np.asarray(got_jax), ref, rtol=1e-12, atol=1e-12 * scale)


def test_traced_solve_is_differentiable_with_respect_to_the_values_and_breakpoints():
    rng = np.random.default_rng(3)
    x = np.cumsum(rng.uniform(0.2, 1.0, 9))
    y = rng.normal(size=9)
    xq = 0.5 * (x[3] + x[4])

    def f(x, y):
        return ps.Table1D.from_points(x, y)(xq)

    gx, gy = jax.grad(f, argnums=(0, 1))(jnp.asarray(x), jnp.asarray(y))
    eps = 1e-6
    for i in (0, 3, 4, 8):
        e = np.zeros(9)
        e[i] = eps
        fd_y = (float(f(x, y + e)) - float(f(x, y - e))) / (2 * eps)
        fd_x = (float(f(x + e, y)) - float(f(x - e, y))) / (2 * eps)
        assert float(gy[i]) == pytest.approx(fd_y, rel=1e-6, abs=1e-9)
        assert float(gx[i]) == pytest.approx(fd_x, rel=1e-6, abs=1e-9)
    # forward mode agrees with reverse mode
    t = rng.normal(size=9)
    _, jvp = jax.jvp(lambda y: f(x, y), (jnp.asarray(y),), (jnp.asarray(t),))
    assert float(jvp) == pytest.approx(float(gy @ t), rel=1e-12)


def test_a_million_breakpoint_wind_table_builds_in_seconds():
    n = 1_000_000
    t = 0.01 * np.arange(n)  # 10,000 s at 100 Hz
    rng = np.random.default_rng(4)
    v = np.cumsum(rng.normal(scale=0.05, size=(n, 2)), axis=0)  # a random-walk wind record
    start = time.perf_counter()
    wind = ps.TimeTableWind.from_table(t, v)
    jax.block_until_ready(wind.table.m)
    build = time.perf_counter() - start
    assert build < 5.0, f"building took {build:.2f} s"
    assert wind.table.inverse_spacing == pytest.approx(100.0)
    ref = CubicSpline(t, v, bc_type="clamped")  # SciPy's own spline, an independent implementation
    tq = np.array([0.0, 0.005, 1234.567, 5000.0, 9999.985, t[-1], t[-1] + 5.0])
    got = np.asarray(jax.jit(jax.vmap(lambda tt: wind(tt, jnp.zeros(3))))(jnp.asarray(tq)))
    expected = ref(np.clip(tq, t[0], t[-1]))
    np.testing.assert_allclose(got[:, :2], expected, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(got[:, 2], 0.0)
    np.testing.assert_allclose(got[-1, :2], v[-1], atol=1e-12)  # held at the end value
