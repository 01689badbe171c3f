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


def test_the_first_step_only_computes_the_jacobian_at_the_start():
    # the compiled init holds no forward-mode solve (a compile saved on every cold fit): it
    # evaluates the residuals; the first step computes the Jacobian there without moving and
    # counts as no iteration; the second is the first Levenberg-Marquardt step
    est = LeastSquaresFit(max_iterations=3, normal_equations=True)
    z0, lo, hi = jnp.asarray(Z0S[1]), jnp.zeros(4), jnp.ones(4)
    s0 = est.init(residuals, z0, lo, hi)
    assert (int(s0.n_cost), int(s0.n_jac), int(s0.iteration), bool(s0.inner.fresh)) == (1, 0, 0, True)
    assert float(s0.best_cost) == pytest.approx(float(jnp.sum(residuals(z0) ** 2)), rel=1e-14)
    s1 = est.step(residuals, s0, lo, hi)
    assert (int(s1.n_jac), int(s1.iteration), bool(s1.inner.fresh), bool(s1.done)) == (1, 0, False, False)
    np.testing.assert_array_equal(np.asarray(s1.z), np.asarray(s0.z))
    assert float(s1.best_cost) == float(s0.best_cost)
    # the Jacobian in u (z = lo + (hi - lo) (1 + sin u) / 2) against central differences
    u0, h = np.asarray(s0.inner.u), 1e-6
    fd = np.stack([(np.asarray(residuals(0.5 * (1 + jnp.sin(u0 + h * e)))) -
                    np.asarray(residuals(0.5 * (1 + jnp.sin(u0 - h * e))))) / (2 * h) for e in np.eye(4)], axis=1)
    np.testing.assert_allclose(np.asarray(s1.inner.jac), fd, rtol=1e-6, atol=1e-8)
    s2 = est.step(residuals, s1, lo, hi)
    assert (int(s2.n_jac), int(s2.iteration)) == (2, 1)
    assert float(s2.best_cost) < float(s1.best_cost)


def test_the_batch_is_split_over_devices_with_the_same_result(monkeypatch):
    # this iteration (forward mode, jnp.linalg.solve) runs under shard_map; optimistix's does not
    assert LeastSquaresFit(normal_equations=True).shardable and not LeastSquaresFit().shardable
    est = LeastSquaresFit(max_iterations=30, normal_equations=True)
    split = fit_multistart(est, residuals, Z0S, progress=False)
    monkeypatch.setattr(LeastSquaresFit, "shardable", property(lambda self: False))
    plain = fit_multistart(est, residuals, Z0S, progress=False)
    np.testing.assert_allclose(np.asarray(split.z), np.asarray(plain.z), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(split.cost), np.asarray(plain.cost), rtol=1e-10)
    np.testing.assert_array_equal(np.asarray(split.n_iterations), np.asarray(plain.n_iterations))


def test_an_interrupt_counts_the_iterations_not_the_setup_step(monkeypatch):
    # 3 chunks of 2 compiled steps ran before the interrupt: the first step only set up, so 5
    # iterations of the 20 asked for are done (Interrupted counts iterations, as without it)
    import parasim_jax.estimate._gradient as G
    from parasim_jax import Interrupted

    from ._interrupt import interrupt_on_calls

    interrupt_on_calls(monkeypatch, G, "_chunk_batch", {4})
    est = LeastSquaresFit(max_iterations=20, ftol=1e-14, patience=20, normal_equations=True)
    with pytest.raises(Interrupted) as stop:
        fit_multistart(est, residuals, Z0S, chunk_size=2, progress=False)
    assert (stop.value.completed, stop.value.requested) == (5, 20)
    np.testing.assert_array_equal(np.asarray(stop.value.result.n_iterations), 5)
