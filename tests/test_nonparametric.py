"""air_profile and force_profile: the library-free, non-parametric corrections (air velocity in
height; force in time).

Four fits are shared by the tests (module fixtures, the compiled programs shared between
them): the hidden wind shear (north/east air profile, 6 knots), the control flight (the
default north/east/up air profile, 6 knots), the discovery gust (north/east force profile, 21
knots) and the control flight again (the default force profile: north/east/down, 10 knots).
They are marked slow: on this 2-core machine, shared with other jobs, the four fixtures took
82 s, 37 s, 109 s and 46 s and the two templates' costs 6 s and 8 s (the whole file 293 s,
``pytest -n 0 tests/test_nonparametric.py -m "slow or not slow"``), over the 90 s the
default tier allows; the four tests without a fit run in about 3 s.
"""

import json
import math
from pathlib import Path
from types import SimpleNamespace

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.data import read_flight_data
from parasim_jax.diagnose._nonparametric import (
    AirProfile,
    ForceProfile,
    air_profile,
    force_profile,
    height_profile_effect,
    time_force_effect,
)
from parasim_jax.estimate._cost import make_pem_cost
from parasim_jax.estimate._parameters import paper_parameters
from parasim_jax.estimate._study import first_samples
from parasim_jax.model._dynamics import body_to_ned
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


# -- force_profile: a correction force in time ----------------------------------------------------------

DISCOVERY = Path(__file__).resolve().parent.parent / "data" / "discovery"


@pytest.fixture(scope="module")
def gust_data():
    return read_flight_data(DISCOVERY / "gust.csv")


@pytest.fixture(scope="module")
def gust(gust_data):
    # knots every 6 s (21 over the 120 s record): the default 10 (every 13 s) is too coarse for a
    # 20 s change with 5 s ramps and rings (lobes at the neighbouring knots; module docstring)
    return force_profile(gust_data, knots=21, components=("north", "east"))


def _gust_truth():
    """The hidden wind change's fields and its magnitude [m/s] on a time grid (raised-cosine ramps)."""
    f = json.loads((DISCOVERY / "gust.truth.json").read_text())["effects"]["gust"]["fields"]
    t = np.linspace(0.0, 120.0, 12001)
    up = np.clip((t - f["t_start"]) / f["ramp"], 0.0, 1.0)
    down = np.clip((f["t_end"] - t) / f["ramp"], 0.0, 1.0)
    shape = 0.5 * (1 - np.cos(np.pi * np.minimum(up, down)))
    return f, t, math.hypot(f["north"], f["east"]) * shape


@pytest.fixture(scope="module")
def force_control():
    return force_profile(read_flight_data(DATA / "control.csv"), iterations=20)


def test_time_force_effect_defaults_mean_no_effect_and_the_force_is_rotated_into_body_axes():
    system = ps.G12()
    eff = time_force_effect([0.0, 10.0, 20.0], ("north", "down"))
    psi = math.pi / 2  # heading east: body x points east, body y south
    state = jnp.zeros(12).at[8].set(psi)
    fc = SimpleNamespace(dcm=body_to_ned(0.0, 0.0, psi))
    F, M = eff.force_moment(jnp.asarray(15.0), state, fc, system)
    np.testing.assert_array_equal(np.asarray(F), 0.0)
    np.testing.assert_array_equal(np.asarray(M), 0.0)
    eff = time_force_effect([0.0, 10.0, 20.0], ("north", "down"), values=[[0.0, 0.0], [1.0, 2.0], [3.0, -2.0]])
    F, M = eff.force_moment(jnp.asarray(15.0), state, fc, system)
    m = float(system.mass)
    # t = 15 s: halfway between the knots at 10 and 20 s: north 2 m/s^2, down 0; a north force
    # is along body -y when heading east; at B, so no moment
    np.testing.assert_allclose(np.asarray(F), [0.0, -2.0 * m, 0.0], atol=1e-9 * m)
    np.testing.assert_array_equal(np.asarray(M), 0.0)
    F, _ = eff.force_moment(jnp.asarray(30.0), state, fc, system)  # after the last knot: held
    np.testing.assert_allclose(np.asarray(F), [0.0, -3.0 * m, -2.0 * m], atol=1e-9 * m)
    names = paper_parameters(first_samples(read_flight_data(DATA / "control.csv"))).with_effects({"f": eff}).names
    assert "f.north_2" in names and "f.down_0" in names and "f.east_0" not in names


