"""Standard errors (white and coloured residuals) and the descent fit against known truth.

The descent is simulated here from the small-canopy system and the day's atmosphere, sampled
like a real log (baro height at 10 Hz, GPS at 1 Hz), with white noise of known size; the
fit must recover the drag and the wind within their standard errors, at the noise floor.
"""

import dataclasses
import math
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.estimate._descent import SystemMismatchWarning, check_system, fit_descent
from parasim_jax.estimate._uncertainty import _acf_lag, effective_cd, parameter_uncertainty
from parasim_jax.model._atmosphere import SiteAtmosphere
from parasim_jax.model._system import system_from_spec

# -- the sandwich by simulation (no simulator: a straight line with AR(1) noise) -------------


@dataclasses.dataclass
class _LineCost:
    """A duck-typed PEM cost: y = a + b t, one channel, whitened by sigma."""

    t: np.ndarray
    y: np.ndarray
    sigma: float

    channels = ("Z",)

    @property
    def mask(self):
        return np.ones((self.t.size, 1))

    @property
    def space(self):
        return ps.ParameterSpace((ps.Parameter("Z0", "m", 0.0, -100.0, 100.0), ps.Parameter("w0", "m/s", 0.0, -10.0, 10.0)))

    def residual_jacobian(self, theta):
        a, b = theta
        r = (self.y - a - b * self.t) / self.sigma
        J = -np.stack([np.ones_like(self.t), self.t], axis=1) / self.sigma
        return r, J


def test_newey_west_se_matches_the_spread_of_estimates_under_coloured_noise():
    rng = np.random.default_rng(0)
    n, phi, sigma = 400, 0.8, 1.0
    t = np.linspace(0, 40, n)
    slopes, se_white, se_nw = [], [], []
    for _ in range(400):
        e = np.empty(n)
        e[0] = rng.normal(0, sigma)
        for i in range(1, n):  # AR(1) with stationary variance sigma^2
            e[i] = phi * e[i - 1] + rng.normal(0, sigma * math.sqrt(1 - phi**2))
        y = 2.0 + 0.5 * t + e
        A = np.stack([np.ones(n), t], axis=1)
        theta = np.linalg.lstsq(A, y, rcond=None)[0]
        u = parameter_uncertainty(_LineCost(t, y, sigma), theta)
        slopes.append(theta[1])
        se_white.append(u.se[1])
        se_nw.append(u.se_inflated[1])
    true_sd = float(np.std(slopes))
    # white-noise SEs are far too small for AR(1) noise with phi = 0.8 (sqrt(9) = 3 x in theory)
    assert np.mean(se_white) < 0.5 * true_sd
    # the Newey-West SE is close to the real spread (Bartlett kernels are known to be a little low)
    assert 0.7 * true_sd < np.mean(se_nw) < 1.2 * true_sd


def test_white_noise_se_equals_the_spread_and_nw_does_not_inflate_it():
    rng = np.random.default_rng(1)
    n = 400
    t = np.linspace(0, 40, n)
    slopes, se_white, se_nw = [], [], []
    for _ in range(400):
        y = 2.0 + 0.5 * t + rng.normal(0, 1.0, n)
        A = np.stack([np.ones(n), t], axis=1)
        theta = np.linalg.lstsq(A, y, rcond=None)[0]
        u = parameter_uncertainty(_LineCost(t, y, 1.0), theta)
        slopes.append(theta[1])
        se_white.append(u.se[1])
        se_nw.append(u.se_inflated[1])
    true_sd = float(np.std(slopes))
    assert abs(np.mean(se_white) / true_sd - 1) < 0.1
    assert abs(np.mean(se_nw) / true_sd - 1) < 0.15


def test_acf_lag_is_zero_for_white_noise_and_long_for_a_sine():
    rng = np.random.default_rng(2)
    assert _acf_lag(rng.normal(size=1000)) <= 3
    assert _acf_lag(np.sin(np.arange(1000) / 20.0)) > 20


def test_bound_flags():
    t = np.linspace(0, 10, 50)
    y = 99.99 + 0.0 * t
    u = parameter_uncertainty(_LineCost(t, y + np.random.default_rng(3).normal(0, 0.1, 50), 0.1), np.array([100.0, 0.0]))
    assert u.at_bound == ("Z0",)
    assert "ON ITS BOUND" in u.table()


def test_effective_cd_and_its_delta_method_se():
    system = system_from_spec(16.9, 1.8288, 2.2)
    v, s = effective_cd(system, {"cd_scale": 1.2}, {("cd_scale", "cd_scale"): 0.01**2})
    assert v == pytest.approx(2.64) and s == pytest.approx(0.022)
    v, s = effective_cd(system, {"cd_offset": 0.1, "cd_scale": 1.0},
                        {("cd_offset", "cd_offset"): 0.01, ("cd_scale", "cd_scale"): 0.0001,
                         ("cd_offset", "cd_scale"): -0.001, ("cd_scale", "cd_offset"): -0.001})
    assert v == pytest.approx(2.3) and s == pytest.approx(math.sqrt(0.01 + 2.2**2 * 1e-4 - 2 * 2.2 * 1e-3))


# -- the descent fit against known truth -------------------------------------------------------

CD_TRUE = 2.6
WIND_TRUE = (2.0, -1.0)
SIGMA = {"X": 1.5, "Y": 1.5, "Z": 0.5, "Xdot": 0.2, "Ydot": 0.2, "Zdot": 0.3}


