"""UpdraftLayer and Coning: the physics each docstring claims, checked against independent
first-order models of the same flight; derivatives against central differences; defaults
that change nothing."""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.data import release_state
from parasim_jax.model._dynamics import apparent_mass
from parasim_jax.model._library import Coning, UpdraftLayer

from ._fd import central_fd

ATM = ps.ConstantDensity()
N_SAMPLES = 401


def _simulate(system, y0, ts, layer=UpdraftLayer(), coning=Coning()):
    """Still air, constant density, tight tolerances; every flight of the physics tests carries
    the same pair of effects (the other one at "no effect") and as many samples, so they all
    share one compilation."""
    return ps.simulate(system, y0, ts, atmosphere=ATM, effects=(layer, coning), rtol=1e-9, atol=1e-9)


def _still_air_descent(system):
    """The analytic steady descent: ``V0 = sqrt(2 m g / (rho S_ref C_d(0)))`` [m/s], the
    vertical and horizontal velocity time constants ``tau_z = (m + A33) V0 / (2 m g)`` and
    ``tau_h = (m + A11) V0 / (m g)`` [s] (linearised drag: ``d(1/2 rho V^2 S C_d)/dV = 2 m g / V0``
    along the velocity, ``1/2 rho V0 S C_d = m g / V0`` across it), and ``C_d(0)``."""
    rho = float(ATM.density(0.0))
    m, g, S = float(system.mass), float(system.gravity), float(system.S_ref)
    cd0 = float(system.cd_table(0.0))
    V0 = np.sqrt(2 * m * g / (rho * S * cd0))
    am = apparent_mass(system, ps.ModelParams(), rho)
    return V0, (m + float(am.A33)) * V0 / (2 * m * g), (m + float(am.A11)) * V0 / (m * g), cd0


# -- UpdraftLayer -------------------------------------------------------------------------------

@pytest.mark.parametrize("strength, centre, thickness", [(2.0, 320.0, 160.0), (-1.5, 300.0, 140.0)])
def test_updraft_layer_changes_the_descent_rate_only_inside_the_layer(g12, strength, centre, thickness):
    # still air, constant density, released upright in steady descent at 550 m: without the
    # layer the ground descent rate stays V0 (analytic). In the layer the air-relative descent
    # is unchanged, so the ground descent rate drops by the updraft. Independent expectation:
    # the vertical velocity is a first-order lag (tau_z) of the air's vertical velocity along
    # the simulated height history, tau_z dD/dt = strength s(h(t)) - D, D = V0 - Zdot.
    V0, tau_z, _, _ = _still_air_descent(g12)
    y0 = release_state(g12, ps.ModelParams(), np.zeros(3), atmosphere=ATM, altitude=550.0, theta=0.0)
    ts = np.linspace(0.0, 60.0, N_SAMPLES)
    layer = UpdraftLayer(strength=strength, centre=centre, thickness=thickness)
    tr = _simulate(g12, y0, ts, layer=layer)
    h = -np.asarray(tr["Z"])
    D = V0 - np.asarray(tr["Zdot"])
    h_hi, h_lo, d = centre + thickness / 2, centre - thickness / 2, float(layer.edge_width)
    assert h[-1] < h_lo - 8 * d  # the flight passes through the whole layer

    tf = np.linspace(0.0, ts[-1], 60001)
    forcing = strength * np.asarray(layer.profile(jnp.asarray(np.interp(tf, ts, h))))
    lag = np.zeros_like(tf)
    dt = tf[1] - tf[0]
    for i in range(1, tf.size):  # trapezoidal forcing, explicit decay: the lag model's own error is O(dt)
        lag[i] = lag[i - 1] + dt * (0.5 * (forcing[i] + forcing[i - 1]) - lag[i - 1]) / tau_z
    np.testing.assert_allclose(D, np.interp(ts, tf, lag), rtol=0, atol=0.005 * abs(strength))  # measured 0.19 %

    # inside, 6 edge widths from both edges: the full updraft (the profile is >= 1 - 2 sigma(-6) = 0.995)
    inside = np.abs(h - centre) < thickness / 2 - 6 * d
    assert inside.sum() >= 4
    np.testing.assert_allclose(D[inside], strength, rtol=0.01)
    # outside (more than 8 edge widths from an edge, past the lag's few metres): unchanged
    above, below = h > h_hi + 8 * d, h < h_lo - 8 * d - 5 * V0 * tau_z
    assert above.sum() >= 8 and below.sum() >= 8
    outside = above | below
    np.testing.assert_array_less(np.abs(D[outside]), 1e-3 * abs(strength) + 1e-4)
    # the half-way transitions sit at the nominal edges, lagged by tau_z x the ground speed
    sgn = np.sign(strength)
    Dn = sgn * D / abs(strength)
    i = np.nonzero((Dn[:-1] < 0.5) & (Dn[1:] >= 0.5))[0]
    j = np.nonzero((Dn[:-1] >= 0.5) & (Dn[1:] < 0.5))[0]
    assert i.size == 1 and j.size == 1
    h_in = np.interp(0.5, Dn[i[0]:i[0] + 2], h[i[0]:i[0] + 2])
    h_out = np.interp(0.5, Dn[j[0]:j[0] + 2][::-1], h[j[0]:j[0] + 2][::-1])
    shift = tau_z * (V0 - strength / 2)
    np.testing.assert_allclose([h_in, h_out], [h_hi - shift, h_lo - shift], atol=1.0)  # measured within 0.4 m