def test_force_profile_bad_arguments_are_refused():
    data = read_flight_data(DATA / "control.csv")
    with pytest.raises(ValueError, match="strictly increasing"):
        time_force_effect([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="components"):
        time_force_effect([0.0, 1.0, 2.0], ("north", "up"))
    with pytest.raises(ValueError, match="knots"):
        force_profile(data, knots=2)
    with pytest.raises(ValueError, match="smoothing"):
        force_profile(data, smoothing="gcv")
    with pytest.raises(ValueError, match="components"):
        force_profile(data, components=("east", "east"))
    with pytest.raises(ValueError, match="start"):
        force_profile(data, start="middle")


@pytest.mark.slow
def test_gust_force_is_found_where_and_in_the_direction_of_the_hidden_wind_change(gust):
    truth, t, magnitude = _gust_truth()
    true_bearing = math.degrees(math.atan2(truth["east"], truth["north"])) % 360.0  # 127 deg: south-east
    horizontal = [f for f in gust.findings() if f["kind"] == "horizontal"]
    assert horizontal, gust.sentences()
    # the strongest horizontal region overlaps the gust's 50-70 s ...
    main = max(horizontal, key=lambda f: f["force_N"] * (f["to_s"] - f["from_s"] + 1.0))
    assert main["from_s"] < truth["t_end"] and main["to_s"] > truth["t_start"], main
    # ... and points the way the wind changed (the parachute is pushed downwind): south-east,
    # within 3 SE (and 20 deg) of the true bearing
    assert abs(main["bearing_deg"] - true_bearing) <= max(3 * main["bearing_se_deg"], 20.0), main
    assert main["direction"] == "south-east"
    assert main["mean_m_s2"]["north"] < 0 < main["mean_m_s2"]["east"]
    # no horizontal claim far from the gust (before 40 s or after 80 s)
    assert all(f["from_s"] >= 40.0 and f["to_s"] <= 80.0 for f in horizontal), horizontal
    # the quasi-steady equivalent wind change matches the hidden one's mean over the same
    # times within 20 % (stated tolerance: the equivalence a V / g is first order)
    inside = (t >= main["from_s"]) & (t <= main["to_s"])
    assert main["wind_equivalent_m_s"] == pytest.approx(float(magnitude[inside].mean()), rel=0.2), main
    text = " ".join(gust.sentences())
    assert "pushes south-east" in text and "wind change of about" in text


@pytest.mark.slow
def test_gust_chi2_falls_clearly(gust):
    assert gust.chi2_before > 10 * gust.n_residuals  # the nominal model cannot follow the gust
    assert gust.chi2_after < 1.5 * gust.n_residuals  # with the force the fit is near the noise floor
    assert gust.cost_after < 0.1 * gust.cost_before


@pytest.mark.slow
def test_gust_template_execs_into_an_effect_that_gives_cost_after(gust, gust_data):
    src = gust.template("GustForce")
    ns = {}
    exec(src, ns)
    cls = ns["GustForce"]
    assert issubclass(cls, ps.AbstractEffect) and "force_profile" in cls.__doc__
    space = paper_parameters(first_samples(gust_data))
    weights = {c: 1.0 / math.sqrt(w) for c, w in gust.cost_weights.items()}
    cost = make_pem_cost(gust_data, space, effects={"force": cls()}, atmosphere=data_atmosphere(gust_data),
                         weights=weights)
    value = float(eqx.filter_jit(lambda c, th: c(th))(cost, jnp.asarray(space.vector(gust.theta))))
    assert value == pytest.approx(gust.cost_after, rel=0.01)


@pytest.mark.slow
def test_force_to_dict_is_json_and_figure_has_time_on_the_horizontal_axis(gust, tmp_path):
    back = json.loads(json.dumps(gust.to_dict()))
    assert back["components"] == ["north", "east"] and len(back["times_s"]) == len(gust.times)
    assert back["mass_kg"] == pytest.approx(float(ps.G12().mass))
    np.testing.assert_allclose(gust.force, gust.mass * gust.profile)
    fig = gust.figure(tmp_path / "force.png")
    assert (tmp_path / "force.png").stat().st_size > 0
    axes = fig.get_axes()
    assert len(axes) == 2 and "time" in axes[-1].get_xlabel() and "[N]" in axes[0].get_ylabel()


@pytest.mark.slow
def test_control_force_profile_claims_nothing(force_control):
    # the defaults: 10 knots, north/east/down
    assert isinstance(force_control, ForceProfile) and force_control.components == ("north", "east", "down")
    assert not force_control.excludes_zero(simultaneous=True).any()
    assert force_control.findings() == []
    lines = force_control.sentences()
    assert sum("nothing found" in s for s in lines) == 1
    assert not any(w in s for s in lines for w in ("between", "pushes", "wind change", "rising", "sinking"))
    assert abs(force_control.chi2_after - force_control.chi2_before) < max(3 * force_control.effective_dof, 10.0)
