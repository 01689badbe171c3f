"""The simulator against independent expectations: analytic limits, symmetry, scipy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm  # noqa: F401  (kept for readers comparing with the linear model)

import parasim_jax as ps

from .conftest import RHO, steady_descent_speed

N = 601  # one shape for every trajectory here, so the compiled simulate is shared
ATM = ps.ConstantDensity(RHO)


def _ts(t1):
    return jnp.linspace(0.0, t1, N)


def test_steady_descent_speed_constant_density(g12, still_air):
    v_ss = steady_descent_speed(g12)
    y0 = jnp.array([0, 0, 5.0, 0, 0, 0, 0, 0, 0, 0, 0, -2000.0])
    tr = ps.simulate(g12, y0, _ts(60.0), wind=still_air, atmosphere=ATM)
    assert int(tr.status) == 0
    assert float(tr["Zdot"][-1]) == pytest.approx(v_ss, rel=5e-3)
    assert float(tr["Zdot"][-1]) == pytest.approx(v_ss, rel=1e-6)  # tighter than the 0.5 %
    np.testing.assert_allclose(tr["Xdot"], 0.0, atol=1e-12)


def test_steady_descent_speed_isa_local_density(g12, still_air):
    y0 = jnp.array([0, 0, 9.0, 0, 0, 0, 0, 0, 0, 0, 0, -3000.0])
    tr = ps.simulate(g12, y0, _ts(120.0), wind=still_air)
    assert int(tr.status) == 0
    late = np.asarray(tr.ts) > 40.0
    rho = np.asarray(ps.ISA().density(-np.asarray(tr["Z"])))[late]
    expected = np.sqrt(2 * float(g12.mass) * float(g12.gravity) / (rho * float(g12.S_ref) * 0.8))
    np.testing.assert_allclose(np.asarray(tr["Zdot"])[late], expected, rtol=5e-3)


def test_steady_wind_ground_velocity_converges_to_wind(g12):
    wind = ps.ConstantWind((4.0, -2.5, 0.0))
    y0 = jnp.array([0, 0, 8.4, 0, 0, 0, 0, 0, 0.3, 0, 0, -1500.0])
    tr = ps.simulate(g12, y0, _ts(150.0), wind=wind, atmosphere=ATM)
    assert int(tr.status) == 0
    assert float(tr["Xdot"][-1]) == pytest.approx(4.0, abs=1e-3)
    assert float(tr["Ydot"][-1]) == pytest.approx(-2.5, abs=1e-3)


def _linear_pitch_model(system, params, rho, w0):
    """Hand-linearised planar (u, q, theta) dynamics about steady descent in still air.

    Derived from Eqns 1a, 2b, 12-15 with alpha = u/w0, alpha_T = |u|/w0, C_d'(0) = 0 and the
    small-angle gravity terms; w decouples at first order.
    """
    m, g = float(system.mass), float(system.gravity)
    k = 0.5 * rho * float(system.S_ref)
    cd0 = float(params.cd_offset + params.cd_scale * system.cd_table(0.0))
    cm_slope = float(params.cm_scale) * float(system.cm_table.derivative(0.0))
    zC, zD = float(system.R_CB[2]), float(system.R_DB[2])
    am = ps.apparent_mass(system, params, rho)
    A11, A15, A33, A55 = (float(x) for x in (am.A11, am.A15, am.A33, am.A55))
    mx, mz, c, Iya = m + A11, m + A33, float(system.J1) + A15, float(system.Iyy) + A55
    Mmat = np.array([[mx, c], [c, Iya]])
    # rows: [u, q, theta] coefficients of Fx + ... and My + ...
    Brows = np.array([
        [-k * w0 * cd0, -mz * w0, -m * g],
        [k * w0 * float(system.c_ref) * cm_slope - zC * k * w0 * cd0 + (A33 - A11) * w0, -c * w0, -zD * m * g],
    ])
    A = np.zeros((3, 3))
    A[:2] = np.linalg.solve(Mmat, Brows)
    A[2, 1] = 1.0
    return A


def test_small_angle_pendulum_period_matches_linear_analysis(g12, still_air):
    params = ps.ModelParams()
    w0 = steady_descent_speed(g12)
    A = _linear_pitch_model(g12, params, RHO, w0)
    lam = np.linalg.eigvals(A)
    osc = lam[np.abs(lam.imag) > 1e-9]
    assert osc.size == 2, f"expected one oscillatory pendulum mode, eigenvalues {lam}"
    period = 2 * np.pi / abs(osc[0].imag)

    theta0 = 0.01  # rad: small, so the linear model applies
    y0 = jnp.array([0, 0, w0, 0, 0, 0, 0, theta0, 0, 0, 0, -2000.0])
    tr = ps.simulate(g12, y0, _ts(6 * period), wind=still_air, atmosphere=ATM, rtol=1e-9, atol=1e-9)
    t, th = np.asarray(tr.ts), np.asarray(tr["theta"])
    # zero crossings (linear interpolation) after the fast non-oscillatory modes have died out
    idx = np.flatnonzero((th[:-1] * th[1:] < 0) & (t[:-1] > 0.5 * period))
    tc = t[idx] - th[idx] * (t[idx + 1] - t[idx]) / (th[idx + 1] - th[idx])
    measured = 2 * np.mean(np.diff(tc))
    assert len(tc) >= 6
    assert measured == pytest.approx(period, rel=2e-3)
    assert 5.0 < period < 15.0  # a 20 m pendulum, as a sanity check on the test itself


def test_free_fall_without_aerodynamics_or_apparent_mass(g12, still_air):
    off = ps.ModelParams(cd_offset=0.0, cd_scale=0.0, cm_scale=0.0, a11_scale=0.0, a15_scale=0.0,
                         a33_scale=0.0, a55_scale=0.0)
    y0 = jnp.array([0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, -3000.0])
    ts = _ts(10.0)
    tr = ps.simulate(g12, y0, ts, params=off, wind=still_air, atmosphere=ATM, rtol=1e-10, atol=1e-10)
    g = float(g12.gravity)
    np.testing.assert_allclose(tr["Z"], -3000.0 + 0.5 * g * np.asarray(ts) ** 2, rtol=0, atol=1e-7)
    np.testing.assert_allclose(tr["Zdot"], g * np.asarray(ts), atol=1e-8)
    np.testing.assert_allclose(tr["X"], 0.0, atol=1e-9)


def test_tumbling_free_fall_mass_centre_follows_the_parabola(g12, still_air):
    """With gravity only, the mass centre D falls freely whatever the body's rotation."""
    off = ps.ModelParams(cd_offset=0.0, cd_scale=0.0, cm_scale=0.0, a11_scale=0.0, a15_scale=0.0,
                         a33_scale=0.0, a55_scale=0.0)
    y0 = jnp.array([1.0, -0.5, 2.0, 0.2, 0.5, 0.1, 0.1, 0.3, 0.2, 0, 0, -3000.0])
    ts = _ts(10.0)
    tr = ps.simulate(g12, y0, ts, params=off, wind=still_air, atmosphere=ATM, rtol=1e-10, atol=1e-10)
    R = np.asarray(g12.R_DB)
    s = np.asarray(tr.states)
    C = np.asarray(jax.vmap(ps.body_to_ned)(s[:, 6], s[:, 7], s[:, 8]))
    pos_D = s[:, 9:12] + np.einsum("nij,j->ni", C, R)
    vD0 = C[0] @ (s[0, 0:3] + np.cross(s[0, 3:6], R))
    t = np.asarray(ts)[:, None]
    expected = pos_D[0] + vD0 * t + 0.5 * float(g12.gravity) * t**2 * np.array([0, 0, 1.0])
    np.testing.assert_allclose(pos_D, expected, rtol=0, atol=1e-6)
    assert np.ptp(s[:, 7]) > 1.0  # it really tumbles


