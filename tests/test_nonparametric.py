"""air_profile: the library-free, non-parametric air-velocity correction in height.

Two fits are shared by the tests (module fixtures, the compiled programs shared between
them): the hidden wind shear (north/east profile, 6 knots) and the control flight (no hidden
effect; the default north/east/up profile, 6 knots). They are marked slow: on this 2-core
machine, shared with other jobs (load average 2-5), the two fixtures took 110 s and 49 s and
the template's cost 7 s (the whole file 171 s; 292 s at load 5), over the 90 s the default
tier allows; the two tests without a fit run in about 3 s.
"""

import json
import math
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.data import read_flight_data
from parasim_jax.diagnose._nonparametric import AirProfile, air_profile, height_profile_effect
from parasim_jax.estimate._cost import make_pem_cost
from parasim_jax.estimate._parameters import paper_parameters
from parasim_jax.estimate._study import first_samples
from parasim_jax.model._spec import data_atmosphere

DATA = Path(__file__).resolve().parent.parent / "data" / "hidden_effects"


@pytest.fixture(scope="module")
def shear_data():
    return read_flight_data(DATA / "wind_shear.csv")


@pytest.fixture(scope="module")
def shear(shear_data):
    return air_profile(shear_data, knots=6, components=("north", "east"), iterations=30)


@pytest.fixture(scope="module")
def control():
    return air_profile(read_flight_data(DATA / "control.csv"), knots=6, iterations=20)


def _truth_profile(heights):
    """The hidden wind error (true minus recorded) [m/s]: WindShear, s (h - h_ref) / 1000."""
    truth = json.loads((DATA / "wind_shear.truth.json").read_text())
    f = truth["effects"]["wind_shear"]["fields"]
    dh = (np.asarray(heights) - f["reference_height"]) / 1000.0
    return np.stack([f["north"] * dh, f["east"] * dh], axis=1), (f["north"], f["east"])


# -- the effect (no fit) ---------------------------------------------------------------------------


def test_height_profile_effect_defaults_mean_no_effect_and_values_interpolate():
    eff = height_profile_effect([100.0, 500.0, 900.0], ("north", "up"))
    state = jnp.zeros(12).at[11].set(-700.0)  # h = 700 m
    wind = jnp.array([1.0, -2.0, 0.5])
    np.testing.assert_array_equal(np.asarray(eff.modify_wind(0.0, state, wind)), np.asarray(wind))
    eff = height_profile_effect([100.0, 500.0, 900.0], ("north", "up"), values=[[0.0, 0.0], [1.0, 2.0], [3.0, -2.0]])
    out = np.asarray(eff.modify_wind(0.0, state, wind))
    # h = 700 m is halfway between the knots at 500 and 900 m: north +2, up 0 (NED down unchanged)
    np.testing.assert_allclose(out, [3.0, -2.0, 0.5], atol=1e-12)
    state_low = jnp.zeros(12).at[11].set(-50.0)  # below the lowest knot: held at its value
    np.testing.assert_allclose(np.asarray(eff.modify_wind(0.0, state_low, wind)), [1.0, -2.0, 0.5], atol=1e-12)
    # the knot values are ordinary estimation parameters
    names = paper_parameters(first_samples(read_flight_data(DATA / "control.csv"))).with_effects({"p": eff}).names
    assert "p.north_2" in names and "p.up_0" in names and "p.east_0" not in names


