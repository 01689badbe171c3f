"""``LeastSquaresFit(normal_equations=True)``: the Levenberg-Marquardt iteration written here
(the robust losses') for ordinary least squares, checked against scipy's
``least_squares`` (an implementation no one here wrote) and against optimistix's solver."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

from parasim_jax import fit, fit_multistart
from parasim_jax.estimate._gradient import STOP_FTOL, STOP_MAX_ITERATIONS, STOP_SOLVER, LeastSquaresFit

T = np.linspace(0.0, 4.0, 40)
TRUE = np.array([2.0, 0.7, 0.3, 1.3])  # a decaying oscillation: amplitude, rate, offset, frequency
NOISE = 0.01 * np.sin(17.0 * T)  # fixed "noise": the optimum is not the truth
Y = TRUE[0] * np.exp(-TRUE[1] * T) * np.cos(TRUE[3] * T) + TRUE[2] + NOISE
LO, HI = np.array([0.0, 0.0, -1.0, 0.5]), np.array([5.0, 3.0, 1.0, 2.5])


def residuals(z):  # z in the unit box
    p = LO + (HI - LO) * z
    return p[0] * jnp.exp(-p[1] * T) * jnp.cos(p[3] * T) + p[2] - Y


def _scipy_optimum(z0):
    res = least_squares(lambda z: np.asarray(residuals(jnp.asarray(z))), z0, bounds=(0.0, 1.0), method="trf",
                        ftol=1e-15, xtol=1e-15, gtol=1e-15)
    return res.x, 2 * res.cost


Z0S = np.array([[0.5, 0.5, 0.5, 0.5], [0.2, 0.6, 0.7, 0.35], [0.7, 0.1, 0.4, 0.45]])


@pytest.mark.parametrize("counts_rejected", [True, False])
def test_reaches_scipys_optimum_from_every_start(counts_rejected):
    est = LeastSquaresFit(max_iterations=200, ftol=1e-14, patience=20, normal_equations=True,
                          patience_counts_rejected=counts_rejected)
    res = fit_multistart(est, residuals, Z0S, progress=False)
    for i, z0 in enumerate(Z0S):
        z_ref, c_ref = _scipy_optimum(z0)
        assert float(res.cost[i]) == pytest.approx(c_ref, rel=1e-10)
        np.testing.assert_allclose(np.asarray(res.z[i]), z_ref, atol=1e-6)
        assert int(res.stop[i]) in (STOP_SOLVER, STOP_FTOL)


def test_agrees_with_optimistix_at_the_optimum():
    kw = dict(max_iterations=200, ftol=1e-14, patience=20)
    native = fit_multistart(LeastSquaresFit(normal_equations=True, **kw), residuals, Z0S, progress=False)
    optx = fit_multistart(LeastSquaresFit(**kw), residuals, Z0S, progress=False)
    np.testing.assert_allclose(np.asarray(native.cost), np.asarray(optx.cost), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(native.z), np.asarray(optx.z), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(native.plain_cost), np.asarray(native.cost))  # linear: H = r.r
    # one Jacobian per step and one at the start
    np.testing.assert_array_equal(np.asarray(native.n_jac), np.asarray(native.n_iterations) + 1)


def test_a_rejected_step_does_not_count_towards_patience_when_asked():
    # every trial point fails (non-finite residuals anywhere but the start), so every step is
    # rejected: counted, patience stops the fit; not counted, it runs to max_iterations
    z0 = jnp.full(4, 0.5)

    def only_the_start(z):
        away = jnp.any(z != z0)
        return jnp.where(away, jnp.nan, residuals(z))

    kw = dict(max_iterations=12, ftol=1e-3, patience=3, normal_equations=True)
    a = fit(LeastSquaresFit(patience_counts_rejected=True, **kw), only_the_start, z0, progress=False)
    b = fit(LeastSquaresFit(patience_counts_rejected=False, **kw), only_the_start, z0, progress=False)
    assert (int(a.stop), int(a.n_iterations)) == (STOP_FTOL, 3)
    assert (int(b.stop), int(b.n_iterations)) == (STOP_MAX_ITERATIONS, 12)
    for r in (a, b):  # never left the start
        np.testing.assert_array_equal(np.asarray(r.z), np.asarray(z0))