def test_updraft_layer_profile():
    layer = UpdraftLayer(strength=1.0, centre=500.0, thickness=200.0, edge_width=10.0)
    s = lambda h: float(layer.profile(jnp.asarray(h)))
    np.testing.assert_allclose([s(400.0), s(600.0)], 0.5, atol=1e-8)  # half-strength edges
    assert s(500.0) > 0.9999 and s(200.0) < 1e-8 and s(800.0) < 1e-8  # 10 and 20 edge widths from an edge
    # 10 % -> 90 % over 2 ln 9 edge widths
    np.testing.assert_allclose(s(400.0 + 10.0 * np.log(9.0)) - s(400.0 - 10.0 * np.log(9.0)), 0.8, atol=1e-8)
    # the integral over height is the thickness, whatever the edge width (a thin, soft layer too)
    hh = np.linspace(-1000.0, 2000.0, 300001)
    for lay in (layer, UpdraftLayer(centre=500.0, thickness=20.0, edge_width=25.0)):
        np.testing.assert_allclose(np.trapezoid(np.asarray(lay.profile(jnp.asarray(hh))), hh), float(lay.thickness),
                                   rtol=1e-6)


# -- Coning ------------------------------------------------------------------------------------

def _sinusoid(t, x, period):
    """Least-squares ``x ~ c0 + a cos(w t) + b sin(w t)``: ``(amplitude, phase, rms residual)``,
    phase such that ``x ~ amplitude cos(w t - phase)``."""
    w = 2 * np.pi / period
    A = np.stack([np.ones_like(t), np.cos(w * t), np.sin(w * t)], axis=1)
    c = np.linalg.lstsq(A, x, rcond=None)[0]
    return np.hypot(c[1], c[2]), np.arctan2(c[2], c[1]), float(np.sqrt(np.mean((x - A @ c) ** 2)))


def _dominant_period(t, xs, periods):
    """The period of the single sinusoid (free mean) that explains most of the channels' variance."""
    return periods[int(np.argmin([sum(_sinusoid(t, x, p)[2] ** 2 for x in xs) for p in periods]))]


PERIOD = 40.0  # well above the G-12's pendulum period (~8 s), where the first-order model holds
CONING_CASES = {  # (a_n, b_n, a_e, b_e)
    "circling": (0.05, 0.0, 0.0, 0.05),  # a_n = b_e, b_n = -a_e: rotates north -> east
    "swing": (0.04, 0.0, 0.03, 0.0),  # along (4, 3): north and east in phase
}


@pytest.fixture(scope="module")
def coning_flights(g12):
    y0 = release_state(g12, ps.ModelParams(), np.zeros(3), atmosphere=ATM, altitude=900.0, theta=0.0)
    ts = np.linspace(0.0, 100.0, N_SAMPLES)  # 2.5 periods (the cost is the compilation, not the flight)
    out = {}
    for name, (an, bn, ae, be) in CONING_CASES.items():
        eff = Coning(north_cos=an, north_sin=bn, east_cos=ae, east_sin=be, period=PERIOD)
        out[name] = (eff, _simulate(g12, y0, ts, coning=eff))
    return ts, out


