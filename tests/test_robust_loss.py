"""Robust losses (``loss=``, ``f_scale=``) of the least-squares fits, and the bound report.

``scipy.optimize.least_squares`` is the independent implementation: it minimises the same
robust cost (its ``cost`` is half of ours) of the same residual function, wrapped in NumPy,
by its own trust-region method (``trf``, with the box as bounds, where ours works in the
sin-transformed coordinates), so agreeing minimisers test the loss, its rescaling and the
iteration. The flight is the bundled synthetic G-12 drop cut to 40 s (41 samples at 1 Hz;
truth ``Z0 = -1200 m``), with one 500 m spike put into its Z channel.
The flight's tests run under the ``slow`` marker (``make test-all``); the default suite
checks every loss against scipy on an analytic problem.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import subprocess
import sys
from pathlib import Path

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.optimize import least_squares

import parasim_jax as ps
from parasim_jax.data import PAPER_CHANNELS, FlightData
from parasim_jax.estimate import _gradient as G
from parasim_jax.estimate._gradient import (
    LOSSES, STOP_SOLVER, LeastSquaresFit, ProjectedAdam, active_mask, fit, fit_multistart, fit_pooled, robust_cost,
)

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "data" / "synthetic_g12.csv"
SPIKE_ROW, SPIKE_M = 20, 500.0  # one 500 m outlier in Z at t = 20 s
FREE = ("cd_offset", "w0", "Z0")  # the initial altitude, and the two others that shape the Z channel

# -- an analytic problem (cheap to compile) ---------------------------------------------------

_T = jnp.linspace(0.0, 1.0, 40)
_TRUTH = jnp.array([0.6, 0.4, 0.3])
_SIGMA = 0.01


def _model(z):
    return 3.0 * z[0] * jnp.exp(-2.0 * z[1] * _T) + z[2]


_Y = np.asarray(_model(_TRUTH)) + _SIGMA * np.random.default_rng(0).standard_normal(_T.shape)
_Y[17] += 5.0  # an outlier of 500 sigma
_Y = jnp.asarray(_Y)


def _res(z):
    """Weighted residuals [noise sigmas] of the analytic problem, one outlier among 40."""
    return (_Y - _model(z)) / _SIGMA


# tight tolerances, so that both implementations end at the minimiser to ~1e-9
_TIGHT = dict(solver=optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12), max_iterations=300, ftol=1e-14, patience=30)
_SCIPY_TOL = dict(ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=2000)


def _scipy(fun, jac, z0, lower, upper, loss, f_scale=1.0):
    return least_squares(fun, np.asarray(z0, dtype=float), jac=jac, bounds=(np.asarray(lower), np.asarray(upper)),
                         loss=loss, f_scale=f_scale, **_SCIPY_TOL)


_res_np = jax.jit(_res)
_jac_np = jax.jit(jax.jacfwd(_res))


@pytest.mark.parametrize("loss", LOSSES)
def test_every_loss_reaches_scipys_minimiser_on_an_analytic_problem(loss):
    f_scale = 2.0 if loss == "huber" else 1.0  # one loss with another scale
    z0 = jnp.full(3, 0.5)
    res = fit(LeastSquaresFit(**_TIGHT), _res, z0, loss=loss, f_scale=f_scale, progress=False)
    ref = _scipy(lambda z: np.asarray(_res_np(z)), lambda z: np.asarray(_jac_np(z)), z0, 0.0, 1.0, loss, f_scale)
    assert ref.success
    # measured: at most 1.3e-8 apart (the linear fit has z[2] on its bound; scipy ends 1e-19 inside)
    np.testing.assert_allclose(np.asarray(res.z), ref.x, rtol=0, atol=1e-7)
    assert float(res.cost) == pytest.approx(2.0 * ref.cost, rel=1e-12)  # our H is twice scipy's cost
    assert res.loss == loss and res.f_scale == f_scale
    r = np.asarray(_res(res.z))
    assert float(res.plain_cost) == pytest.approx(float(r @ r), rel=1e-12)
    assert float(res.cost) == pytest.approx(float(robust_cost(r, loss, f_scale)), rel=1e-12)
    if loss == "linear":
        assert float(res.cost) == float(res.plain_cost)
    else:  # the outlier costs far less than its square
        assert float(res.cost) < 0.05 * float(res.plain_cost)
        assert int(res.stop) in (STOP_SOLVER, G.STOP_FTOL) and int(res.n_iterations) < _TIGHT["max_iterations"]
    np.testing.assert_array_equal(np.asarray(res.active_mask), ref.active_mask)


def test_robust_cost_follows_scipys_definitions():
    r = np.array([0.0, 0.3, -1.0, 2.5, -40.0])
    f = 1.7
    z = (r / f) ** 2
    rho = {"linear": z, "soft_l1": 2 * (np.sqrt(1 + z) - 1), "huber": np.where(z <= 1, z, 2 * np.sqrt(z) - 1),
           "cauchy": np.log1p(z), "arctan": np.arctan(z)}
    for loss in LOSSES:
        assert float(robust_cost(r, loss, f)) == pytest.approx(f**2 * rho[loss].sum(), rel=1e-13)
    assert float(robust_cost(r)) == float(r @ r)
    assert float(robust_cost(np.array([1.0, np.inf]), "soft_l1")) == np.inf
    assert float(robust_cost(np.array([1.0, np.inf]), "arctan")) == np.inf  # not its finite limit


def test_robust_rescale_gives_scipys_gradient_and_gauss_newton_hessian():
    rng = np.random.default_rng(3)
    r, J = rng.normal(0, 3, 30), rng.normal(size=(30, 4))
    u = jnp.zeros(4)
    for loss in LOSSES[1:]:
        rs, js = G.robust_rescale(jnp.asarray(r), jnp.asarray(J), loss, 1.3)
        # J_s^T r_s is half the gradient of the robust cost of the linear model r + J u
        grad = jax.grad(lambda v: robust_cost(jnp.asarray(r) + jnp.asarray(J) @ v, loss, 1.3))(u)
        np.testing.assert_allclose(2 * np.asarray(js.T @ rs), np.asarray(grad), rtol=1e-10, atol=1e-12)
        if loss == "soft_l1":  # rho' + 2 rho'' z > 0 everywhere: J_s^T J_s is half the exact Hessian
            hess = jax.hessian(lambda v: robust_cost(jnp.asarray(r) + jnp.asarray(J) @ v, loss, 1.3))(u)
            np.testing.assert_allclose(2 * np.asarray(js.T @ js), np.asarray(hess), rtol=1e-10)


# -- the default "linear" loss is the previous code's fit (bit for bit; the pool to a few ulps) ----

#: The last commit of ``_gradient.py`` before the loss option (its LM path is the linear one).
_BEFORE = "a1bf853e238669dc6194b15bd5ffd59ce0c7b5af"


def _module_before():
    try:
        src = subprocess.run(["git", "show", f"{_BEFORE}:parasim_jax/estimate/_gradient.py"], cwd=REPO,
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip(f"git history with commit {_BEFORE} is not available")
    name = "parasim_jax.estimate._gradient_before_loss"
    if name not in sys.modules:
        mod = importlib.util.module_from_spec(importlib.util.spec_from_loader(name, loader=None))
        mod.__package__ = "parasim_jax.estimate"
        sys.modules[name] = mod  # dataclasses look their module up there
        exec(compile(src, "_gradient_before_loss.py", "exec"), mod.__dict__)
    return sys.modules[name]


class _Shifted(eqx.Module):
    centre: jnp.ndarray

    def __call__(self, z):
        return jnp.concatenate([_res(z) / 100.0, z - self.centre])


def test_linear_loss_reproduces_the_fit_before_the_option_exactly():
    old = _module_before()
    z0s = jnp.array([[0.5, 0.5, 0.5], [0.9, 0.1, 0.8], [0.2, 0.9, 0.05]])
    before = old.fit_multistart(old.LeastSquaresFit(max_iterations=60), _res, z0s, progress=False, chunk_size=7)
    for kwargs in ({}, {"loss": "linear"}, {"loss": "linear", "f_scale": 3.0}):
        now = fit_multistart(LeastSquaresFit(max_iterations=60), _res, z0s, progress=False, chunk_size=7, **kwargs)
        for field in ("z", "cost", "n_iterations", "n_jac", "stop"):
            np.testing.assert_array_equal(np.asarray(getattr(now, field)), np.asarray(getattr(before, field)))
        np.testing.assert_array_equal(np.asarray(now.history.z), np.asarray(before.history.z))
        np.testing.assert_array_equal(np.asarray(now.plain_cost), np.asarray(before.cost))
        assert now.loss == "linear"
    # the work pool too (per-start functions)
    centre = np.array([[0.2, 0.3, 0.4], [0.6, 0.5, 0.1], [0.3, 0.3, 0.9]])
    lo, hi = np.zeros((3, 3)), np.ones((3, 3))
    pb = old.fit_pooled(old.LeastSquaresFit(max_iterations=40), _Shifted(centre), z0s, lo, hi, fn_axes=_Shifted(0),
                        lanes=2, chunk_size=3)
    pn = fit_pooled(LeastSquaresFit(max_iterations=40), _Shifted(centre), z0s, lo, hi, fn_axes=_Shifted(0), lanes=2,
                    chunk_size=3, loss="linear")
    pd = fit_pooled(LeastSquaresFit(max_iterations=40), _Shifted(centre), z0s, lo, hi, fn_axes=_Shifted(0), lanes=2,
                    chunk_size=3)
    # the option itself changes nothing, bit for bit
    for field in ("z", "cost", "n_iterations"):
        np.testing.assert_array_equal(getattr(pn, field), getattr(pd, field))
    # Against the code before the option: the same steps and stops; the iterates agree to a few
    # ulps, not bit for bit, since optimistix is given the Jacobian materialised in one forward
    # pass (_jacobian_in_one_pass, jac="bwd") instead of linearising the residuals (measured:
    # 2.2e-16 absolute on these z in [0, 1]).
    np.testing.assert_array_equal(pn.n_iterations, pb.n_iterations)
    np.testing.assert_allclose(pn.z, pb.z, rtol=0, atol=1e-14)
    np.testing.assert_allclose(pn.cost, pb.cost, rtol=1e-12, atol=1e-300)


def test_pooled_robust_fit_equals_the_batched_one():
    centre = np.array([[0.2, 0.3, 0.4], [0.6, 0.5, 0.1], [0.3, 0.3, 0.9]])
    z0s = np.array([[0.5, 0.5, 0.5], [0.9, 0.1, 0.8], [0.2, 0.9, 0.05]])
    lo, hi = np.zeros((3, 3)), np.ones((3, 3))
    est = LeastSquaresFit(max_iterations=40)
    pooled = fit_pooled(est, _Shifted(centre), z0s, lo, hi, fn_axes=_Shifted(0), lanes=2, chunk_size=3,
                        loss="cauchy", f_scale=0.5)
    batch = fit_multistart(est, _Shifted(centre), z0s, lo, hi, fn_axes=_Shifted(0), progress=False, chunk_size=3,
                           loss="cauchy", f_scale=0.5)
    for field in ("z", "cost", "plain_cost", "n_iterations", "stop", "active_mask"):
        np.testing.assert_array_equal(np.asarray(getattr(pooled, field)), np.asarray(getattr(batch, field)))
    assert pooled.loss == batch.loss == "cauchy" and pooled.f_scale == 0.5
    assert np.all(np.asarray(pooled.plain_cost) > np.asarray(pooled.cost))


# -- bounds ----------------------------------------------------------------------------------


def _bounded(z):
    """Residuals whose box optimum has z[1] on its upper and z[2] on its lower bound."""
    return jnp.array([3.0, 2.0, 1.0, 0.5]) * (z - jnp.array([0.3, 1.4, -0.2, 0.6]))


@pytest.mark.parametrize("loss", ["linear", "soft_l1"])
def test_a_parameter_pushed_onto_its_bound_is_reported(loss):
    z0 = jnp.full(4, 0.5)
    res = fit(LeastSquaresFit(**_TIGHT), _bounded, z0, loss=loss, progress=False)
    ref = _scipy(lambda z: np.asarray(_bounded(jnp.asarray(z))), lambda z: np.asarray(jax.jacfwd(_bounded)(z)),
                 z0, 0.0, 1.0, loss)
    np.testing.assert_array_equal(np.asarray(res.active_mask), [0, 1, -1, 0])
    np.testing.assert_array_equal(np.asarray(res.active_mask), ref.active_mask)
    np.testing.assert_allclose(np.asarray(res.z), ref.x, atol=1e-7)
    names = ("a", "b", "c", "d")
    assert res.on_bounds(names) == {"b": "upper", "c": "lower"}
    text = res.summary(names)
    assert "on a bound: b (upper), c (lower)" in text and loss in text
    assert str(res) == res.summary()
    # a box that the optimum lies inside: nothing on a bound
    free = fit(LeastSquaresFit(**_TIGHT), _bounded, z0, -1.0, 2.0, loss=loss, progress=False)
    np.testing.assert_array_equal(np.asarray(free.active_mask), [0, 0, 0, 0])
    assert "on a bound: none" in free.summary()


def test_active_mask_tolerance_and_frozen_parameters():
    lo, hi = np.array([0.0, 0.0, 0.0, 0.5]), np.array([1.0, 2.0, 1.0, 0.5])
    z = np.array([0.0009, 1.9985, 0.5, 0.5])
    np.testing.assert_array_equal(active_mask(z, lo, hi), [-1, 1, 0, 0])  # frozen (lo == hi): 0
    np.testing.assert_array_equal(active_mask(z, lo, hi, bound_tol=1e-4), [0, 0, 0, 0])
    with pytest.raises(ValueError, match="bound_tol"):
        active_mask(z, lo, hi, bound_tol=0.5)


# -- argument errors -------------------------------------------------------------------------


def test_bad_loss_arguments_raise_clear_errors():
    z0 = jnp.full(3, 0.5)
    with pytest.raises(ValueError, match="unknown loss 'l1'; choose one of 'linear', 'soft_l1', 'huber'"):
        fit(LeastSquaresFit(), _res, z0, loss="l1", progress=False)
    with pytest.raises(ValueError, match="unknown loss"):
        LeastSquaresFit(loss="Huber")
    for bad in (0.0, -1.0, np.nan, np.inf, "big", True):
        with pytest.raises(ValueError, match="f_scale must be a finite number > 0"):
            fit(LeastSquaresFit(), _res, z0, loss="soft_l1", f_scale=bad, progress=False)
    with pytest.raises(ValueError, match="f_scale must be a finite number > 0"):
        LeastSquaresFit(loss="huber", f_scale=-2.0)
    with pytest.raises(ValueError, match="needs a residual estimator"):
        fit(ProjectedAdam(max_iterations=2), lambda z: jnp.sum(_res(z) ** 2), z0, loss="soft_l1", progress=False)
    with pytest.raises(ValueError, match="unknown loss"):
        fit_pooled(LeastSquaresFit(), _Shifted(np.zeros((1, 3))), np.full((1, 3), 0.5), 0.0, 1.0,
                   fn_axes=_Shifted(0), loss="bisquare")
    with pytest.raises(ValueError, match="bound_tol"):
        fit(LeastSquaresFit(), _res, z0, bound_tol=-1.0, progress=False)
    with pytest.raises(ValueError, match="unknown loss"):
        robust_cost(np.ones(2), "tukey")


# -- the flight with a spike -----------------------------------------------------------------


@pytest.fixture(scope="module")
def flight():
    """The 40 s flight, clean and with the spike; costs weighted by the true noise sigmas (so
    residuals are in sigmas and ``f_scale = 1`` means one sigma), fixed-step (smooth in the
    parameters), with every parameter outside ``FREE`` fixed at the truth."""
    data = ps.read_flight_data(DATA).subset(t_max=40.0)
    truth = ps.read_truth(DATA.with_suffix(".truth.json"))
    true = {**truth["params"], **truth["y0"]}
    ch = {c: np.array(data.channels[c]) for c in data.channels}
    assert np.isclose(data.t[SPIKE_ROW], 20.0)
    ch["Z"][SPIKE_ROW] += SPIKE_M
    spiked = FlightData.from_arrays(data.t, ch, dict(data.inputs), dict(data.metadata))
    full = ps.paper_parameters(data)
    fixed = ps.ParameterSpace(tuple(dataclasses.replace(p, nominal=true[p.name]) for p in full.parameters))
    space = full.select(FREE)
    sig = truth["noise"]["sigmas"]
    kw = dict(fixed=fixed, weights={c: sig[c] for c in PAPER_CHANNELS}, stepsize_controller=diffrax.ConstantStepSize(),
              dt0=0.1, max_steps=500)
    return dict(space=space, true=space.vector({n: true[n] for n in FREE}),
                clean=ps.make_pem_cost(data, space, **kw), spiked=ps.make_pem_cost(spiked, space, **kw))


_FLIGHT_EST = LeastSquaresFit(solver=optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12), max_iterations=100, ftol=1e-13,
                              patience=10)
_r_and_j = eqx.filter_jit(lambda c, z: jax.jacfwd(lambda v: (c.normalised_residuals(v),) * 2, has_aux=True)(z))


def _numpy_residuals(cost):
    """``cost.normalised_residuals`` and its Jacobian as NumPy functions for scipy (one
    compiled program gives both; the Jacobian is kept for the point just evaluated)."""
    memo = {}

    def get(z):
        key = np.asarray(z, dtype=float).tobytes()
        if key not in memo:
            memo.clear()
            J, r = _r_and_j(cost, jnp.asarray(z, dtype=float))
            memo[key] = (np.asarray(r), np.asarray(J))
        return memo[key]

    return (lambda z: get(z)[0]), (lambda z: get(z)[1])


@pytest.fixture(scope="module")
def flight_fits(flight):
    """Our fits (linear, soft_l1) of the clean and the spiked flight, and scipy's of the
    spiked one, all from the middle of the box; and the standard errors."""
    space, z0 = flight["space"], jnp.full(len(FREE), 0.5)
    out = {}
    for data in ("clean", "spiked"):
        for loss in ("linear", "soft_l1"):
            res = fit(_FLIGHT_EST, flight[data].normalised_residuals, z0, loss=loss, progress=False)
            out[data, loss] = res
    fun, jac = _numpy_residuals(flight["spiked"])
    for loss in ("linear", "soft_l1"):
        out["scipy", loss] = least_squares(fun, np.asarray(z0), jac=jac, bounds=(0.0, 1.0), loss=loss, f_scale=1.0,
                                           ftol=1e-14, xtol=1e-14, gtol=1e-14)
    # least-squares standard errors at the robust estimate (noise known: weights 1/sigma^2);
    # the robust estimator's own are larger, so this is the stricter yardstick
    J = jac(np.asarray(out["spiked", "soft_l1"].z)) / space.span  # d r / d theta
    out["se"] = np.sqrt(np.diag(np.linalg.inv(J.T @ J)))
    return out


def _theta(flight, z):
    return np.asarray(flight["space"].from_normalised(np.asarray(z)))


@pytest.mark.slow  # fits of the 40 s spiked flight to 1e-13 (the flight_fits fixture: 136 s in a loaded default suite)
def test_spike_biases_least_squares_and_soft_l1_recovers_the_truth(flight, flight_fits):
    iz = FREE.index("Z0")
    se = flight_fits["se"][iz]
    truth = flight["true"][iz]
    lin = _theta(flight, flight_fits["spiked", "linear"].z)[iz]
    soft = _theta(flight, flight_fits["spiked", "soft_l1"].z)[iz]
    clean = _theta(flight, flight_fits["clean", "linear"].z)[iz]
    assert truth == -1200.0
    # least squares: the spike drags Z0 by about 500 m / 41 samples, many standard errors
    assert abs(lin - truth) > 5 * se, (lin, se)
    assert abs(lin - clean) == pytest.approx(SPIKE_M / 41, rel=0.1)
    # soft_l1 (f_scale = 1 sigma) ends within a tenth of a standard error of what least
    # squares finds without the spike (measured 0.07), and so near the truth as the noise
    # allows: within two standard errors (measured 1.33; least squares on the clean data: 1.41)
    assert abs(soft - clean) < 0.1 * se, (soft, clean, se)
    assert abs(soft - truth) < 2 * se, (soft, se)
    for key in (("spiked", "linear"), ("spiked", "soft_l1"), ("clean", "linear"), ("clean", "soft_l1")):
        res = flight_fits[key]
        assert int(res.stop) in (STOP_SOLVER, G.STOP_FTOL), (key, res.messages())
        assert res.on_bounds() == {}
    spiked_soft = flight_fits["spiked", "soft_l1"]
    assert float(spiked_soft.plain_cost) > 20 * float(spiked_soft.cost)  # the spike's square dominates r . r


@pytest.mark.slow  # fits of the 40 s spiked flight to 1e-13 (the flight_fits fixture: 136 s in a loaded default suite)
@pytest.mark.parametrize("loss", ["linear", "soft_l1"])
def test_flight_estimates_agree_with_scipy(flight, flight_fits, loss):
    ours, ref = flight_fits["spiked", loss], flight_fits["scipy", loss]
    assert ref.success
    diff = _theta(flight, ours.z) - _theta(flight, ref.x)
    # within 1e-6 standard errors of each other (measured: at most 1.6e-8)
    assert np.all(np.abs(diff) < 1e-6 * flight_fits["se"]), (diff, flight_fits["se"])
    assert float(ours.cost) == pytest.approx(2.0 * ref.cost, rel=1e-10)
    np.testing.assert_array_equal(np.asarray(ours.active_mask), ref.active_mask)


@pytest.mark.slow  # fits of the 40 s spiked flight to 1e-13 (the flight_fits fixture: 136 s in a loaded default suite)
def test_flight_parameter_on_its_bound_is_reported(flight, flight_fits):
    # a Z0 box whose top (-1195 m) lies between the truth and the spike-biased estimate: least
    # squares ends on it (+1), soft_l1 inside; scipy says the same
    space, iz = flight["space"], FREE.index("Z0")
    upper = np.ones(len(FREE))
    upper[iz] = float(space.to_normalised(space.vector({"Z0": -1195.0}))[iz])
    lin_biased = _theta(flight, flight_fits["spiked", "linear"].z)[iz]
    assert lin_biased > -1195.0 > flight["true"][iz]
    z0 = jnp.full(len(FREE), 0.4)
    fun, jac = _numpy_residuals(flight["spiked"])
    for loss, expected in (("linear", 1), ("soft_l1", 0)):
        res = fit(_FLIGHT_EST, flight["spiked"].normalised_residuals, z0, 0.0, upper, loss=loss, progress=False)
        ref = least_squares(fun, np.asarray(z0), jac=jac, bounds=(0.0, upper), loss=loss, ftol=1e-14, xtol=1e-14,
                            gtol=1e-14)
        assert int(np.asarray(res.active_mask)[iz]) == expected == int(ref.active_mask[iz])
        np.testing.assert_array_equal(np.asarray(res.active_mask), ref.active_mask)
        if expected:
            assert res.on_bounds(space.names) == {"Z0": "upper"}
            assert "Z0 (upper)" in res.summary(space.names)
            assert _theta(flight, res.z)[iz] == pytest.approx(-1195.0, abs=1e-3 * 40.0)
