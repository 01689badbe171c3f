"""Multi-rate flight data: the PEM cost, its derivatives, the LM fit and the diagnosis use only
the samples that exist.

One synthetic 40 s flight at 5 Hz with Z at every sample, X/Y/Xdot/Ydot at every 10th (0.5 Hz,
a GPS) and Zdot at every 5th (1 Hz). The module's fixtures share one cost (sigma weights from
the truth, so its whitened Jacobian gives standard errors) and one Levenberg-Marquardt program.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.data import FlightData, make_synthetic_flight
from parasim_jax.diagnose import identifiability
from parasim_jax.diagnose._residuals import default_max_lag
from parasim_jax.estimate._cost import data_noise_sigma
from parasim_jax.estimate._pool import pooled_costs
from parasim_jax.estimate._study import first_samples

EVERY = {"Z": 1, "X": 10, "Y": 10, "Xdot": 10, "Ydot": 10, "Zdot": 5}


def _blank(data: FlightData, every: dict) -> FlightData:
    n = len(data)
    ch = {}
    for c, v in data.channels.items():
        v = np.array(v)
        v[np.arange(n) % every.get(c, 1) != 0] = np.nan
        ch[c] = v
    return FlightData(t=data.t, channels=ch, inputs=dict(data.inputs), units=dict(data.units),
                      metadata={**data.metadata, "name": "multirate"})


@pytest.fixture(scope="module")
def flight():
    full, truth = make_synthetic_flight(seed=4, duration=40.0, rate_hz=5.0)
    data = _blank(full, EVERY)
    space = ps.paper_parameters(first_samples(data))
    theta_true = space.vector({**truth["params"], **truth["y0"]})
    sig = {c: truth["noise"]["sigmas"][c] for c in ps.PAPER_CHANNELS}
    cost = ps.make_pem_cost(data, space, weights=sig)
    return dict(full=full, data=data, truth=truth, space=space, theta=np.asarray(theta_true), sigma=sig, cost=cost)


@pytest.fixture(scope="module")
def lm_fits(flight):
    """LM from two starts near the truth, on the cost and on the same cost with garbage
    under the mask (one compiled program)."""
    cost, space = flight["cost"], flight["space"]
    z_true = np.asarray(space.to_normalised(flight["theta"]))
    rng = np.random.default_rng(0)
    z0s = np.clip(z_true + rng.uniform(-0.05, 0.05, (2, z_true.size)), 0.02, 0.98)
    est = ps.LeastSquaresFit(max_iterations=40)
    res = ps.fit_multistart(est, cost.normalised_residuals, z0s, progress=False)
    res_g = ps.fit_multistart(est, _garbage(cost).normalised_residuals, z0s, progress=False)
    return res, res_g


def _garbage(cost):
    """The cost with huge values written under the mask (where y is missing)."""
    m = np.asarray(cost.mask)
    junk = np.where(m > 0, np.asarray(cost.y), 1e7 * np.random.default_rng(1).standard_normal(m.shape))
    return eqx.tree_at(lambda c: c.y, cost, jnp.asarray(junk))


def test_the_data_are_multirate(flight):
    data = flight["data"]
    assert data.is_multirate and len(data) == 201
    assert {c: data.n_samples(c) for c in ps.PAPER_CHANNELS} == {"X": 21, "Y": 21, "Z": 201, "Xdot": 21,
                                                                 "Ydot": 21, "Zdot": 41}
    cost = flight["cost"]
    assert cost.weight_rule == "given"
    np.testing.assert_array_equal(np.asarray(cost.mask) > 0, data.masks(ps.PAPER_CHANNELS))
    assert np.all(np.asarray(cost.y)[np.asarray(cost.mask) == 0] == 0.0)


def test_masked_cost_is_the_sum_over_present_samples(flight):
    # (a) against the cost computed by hand from the present samples alone
    cost, data, theta = flight["cost"], flight["data"], flight["theta"]
    tr = cost.predict(jnp.asarray(theta))
    by_hand = 0.0
    for c in ps.PAPER_CHANNELS:
        m = data.mask(c)
        e = data.channels[c][m] - np.asarray(tr[c])[m]
        by_hand += float(np.sum(e * e)) / flight["sigma"][c] ** 2
    H = float(cost(jnp.asarray(theta)))
    assert abs(H - by_hand) <= 1e-12 * by_hand, (H, by_hand)
    # the weighted residuals are 0 at missing entries and sum to the cost; residuals() are NaN there
    r, status = cost.weighted_residuals(jnp.asarray(theta))
    r = np.asarray(r).reshape(len(data), -1)
    missing = ~data.masks(ps.PAPER_CHANNELS)
    assert int(status) == 0 and np.all(r[missing] == 0.0)
    assert abs(float(np.sum(r * r)) - by_hand) <= 1e-12 * by_hand
    e = np.asarray(cost.residuals(jnp.asarray(theta)))
    assert np.all(np.isnan(e[missing])) and np.all(np.isfinite(e[~missing]))
    # the work pool (SPSA's batches) gives the same cost
    pooled = np.asarray(pooled_costs(cost, jnp.asarray(theta)[None], slots=1))
    assert abs(pooled[0] - by_hand) <= 1e-9 * by_hand, (pooled[0], by_hand)


@pytest.mark.slow  # LM fits and a diagnosis on multi-rate data; test_descent.py fits multi-rate data in the default suite
def test_values_under_the_mask_are_ignored(flight, lm_fits):
    # (b) garbage under the mask changes nothing: cost, gradient, LM fit
    cost, theta = flight["cost"], jnp.asarray(flight["theta"])
    bad = _garbage(cost)
    vg = eqx.filter_jit(lambda c, th: c.value_and_gradient(th))  # one program for both costs
    H, g = vg(cost, theta)
    Hb, gb = vg(bad, theta)
    assert float(H) == float(Hb)
    np.testing.assert_array_equal(np.asarray(g), np.asarray(gb))
    assert np.all(np.isfinite(np.asarray(g))) and np.any(np.asarray(g) != 0)
    res, res_g = lm_fits
    np.testing.assert_array_equal(np.asarray(res.z), np.asarray(res_g.z))
    np.testing.assert_array_equal(np.asarray(res.cost), np.asarray(res_g.cost))


@pytest.mark.slow  # LM fits and a diagnosis on multi-rate data; test_descent.py fits multi-rate data in the default suite
def test_lm_fit_recovers_the_drag_parameters(flight, lm_fits):
    # (c) the fit on masked data reaches the noise floor and its C_d parameters lie within
    # 3 Cramer-Rao standard errors (whitened Jacobian at the fit) of the truth
    cost, space, data = flight["cost"], flight["space"], flight["data"]
    res, _ = lm_fits
    best = int(np.argmin(np.asarray(res.cost)))
    theta = np.asarray(space.from_normalised(jnp.asarray(res.z[best])))
    n_res = sum(data.n_samples(c) for c in ps.PAPER_CHANNELS)
    H = float(res.cost[best])
    # a chi-squared with about n_res - p degrees of freedom: within 4 of its standard deviations
    assert abs(H - (n_res - len(space))) < 4 * math.sqrt(2 * n_res), (H, n_res)
    r, J = cost.residual_jacobian(jnp.asarray(theta))
    idf = identifiability(np.asarray(J), np.asarray(r), len(data), space.names, space.units, theta, space.span)
    for n in ("cd_offset", "cd_scale"):
        i = space.names.index(n)
        err = theta[i] - flight["theta"][i]
        assert np.isfinite(idf.se_crlb[i]) and abs(err) <= 3 * idf.se_crlb[i], (n, err, idf.se_crlb[i])


def test_noise_weights_are_origin_free_and_estimate_sigma():
    rng = np.random.default_rng(5)
    # irregular spacing, a smooth trajectory with curvature, white noise of known sigma
    t = np.cumsum(rng.uniform(0.05, 0.15, 4000))
    sigma = 0.7
    smooth = 300.0 * np.sin(t / 40.0) + 0.05 * t**2 - 8.0 * t
    y = smooth + sigma * rng.standard_normal(t.size)
    est = data_noise_sigma(t, y)
    assert abs(est / sigma - 1) < 0.10, est
    # an offset leaves it (to rounding); NaN samples are simply skipped
    assert abs(data_noise_sigma(t, y + 1000.0) / est - 1) < 1e-9
    y_gaps = y.copy()
    y_gaps[::3] = np.nan
    assert abs(data_noise_sigma(t, y_gaps) / sigma - 1) < 0.10
    # even spacing: the second difference over sqrt(6)
    ye = sigma * rng.standard_normal(3000)
    d2 = np.diff(ye, 2) / math.sqrt(6)
    np.testing.assert_allclose(data_noise_sigma(np.arange(3000.0), ye),
                               1.4826 * np.median(np.abs(d2 - np.median(d2))), rtol=1e-10)
    with pytest.raises(ValueError, match="at least 4 samples"):
        data_noise_sigma(t[:3], y[:3])
    with pytest.raises(ValueError, match="give sigma explicitly"):
        data_noise_sigma(t, np.full(t.size, 2.0))


def test_noise_weights_do_not_depend_on_the_origin(flight):
    data = flight["data"]
    shifted = FlightData(t=data.t, channels={**data.channels, "X": data.channels["X"] + 1000.0},
                         inputs=dict(data.inputs), units=dict(data.units), metadata=dict(data.metadata))
    w = {}
    for label, d in (("orig", data), ("shift", shifted)):
        sp = ps.paper_parameters(first_samples(d))
        for rule in ("noise", "paper"):
            c = ps.make_pem_cost(d, sp, weights=rule)
            assert c.weight_rule == rule
            w[label, rule] = np.asarray(c.weights)
    ix = ps.PAPER_CHANNELS.index("X")
    np.testing.assert_allclose(w["shift", "noise"], w["orig", "noise"], rtol=1e-9)
    assert abs(w["shift", "paper"][ix] / w["orig", "paper"][ix] - 1) > 0.5
    # the noise weights are 1 / sigma^2 of the truth's sigmas to within the estimate's scatter
    # (Z: 201 samples at 5 Hz; the sparse channels' curvature inflates theirs, see data_noise_sigma)
    iz = ps.PAPER_CHANNELS.index("Z")
    assert abs(w["orig", "noise"][iz] ** -0.5 / flight["sigma"]["Z"] - 1) < 0.25
    with pytest.raises(ValueError, match="'paper', 'noise'"):
        ps.make_pem_cost(data, flight["space"], weights="robust")
    with pytest.raises(ValueError, match=r"missing \['Zdot'\]"):
        ps.make_pem_cost(data, flight["space"], weights={c: 1.0 for c in ps.PAPER_CHANNELS if c != "Zdot"})


@pytest.fixture(scope="module")
def diagnosis(flight):
    cands = ps.effect_library(["wind_bias", "glide"])
    return ps.diagnose(flight["data"], cands, n_starts=2, iterations=20, top=2, progress=False)


@pytest.mark.slow  # LM fits and a diagnosis on multi-rate data; test_descent.py fits multi-rate data in the default suite
def test_diagnose_on_multirate_data(flight, diagnosis, tmp_path):
    # (d) runs, without NaN, with each channel's own sample count in its statistics
    diag, data = diagnosis, flight["data"]
    nom = diag.nominal
    counts = {c: data.n_samples(c) for c in diag.channels}
    n_res = sum(counts.values())
    assert diag.search.n_residuals == n_res
    for v in (nom.pem_cost, nom.chi2, nom.aic, nom.bic, *diag.sigma.values()):
        assert np.isfinite(v) and v > 0, v
    assert math.isclose(nom.bic - nom.chi2, nom.n_params * math.log(n_res), rel_tol=1e-12)
    # chi2 by hand over the present samples
    y = data.measurements(diag.channels)
    m = data.masks(diag.channels)
    sig = np.array([diag.sigma[c] for c in diag.channels])
    e = np.where(m, (y - nom.prediction) / sig, 0.0)
    assert math.isclose(nom.chi2, float(np.sum(e * e)), rel_tol=1e-12)
    ra = nom.residuals
    for c in diag.channels:
        s = ra.stats[c]
        assert s.n_samples == counts[c] and ra.n_samples[c] == counts[c]
        assert s.max_lag == default_max_lag(counts[c]) and len(ra.acf[c]) == s.max_lag + 1
        assert math.isclose(ra.bands[c], 2.5758293035489 / math.sqrt(counts[c]), rel_tol=1e-9)
        for x in (s.rmse, s.bias, s.sigma, s.ljung_box, s.whiteness_p, s.fit_percent):
            assert np.isfinite(x), (c, s)
        assert all(np.isfinite(v["p"]) for v in ra.xcorr[c].values())
    # the noise sigma of each channel comes from its own samples: near the truth's
    for c in ("Z", "Zdot"):
        assert abs(diag.sigma[c] / flight["sigma"][c] - 1) < 0.3, (c, diag.sigma[c])
    assert np.all(np.isnan(ra.residuals[~m])) and np.all(np.isfinite(ra.residuals[m]))
    idf = diag.identifiability
    assert np.all(np.isfinite(idf.fim))
    rel = dict(zip(idf.names, idf.relative_se("hac")))
    assert rel["Z0"] < 0.1 and rel["X0"] < 0.1  # X0 from 21 GPS samples, Z0 from 201
    assert not any(np.isnan(r.score) for r in diag.candidates.values())
    assert diag.hint is not None  # 21 times with all six motion channels
    from parasim_jax.report._diagnose_report import truth_check, write_diagnosis_run

    write_diagnosis_run(diag, tmp_path / "run", truth=flight["truth"])
    for f in ("residuals", "whiteness", "cross_correlation", "identifiability"):
        assert (tmp_path / "run" / "figures" / f"{f}.png").is_file(), f
    tc = truth_check(diag, flight["truth"])
    expected = sum(counts[c] * float(w) * flight["sigma"][c] ** 2
                   for c, w in zip(diag.channels, diag.search.pem_weights))
    assert math.isclose(tc["noise_floor"], expected, rel_tol=1e-12)