def test_coning_oscillates_at_its_period_with_the_first_order_amplitude(g12, coning_flights):
    # First-order model (still air, steady vertical descent at V0): a horizontal force C qbar S
    # against the horizontal drag of an air-relative drift dv, qbar S C_d dv / V0, with the
    # horizontal inertia m + A11: (m + A11) d(dv)/dt = qbar S (C - C_d dv / V0). A lag of gain
    # V0 / C_d and time constant tau_h = (m + A11) V0 / (m g): each component oscillates with
    # amplitude hypot(a, b) V0 / C_d / sqrt(1 + (w tau_h)^2) and lags its force by atan(w tau_h).
    # It leaves out the pendulum mode (period ~8 s for the G-12), so it holds for T >> 8 s: the
    # simulated amplitude is 1.5 % below it at T = 40 s, 3.5 % at 30 s, 6 % at 25 s (measured).
    V0, _, tau_h, cd0 = _still_air_descent(g12)
    w = 2 * np.pi / PERIOD
    gain = V0 / cd0 / np.sqrt(1 + (w * tau_h) ** 2)
    ts, flights = coning_flights
    sel = ts >= 10.0  # past the start-up transient (~5 tau_h; the pendulum mode is damped)
    t = ts[sel]
    for name, (eff, tr) in flights.items():
        an, bn, ae, be = CONING_CASES[name]
        xn, xe = np.asarray(tr["Xdot"])[sel], np.asarray(tr["Ydot"])[sel]
        assert _dominant_period(t, (xn, xe), np.arange(8.0, 50.0, 0.05)) == pytest.approx(PERIOD, rel=0.01)
        (amp_n, ph_n, rms_n), (amp_e, _, rms_e) = _sinusoid(t, xn, PERIOD), _sinusoid(t, xe, PERIOD)
        expected = [gain * np.hypot(an, bn), gain * np.hypot(ae, be)]
        np.testing.assert_allclose([amp_n, amp_e], expected, rtol=0.03, err_msg=name)  # measured -0.6 % .. -1.4 %
        np.testing.assert_allclose(eff.velocity_amplitude(V0, cd0, tau_h), expected, rtol=1e-12)
        assert max(rms_n, rms_e) < 0.05 * max(amp_n, amp_e)  # one sinusoid is the whole signal (measured <= 2.9 %)
        # the north response lags the north force (phase atan2(b_n, a_n)) by atan(w tau_h)
        np.testing.assert_allclose(ph_n - np.arctan2(bn, an), np.arctan(w * tau_h), atol=0.03,
                                   err_msg=name)  # measured 0.011 rad less
        # the force is horizontal: the descent rate changes only to second order (the airspeed
        # and C_d(alpha_T) of the drift), measured 0.8 % (circling) and 7.5 % (swing) of amp_n
        assert np.ptp(np.asarray(tr["Zdot"])[sel]) < 0.1 * amp_n


def test_circling_is_in_quadrature_and_a_swing_in_phase(coning_flights):
    ts, flights = coning_flights
    sel = ts >= 10.0
    res = {name: [_sinusoid(ts[sel], np.asarray(tr[c])[sel], PERIOD) for c in ("Xdot", "Ydot")]
           for name, (_, tr) in flights.items()}
    (an, ph_n, _), (ae, ph_e, _) = res["circling"]
    # rotating north -> east: the east velocity lags the north one by a quarter period, same size
    np.testing.assert_allclose(ph_e - ph_n, np.pi / 2, atol=0.02)  # measured 0.007 rad off
    np.testing.assert_allclose(ae / an, 1.0, rtol=0.02)
    v = np.stack([np.asarray(flights["circling"][1][c])[sel] for c in ("Xdot", "Ydot")], 1)
    v = v - v.mean(0)
    turn = v[:-1, 0] * v[1:, 1] - v[:-1, 1] * v[1:, 0]  # > 0: the velocity vector turns from north to east
    assert np.all(turn > 0)
    (sn, ph_n, _), (se, ph_e, _) = res["swing"]
    np.testing.assert_allclose(ph_e - ph_n, 0.0, atol=0.02)
    np.testing.assert_allclose(se / sn, 0.75, rtol=0.02)  # along the force's line (4, 3)
    np.testing.assert_allclose(flights["circling"][0].circling(), [0.05, 0.0], atol=1e-15)
    np.testing.assert_allclose(flights["swing"][0].circling(), [0.025, 0.025], atol=1e-15)


