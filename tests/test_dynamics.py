"""Vector-field level checks: the closed-form mass-matrix solve, safe angles, symmetry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import parasim_jax as ps

RNG = np.random.default_rng(20261214)


def _random_state():
    s = np.zeros(12)
    s[0:3] = RNG.normal([0.5, -0.3, 8.0], 1.5)
    s[3:6] = RNG.normal(0.0, 0.3, 3)
    s[6:9] = RNG.normal(0.0, [0.3, 0.3, 2.0])
    s[9:12] = [RNG.normal(0, 50), RNG.normal(0, 50), -RNG.uniform(100, 2000)]
    return jnp.asarray(s)


@pytest.mark.parametrize("seed", range(5))
def test_accelerations_satisfy_the_papers_equations_1_and_2(g12, seed):
    """Plug the closed-form accelerations back into Eqns 1a-2c exactly as typeset."""
    state = _random_state()
    params = ps.ModelParams.from_array(jnp.asarray(RNG.uniform([0.4, 0, 0.5, 0, 0, 0, 0], [1, 1.5, 2, 3, 3, 3, 3])))
    wind = ps.ConstantWind(RNG.normal(0, 3, 3))
    atm = ps.ISA()
    d = ps.vector_field(0.0, state, g12, params, wind, atm)
    fc = ps.flight_conditions(0.0, state, g12, wind, atm)
    (Fx, Fy, Fz), (Mx, My, Mz) = ps.forces_moments(0.0, state, g12, params, fc)
    am = ps.apparent_mass(g12, params, fc.rho)
    A11, A15, A33, A55 = am.A11, am.A15, am.A33, am.A55
    m, J1, Ixx, Iyy, Izz = g12.mass, g12.J1, g12.Ixx, g12.Iyy, g12.Izz
    u, v, w, p, q, r = state[:6]
    ud, vd, wd, pd, qd, rd = d[:6]
    residuals = [
        Fx - ((m + A11) * (ud - v * r) + (m + A33) * q * w + (J1 + A15) * (qd + r * p)),
        Fy - ((m + A11) * (vd + u * r) - (m + A33) * p * w - (J1 + A15) * (pd - q * r)),
        Fz - ((m + A33) * wd - (m + A11) * (u * q - v * p) - (J1 + A15) * (p**2 + q**2)),
        Mx - ((Ixx + A55) * pd - (J1 + A15) * (vd - p * w + u * r) - (Iyy + A55 - Izz) * q * r + (A33 - A11) * v * w),
        My - ((Iyy + A55) * qd + (J1 + A15) * (ud + q * w - r * v) + (Ixx + A55 - Izz) * p * r - (A33 - A11) * u * w),
        Mz - (Izz * rd + (Iyy - Ixx) * p * q),
    ]
    scale = float(m * g12.gravity) * np.array([1, 1, 1, 20, 20, 20])
    np.testing.assert_allclose(np.asarray(residuals) / scale, 0.0, atol=1e-12)


def test_kinematics_match_eqns_6_and_7(g12):
    state = _random_state()
    d = ps.vector_field(0.0, state, g12)
    u, v, w, p, q, r, phi, th, psi = np.asarray(state[:9])
    expected = [
        p + q * np.sin(phi) * np.tan(th) + r * np.cos(phi) * np.tan(th),
        q * np.cos(phi) - r * np.sin(phi),
        q * np.sin(phi) / np.cos(th) + r * np.cos(phi) / np.cos(th),
        u * np.cos(psi) * np.cos(th) + v * (np.cos(psi) * np.sin(th) * np.sin(phi) - np.sin(psi) * np.cos(phi))
        + w * (np.cos(psi) * np.sin(th) * np.cos(phi) + np.sin(psi) * np.sin(phi)),
        u * np.sin(psi) * np.cos(th) + v * (np.sin(psi) * np.sin(th) * np.sin(phi) + np.cos(psi) * np.cos(phi))
        + w * (np.sin(psi) * np.sin(th) * np.cos(phi) - np.cos(psi) * np.sin(phi)),
        -u * np.sin(th) + v * np.cos(th) * np.sin(phi) + w * np.cos(th) * np.cos(phi),
    ]
    np.testing.assert_allclose(np.asarray(d[6:]), expected, rtol=1e-12, atol=1e-12)


STATE_CASES = {
    "at rest (zero airspeed)": ([0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, -1000.0], (0.0, 0.0, 0.0)),
    "alpha_T = 0 descent": ([0, 0, 8.4, 0, 0, 0, 0, 0, 0, 0, 0, -1000.0], (0.0, 0.0, 0.0)),
    "moving with the wind (zero airspeed)": ([3.0, -2.0, 0, 0.1, 0, 0, 0, 0, 0, 0, 0, -500.0], (3.0, -2.0, 0.0)),
    "flow along -z (w_air = 0 boundary)": ([1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, -500.0], (0.0, 0.0, 0.0)),
}


@pytest.mark.parametrize("case", list(STATE_CASES))
def test_no_nan_values_or_derivatives_at_singular_points(g12, case):
    state, wind = STATE_CASES[case]
    state = jnp.asarray(state, dtype=float)
    wind = ps.ConstantWind(wind)
    theta = ps.ModelParams().to_array()

    def f(state, theta):
        return ps.vector_field(0.0, state, g12, ps.ModelParams.from_array(theta), wind)

    vals = f(state, theta)
    jf = jax.jacfwd(f, argnums=(0, 1))(state, theta)
    jr = jax.jacrev(f, argnums=(0, 1))(state, theta)
    for arr in (vals, *jf, *jr):
        assert np.all(np.isfinite(np.asarray(arr))), case
    np.testing.assert_allclose(jf[0], jr[0], atol=1e-9)
    angles = ps.flight_angles(state[:3] - jnp.asarray(wind.velocity))
    assert all(np.isfinite(float(a)) for a in angles)


@pytest.mark.parametrize("angle_deg", [3.0, 12.0, 30.0])
def test_aero_force_and_moment_are_axisymmetric(g12, angle_deg):
    """Turning the airflow by 90 deg about the symmetry axis turns force and moment with it."""
    a = np.deg2rad(angle_deg)
    V = 8.0
    v_pitch = jnp.array([V * np.sin(a), 0.0, V * np.cos(a)])  # pure alpha
    Rz = jnp.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    params = ps.ModelParams()

    def aero(v_air):
        airspeed, aT, al, be = ps.flight_angles(v_air)
        fc = ps.FlightConditions(t=0.0, altitude=0.0, rho=1.225, dcm=jnp.eye(3), wind_ned=jnp.zeros(3),
                                 wind_body=jnp.zeros(3), v_air=v_air, airspeed=airspeed, alpha_T=aT, alpha=al,
                                 beta=be, qbar=0.5 * 1.225 * airspeed**2)
        return ps.aero_forces_moments(g12, params, fc)

    F1, M1 = aero(v_pitch)
    F2, M2 = aero(Rz @ v_pitch)
    np.testing.assert_allclose(F2, Rz @ F1, atol=1e-9)
    np.testing.assert_allclose(M2, Rz @ M1, atol=1e-9)
    # drag opposes the air-relative velocity
    assert float(jnp.dot(F1, v_pitch)) < 0


def test_mass_matrix_margin_flags_an_unphysical_body(g12):
    assert float(ps.mass_matrix_margin(g12, ps.ModelParams(), 1.225)) > 0
    thin = ps.G12(Ixx=1e5, Iyy=1e5)  # inertia about B below J1^2 / m: no rigid body has it
    assert float(ps.mass_matrix_margin(thin, ps.ModelParams(), 1.225)) < 0