@pytest.fixture(scope="module")
def descent_data():
    """A synthetic multi-rate descent (GPS at 1 Hz, the rest at 10 Hz) of a known canopy."""
    atm = SiteAtmosphere.from_surface(1400.0, 27.0)
    truth = system_from_spec(16.9, 1.8288, CD_TRUE)
    wind = ps.ConstantWind(velocity=(*WIND_TRUE, 0.0))
    t = np.round(np.arange(0.0, 40.0 + 1e-9, 0.1), 3)
    v = float(ps.estimate._descent.expected_descent_rate(truth, atm, 1400.0 + 300.0))
    y0 = jnp.array([WIND_TRUE[0], WIND_TRUE[1], v, 0, 0, 0, 0, 0, 0, 50.0, -20.0, -300.0])
    tr = ps.simulate(truth, y0, t, wind=wind, atmosphere=atm, rtol=1e-9, atol=1e-9)
    assert int(tr.status) == 0
    rng = np.random.default_rng(20261216)
    channels = {}
    for c, s in SIGMA.items():
        col = np.asarray(tr[c]) + rng.normal(0, s, t.size)
        if c in ("X", "Y", "Xdot", "Ydot"):  # GPS at 1 Hz
            col[np.abs(t - np.round(t)) > 1e-9] = np.nan
        channels[c] = col
    return ps.FlightData.from_arrays(t, channels, metadata={"name": "synthetic descent", "datum_altitude_m": 1400.0})


@pytest.fixture(scope="module")
def synthetic_descent(descent_data):
    system = system_from_spec(16.9, 1.8288, 2.2)
    atm = SiteAtmosphere.from_surface(1400.0, 27.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SystemMismatchWarning)
        fit = fit_descent(descent_data, system, atm, starts=2, iterations=40)
    return descent_data, fit


@pytest.mark.slow  # a 40-iteration fit of a synthetic multi-rate descent; real_flight_log.ipynb runs fit_descent in the default suite
def test_descent_fit_recovers_the_truth_at_the_noise_floor(synthetic_descent):
    data, fit = synthetic_descent
    u = fit.uncertainty
    assert abs(fit.cd_eff - CD_TRUE) < 3 * fit.cd_eff_se, (fit.cd_eff, fit.cd_eff_se)
    assert fit.cd_eff_se < 0.02 * CD_TRUE
    for name, true in (("wind.north", WIND_TRUE[0]), ("wind.east", WIND_TRUE[1])):
        v, s = u[name]
        assert abs(v - true) < 3 * s + 1e-3, (name, v, s)
    # white noise at the estimated sigmas: the cost is at the floor, the residuals are white
    assert 0.8 < fit.cost_ratio < 1.25, fit.cost_ratio
    assert 0.8 < u.reduced_chi2 < 1.25
    assert not u.at_bound
    assert fit.to_dict()["weights"]["rule"] == "noise"
    assert fit.check["plausible"]


def test_the_wrong_system_is_flagged_before_fitting(descent_data):
    data = descent_data
    atm = SiteAtmosphere.from_surface(1400.0, 27.0)
    chk = check_system(data, ps.G12(), atm)
    assert not chk["plausible"] and "Is this the right system" in chk["message"]
    assert check_system(data, system_from_spec(16.9, 1.8288, 2.2), atm)["plausible"]


@pytest.mark.slow  # a second descent fit (another compiled program)
def test_wind_profile_recovers_a_sheared_wind():
    system = system_from_spec(16.9, 1.8288, 2.2)
    atm = SiteAtmosphere.from_surface(1400.0, 27.0)
    # the truth: a wind that grows linearly with height, written here (not WindProfile's code)
    class LinearShear(ps.AbstractWind):
        def __call__(self, t, position_ned):
            h = -position_ned[2]
            return jnp.stack([1.0 + 0.01 * h, -0.5 - 0.005 * h, 0.0 * h])

    wind_true = LinearShear()
    t = np.round(np.arange(0.0, 40.0 + 1e-9, 0.1), 3)
    v = float(ps.estimate._descent.expected_descent_rate(system, atm, 1700.0))
    y0 = jnp.array([4.0, -2.0, v, 0, 0, 0, 0, 0, 0, 0.0, 0.0, -300.0])
    tr = ps.simulate(system, y0, t, wind=wind_true, atmosphere=atm, rtol=1e-9, atol=1e-9)
    rng = np.random.default_rng(7)
    channels = {}
    for c, s in SIGMA.items():
        col = np.asarray(tr[c]) + rng.normal(0, s, t.size)
        if c in ("X", "Y", "Xdot", "Ydot"):
            col[np.abs(t - np.round(t)) > 1e-9] = np.nan
        channels[c] = col
    data = ps.FlightData.from_arrays(t, channels, metadata={"name": "sheared descent", "datum_altitude_m": 1400.0})
    fit = fit_descent(data, system, atm, wind="profile", starts=1, iterations=40)
    u = fit.uncertainty
    knots = np.asarray(fit.effects["wind"].heights)
    for i, h in enumerate(knots):
        north, east = 1.0 + 0.01 * h, -0.5 - 0.005 * h
        for name, true in ((f"wind.north_{i}", north), (f"wind.east_{i}", east)):
            val, se = u[name]
            assert abs(val - true) < 3 * se + 0.05, (name, val, se, true)
    assert abs(fit.cd_eff - 2.2) < 3 * fit.cd_eff_se
    assert 0.8 < fit.cost_ratio < 1.25