def test_coning_force_is_horizontal_in_ned_whatever_the_attitude(g12):
    eff = Coning(north_cos=0.03, north_sin=-0.02, east_cos=0.01, east_sin=0.04, period=7.0)
    state = jnp.array([0.8, -0.4, 8.0, 0.05, -0.04, 0.02, 0.3, -0.2, 1.1, 5.0, -3.0, -800.0])
    t = 2.3
    fc = ps.flight_conditions(t, state, g12, ps.ConstantWind(), ps.ISA())
    F, M = eff.force_moment(t, state, fc, g12)
    w = 2 * np.pi * t / 7.0
    k = float(fc.qbar) * float(g12.S_ref)
    expected = k * np.array([0.03 * np.cos(w) - 0.02 * np.sin(w), 0.01 * np.cos(w) + 0.04 * np.sin(w), 0.0])
    np.testing.assert_allclose(np.asarray(fc.dcm) @ np.asarray(F), expected, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(M, np.cross(np.asarray(g12.R_CB), np.asarray(F)), rtol=1e-12)  # at the canopy
    with pytest.raises(ValueError, match="period"):
        Coning(period=0.0)


# -- derivatives and defaults --------------------------------------------------------------------

TS_GRAD = jnp.linspace(0.0, 10.0, 11)
FIXED = dict(solver=diffrax.Tsit5(), stepsize_controller=diffrax.ConstantStepSize(), dt0=0.05, max_steps=250)


def _outputs_fn(system, y0):
    # x = [strength, centre, thickness, a_n, b_n, a_e, b_e]; fixed steps, so central
    # differences of the discrete solution converge to what autodiff computes
    def f(x):
        effects = (UpdraftLayer(strength=x[0], centre=x[1], thickness=x[2]),
                   Coning(north_cos=x[3], north_sin=x[4], east_cos=x[5], east_sin=x[6], period=6.0))
        tr = ps.simulate(system, y0, TS_GRAD, effects=effects, adjoint=diffrax.ForwardMode(), **FIXED)
        return jnp.stack([tr[n] for n in ps.OUTPUT_NAMES], axis=1)[1:].ravel()
    return f


def test_derivatives_match_central_differences(g12):
    # 10 s from 500 m at ~8.4 m/s: the flight crosses both edges of a 40 m layer at 450..490 m.
    # One compiled forward-mode derivative; its primal output also serves the differences.
    y0 = jnp.asarray(release_state(g12, ps.ModelParams(), np.array([1.0, -0.5, 0.0]), altitude=500.0))
    jvp = jax.jit(lambda x, v: jax.jvp(_outputs_fn(g12, y0), (x,), (v,)))
    f = lambda x: jvp(x, jnp.zeros_like(x))[0]
    for x in (np.array([1.5, 470.0, 40.0, 0.03, -0.02, 0.01, 0.04]),
              np.array([0.0, 470.0, 40.0, 0.0, 0.0, 0.0, 0.0])):  # "no effect": where the search starts
        J = np.stack([np.asarray(jvp(jnp.asarray(x), jnp.asarray(e))[1]) for e in np.eye(x.size)], axis=1)
        J_fd = central_fd(f, x, 1e-5)
        assert np.all(np.isfinite(J))
        atol = 1e-7 * np.maximum(np.max(np.abs(J_fd), axis=0, keepdims=True), 1.0)
        bad = np.abs(J - J_fd) > 1e-4 * np.abs(J_fd) + atol
        assert not bad.any(), f"{bad.sum()} entries differ at x = {x}; columns {np.nonzero(bad.any(0))[0]}"
        scale = np.max(np.abs(J), axis=0)
        assert np.all(scale[[0, 3, 4, 5, 6]] > 1e-3), scale  # strength and the coefficients are seen
        if x[0] == 0.0:  # at strength 0 the layer's centre and thickness are invisible
            np.testing.assert_array_equal(J[:, 1:3], 0.0)
        else:
            assert np.all(scale[1:3] > 1e-3), scale


def test_defaults_are_exactly_no_effect(g12):
    layer, coning = UpdraftLayer(), Coning()
    assert {k: v for k, v in ps.effect_library().items() if k in ("updraft_layer", "coning")} == {
        "updraft_layer": layer, "coning": coning}
    for p in ps.effect_parameters({"updraft_layer": layer, "coning": coning}):
        assert p.lower <= p.nominal <= p.upper
    rng = np.random.default_rng(0)
    wind = ps.ConstantWind((3.0, -1.5, 0.2))
    for _ in range(5):
        state = jnp.asarray(np.concatenate([rng.normal(0, 1, 3) + [0, 0, 8], rng.normal(0, 0.1, 6),
                                            rng.normal(0, 50, 2), [-rng.uniform(800, 1200)]]))
        t = float(rng.uniform(0, 100))
        # the layer sits where the state is, so its profile is ~1 there: only strength = 0 cancels it
        here = UpdraftLayer(centre=-float(state[11]))
        ref = ps.vector_field(t, state, g12, wind=wind)
        for effs in ((layer,), (here,), (coning,), (here, coning)):
            np.testing.assert_array_equal(ps.vector_field(t, state, g12, wind=wind, effects=effs), ref)