def test_bad_arguments_are_refused():
    data = read_flight_data(DATA / "control.csv")
    with pytest.raises(ValueError, match="strictly increasing"):
        height_profile_effect([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="components"):
        height_profile_effect([0.0, 1.0, 2.0], ("north", "sideways"))
    with pytest.raises(ValueError, match="knots"):
        air_profile(data, knots=2)
    with pytest.raises(ValueError, match="smoothing"):
        air_profile(data, smoothing="gcv")
    with pytest.raises(ValueError, match="smoothing"):
        air_profile(data, smoothing=-1.0)
    with pytest.raises(ValueError, match="components"):
        air_profile(data, components=("north", "north"))
    with pytest.raises(ValueError, match="start"):
        air_profile(data, start="middle")


# -- the hidden wind shear ----------------------------------------------------------------------------


@pytest.mark.slow
def test_shear_profile_matches_the_hidden_truth(shear):
    truth, slopes = _truth_profile(shear.heights)
    z = (shear.profile - truth) / shear.se
    # within 3 SE at >= 80 % of the heights, per component ("at most heights")
    assert np.mean(np.abs(z) <= 3.0, axis=0).min() >= 0.8, np.round(z[::10], 2)
    # the fitted slope per km of height agrees with the hidden one within 3 SE (and 10 %)
    for comp, true_slope in zip(("north", "east"), slopes):
        s, se = shear.slope(comp)
        assert abs(s - true_slope) <= max(3 * se, 0.1 * abs(true_slope)), (comp, s, se, true_slope)
    # the band excludes 0 where the hidden error is large (the top half of the descent)
    top = shear.heights > 0.5 * shear.heights.max()
    assert shear.excludes_zero(simultaneous=True)[top].all()


@pytest.mark.slow
def test_shear_cost_falls_to_the_noise(shear):
    n = shear.n_residuals
    assert shear.chi2_before > 20 * n  # the nominal model cannot follow the shear
    assert shear.chi2_after < 1.5 * n  # with the profile the fit is near the noise floor
    assert shear.cost_after < 0.05 * shear.cost_before
    assert 2.0 <= shear.effective_dof <= 2 * 6  # between a straight line per component and free knots


@pytest.mark.slow
def test_shear_sentences_describe_the_shear(shear):
    found = shear.findings()
    trends = {f["component"]: f for f in found if f["kind"] == "trend"}
    assert set(trends) == {"north", "east"}
    assert trends["north"]["slope_m_s_per_km"] > 0 > trends["east"]["slope_m_s_per_km"]
    text = " ".join(shear.sentences())
    assert "per km of height" in text and "nothing found" not in text


@pytest.mark.slow
def test_shear_template_execs_into_an_effect_that_gives_cost_after(shear, shear_data):
    src = shear.template("ShearFromProfile")
    ns = {}
    exec(src, ns)
    cls = ns["ShearFromProfile"]
    assert issubclass(cls, ps.AbstractEffect)
    assert "jnp.interp" in src and "air_profile" in cls.__doc__
    space = paper_parameters(first_samples(shear_data))
    # the same weights as cost_after (Eqn 22's of the nominal model; make_pem_cost's own would
    # be formed with the effect switched on)
    weights = {c: 1.0 / math.sqrt(w) for c, w in shear.cost_weights.items()}
    cost = make_pem_cost(shear_data, space, effects={"profile": cls()}, atmosphere=data_atmosphere(shear_data),
                         weights=weights)
    theta = jnp.asarray(space.vector(shear.theta))
    value = float(eqx.filter_jit(lambda c, th: c(th))(cost, theta))
    assert value == pytest.approx(shear.cost_after, rel=0.01)


@pytest.mark.slow
def test_to_dict_is_json_and_figure_draws(shear, tmp_path):
    d = shear.to_dict()
    back = json.loads(json.dumps(d))
    assert back["components"] == ["north", "east"] and len(back["heights_m"]) == len(shear.heights)
    assert "Bayesian" in back["band"]
    fig = shear.figure(tmp_path / "profile.png")
    assert (tmp_path / "profile.png").stat().st_size > 0
    axes = fig.get_axes()
    assert len(axes) == 2 and "height" in axes[0].get_ylabel()


# -- the control flight --------------------------------------------------------------------------------


@pytest.mark.slow
def test_control_profile_finds_nothing(control):
    assert isinstance(control, AirProfile) and control.components == ("north", "east", "up")
    # pointwise 95 % bands: by chance alone about 5 % of heights exclude 0; allow at most 5 %
    # of all (height, component) pairs (stated tolerance), and none of the simultaneous band's
    assert control.excludes_zero().mean() <= 0.05, control.excludes_zero().mean(axis=0)
    assert not control.excludes_zero(simultaneous=True).any()
    assert control.findings() == []
    lines = control.sentences()
    assert sum("nothing found" in s for s in lines) == 3
    assert not any(w in s for s in lines for w in ("between", "per km", "rises", "sinks", "above the", "below the"))
    # the profile explains nothing the nominal model does not: chi2 changes by less than its dof
    assert abs(control.chi2_after - control.chi2_before) < max(3 * control.effective_dof, 10.0)
    assert math.isfinite(control.critical_value) and control.critical_value > control.pointwise_z