def test_rotating_heading_and_wind_rotates_the_trajectory(g12):
    times = np.linspace(0, 80, 9)
    wind_ne = np.stack([3 + np.sin(times / 20), -1.5 + 0.5 * np.cos(times / 15)], axis=1)
    yaw = 0.7
    Rz = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    y0 = np.array([0.5, 0.2, 8.0, 0.01, 0.02, 0.0, 0.05, 0.1, 0.0, 10.0, -5.0, -1000.0])
    y0r = y0.copy()
    y0r[8] += yaw
    y0r[9:11] = Rz @ y0[9:11]
    ts = _ts(60.0)
    kw = dict(rtol=1e-10, atol=1e-10)
    a = ps.simulate(g12, y0, ts, wind=ps.TimeTableWind.from_table(times, wind_ne), **kw)
    b = ps.simulate(g12, y0r, ts, wind=ps.TimeTableWind.from_table(times, wind_ne @ Rz.T), **kw)
    xy_a = np.stack([a["X"], a["Y"]], axis=1) @ Rz.T
    np.testing.assert_allclose(np.stack([b["X"], b["Y"]], axis=1), xy_a, atol=1e-6)
    np.testing.assert_allclose(b["Z"], a["Z"], atol=1e-6)
    np.testing.assert_allclose(np.stack([b["Xdot"], b["Ydot"]], 1), np.stack([a["Xdot"], a["Ydot"]], 1) @ Rz.T, atol=1e-8)
    np.testing.assert_allclose(b.states[:, :8], a.states[:, :8], atol=1e-8)
    np.testing.assert_allclose(b["psi"], a["psi"] + yaw, atol=1e-8)


def test_diffrax_agrees_with_scipy_dop853(g12):
    times = np.linspace(0, 100, 11)
    wind = ps.TimeTableWind.from_table(times, np.stack([2 + np.sin(times / 25), -1 - 0.02 * times], 1))
    params = ps.ModelParams(cd_offset=0.1, cd_scale=0.9, a11_scale=1.3)
    y0 = np.array([1.0, -0.5, 7.5, 0.02, -0.03, 0.01, 0.05, 0.12, 0.3, 0.0, 0.0, -1200.0])
    ts = _ts(60.0)
    tr = ps.simulate(g12, y0, ts, params=params, wind=wind, rtol=1e-10, atol=1e-10)

    f = jax.jit(lambda t, y: ps.vector_field(t, y, g12, params, wind, ps.ISA()))
    ref = solve_ivp(lambda t, y: np.asarray(f(float(t), y)), (0.0, 60.0), y0, method="DOP853", rtol=1e-10, atol=1e-10,
                    t_eval=np.asarray(ts))
    assert ref.success
    ref_out = ps.output_channels(jnp.asarray(ref.y.T))
    for name in ps.OUTPUT_NAMES:
        got, exp = np.asarray(tr[name]), np.asarray(ref_out[name])
        scale = max(np.max(np.abs(exp)), 1e-3)
        assert np.max(np.abs(got - exp)) / scale < 1e-6, name
