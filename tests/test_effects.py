"""The effect library: "no effect" defaults change nothing, and each effect does the physics
its docstring claims, checked against an independent construction of the same flight."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.data import release_state

TS = np.linspace(0.0, 20.0, 21)


@pytest.fixture(scope="module")
def flight(g12):
    wind = ps.TimeTableWind.from_table(np.array([0.0, 10.0, 20.0]), np.array([[2.0, -1.0], [3.0, -1.5], [3.5, -2.5]]))
    y0 = release_state(g12, ps.ModelParams(), np.array([2.0, -1.0, 0.0]))
    return wind, y0


def _sim(g12, flight, **kw):
    wind, y0 = flight
    kw.setdefault("wind", wind)
    return ps.simulate(g12, y0, TS, rtol=1e-10, atol=1e-10, **kw)


def test_library_has_at_least_eight_documented_effects():
    lib = ps.effect_library()
    assert len(lib) >= 8
    for label, eff in lib.items():
        assert type(eff).__doc__ and len(type(eff).__doc__) > 100, label
        params = ps.effect_parameters({label: eff})
        assert params, label
        for p in params:
            assert p.name.startswith(label + ".") and p.lower <= p.nominal <= p.upper and p.unit


def test_defaults_mean_no_effect(g12, flight):
    ref = _sim(g12, flight)
    with_all = _sim(g12, flight, effects=tuple(ps.effect_library().values()))
    for c in ps.OUTPUT_NAMES:
        np.testing.assert_allclose(with_all[c], ref[c], rtol=0, atol=1e-9, err_msg=c)


def test_wind_bias_is_a_shifted_wind(g12, flight):
    wind, _ = flight
    shifted = ps.TimeTableWind.from_table(np.array([0.0, 10.0, 20.0]),
                                         np.array([[2.0 - 0.5, -1.0 + 0.7], [3.0 - 0.5, -1.5 + 0.7], [3.5 - 0.5, -2.5 + 0.7]]))
    a = _sim(g12, flight, effects=(ps.WindBias(north=-0.5, east=0.7),))
    b = _sim(g12, flight, wind=shifted)
    np.testing.assert_allclose(a.states, b.states, rtol=0, atol=1e-8)


def test_wind_scale_is_a_scaled_wind(g12, flight):
    scaled = ps.TimeTableWind.from_table(np.array([0.0, 10.0, 20.0]), 1.3 * np.array([[2.0, -1.0], [3.0, -1.5], [3.5, -2.5]]))
    a = _sim(g12, flight, effects=(ps.WindScale(factor=1.3),))
    b = _sim(g12, flight, wind=scaled)
    np.testing.assert_allclose(a.states, b.states, rtol=0, atol=1e-8)


def test_density_factor_is_a_denser_atmosphere(g12, flight):
    a = _sim(g12, flight, atmosphere=ps.ConstantDensity(rho=1.1), effects=(ps.DensityFactor(factor=0.9),))
    b = _sim(g12, flight, atmosphere=ps.ConstantDensity(rho=0.99))
    np.testing.assert_allclose(a.states, b.states, rtol=0, atol=1e-8)


def test_updraft_slows_the_descent_by_its_speed(g12, flight):
    # steady descent relative to the air: the ground descent rate drops by the updraft speed
    a = _sim(g12, flight, atmosphere=ps.ConstantDensity(), effects=(ps.Updraft(speed=1.5),))
    b = _sim(g12, flight, atmosphere=ps.ConstantDensity())
    np.testing.assert_allclose(np.asarray(b["Zdot"])[-5:] - np.asarray(a["Zdot"])[-5:], 1.5, atol=0.02)


def test_measurement_lag_and_antenna_offset_outputs(g12, flight):
    ref = _sim(g12, flight)
    lag = _sim(g12, flight, effects=(ps.MeasurementLag(delay=0.4),))
    np.testing.assert_allclose(lag["X"], np.asarray(ref["X"]) - 0.4 * np.asarray(ref["Xdot"]), atol=1e-9)
    np.testing.assert_allclose(lag["Zdot"], np.asarray(ref["Zdot"]) - 0.4 * np.gradient(np.asarray(ref["Zdot"]), TS),
                               atol=1e-9)
    ant = _sim(g12, flight, effects=(ps.AntennaOffset(distance=20.0),))
    dcm = np.stack([np.asarray(ps.body_to_ned(*s[6:9])) for s in np.asarray(ref.states)])
    np.testing.assert_allclose(np.stack([ant[c] for c in "XYZ"], 1) - np.stack([ref[c] for c in "XYZ"], 1),
                               20.0 * dcm[:, :, 2], atol=1e-9)
    np.testing.assert_allclose(ant.states, ref.states, atol=0)  # an output effect leaves the dynamics alone


def test_glide_drifts_through_the_air_at_cl_v_over_cd(g12):
    # still air, constant density: the steady horizontal air-relative speed balances lift and
    # drag, V_h = C V / C_d (C_d at the trim angle of attack, read off the simulation)
    atm = ps.ConstantDensity()
    y0 = release_state(g12, ps.ModelParams(), np.zeros(3), atmosphere=atm)
    ts = np.linspace(0.0, 120.0, 13)
    tr = ps.simulate(g12, y0, ts, atmosphere=atm, effects=(ps.Glide(x=0.05),), rtol=1e-9, atol=1e-9)
    vh = float(np.hypot(tr["Xdot"][-1], tr["Ydot"][-1]))
    V = float(np.linalg.norm([tr["Xdot"][-1], tr["Ydot"][-1], tr["Zdot"][-1]]))
    fc = ps.flight_conditions(ts[-1], tr.states[-1], g12, ps.ConstantWind(), atm)
    cd = float(ps.drag_coefficient(g12, ps.ModelParams(), fc.alpha_T))
    np.testing.assert_allclose(vh, 0.05 * V / cd, rtol=0.03)


def test_effect_parameter_errors():
    class NoParams(ps.AbstractEffect):
        k: jnp.ndarray = eqx.field(default=0.0, converter=jnp.asarray)

    with pytest.raises(ValueError, match="declares no estimable parameters"):
        ps.effect_parameters({"mine": NoParams()})
    with pytest.raises(ValueError, match="outside its bounds"):
        ps.effect_parameters({"wind_scale": ps.WindScale(factor=3.0)})
    with pytest.raises(ValueError, match="no '.'"):
        ps.effect_parameters({"a.b": ps.WindBias()})
    with pytest.raises(KeyError, match="unknown effect"):
        ps.effect_library(["wind_bias", "warp_drive"])
