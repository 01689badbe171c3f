"""system_from_spec (a canopy scaled from the G-12), expected_descent_rate and read_system."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import parasim_jax as ps

G0, R = 9.80665, 287.05287
D_G12 = 64 * 0.3048  # the G-12's nominal diameter [m] (data/README.md)
MASS_FIELDS = ("mass", "Ixx", "Iyy", "Izz", "J1", "R_DB", "R_CB")


def _alphas():
    return jnp.deg2rad(jnp.linspace(-90.0, 90.0, 73))


def test_the_g12_comes_back():
    g, s = ps.G12(), ps.system_from_spec(1060.0, D_G12, 0.80)
    for f in ("S_ref", "c_ref", "R_p", "l_SL", "gravity"):
        assert float(getattr(s, f)) == float(getattr(g, f)), f  # exactly
    for f in MASS_FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(s, f)), np.asarray(getattr(g, f)), rtol=1e-9, atol=0, err_msg=f)
    for t in ("cd_table", "cm_table"):
        a = _alphas()
        np.testing.assert_allclose(np.asarray(jax.vmap(getattr(s, t))(a)), np.asarray(jax.vmap(getattr(g, t))(a)), rtol=1e-14, atol=1e-15)


def test_scaling_rules():
    D0, m, cd = 1.8288, 16.9, 2.2
    s, g = ps.system_from_spec(m, D0, cd), ps.G12()
    sc, k = D0 / D_G12, m / 1060.0
    assert float(s.S_ref) == pytest.approx(math.pi * D0**2 / 4, rel=1e-15)
    assert float(s.c_ref) == D0
    assert float(s.R_p) / D0 == pytest.approx(6.7 / D_G12, rel=1e-14)
    assert float(s.l_SL) / D0 == pytest.approx(14.0 / D_G12, rel=1e-14)
    assert float(s.mass) == pytest.approx(m, rel=1e-15)
    # a body scaled by sc in length and k in mass: J1 ~ k sc, inertias ~ k sc^2, arms ~ sc
    assert float(s.J1) == pytest.approx(float(g.J1) * k * sc, rel=1e-12)
    for f in ("Ixx", "Iyy", "Izz"):
        assert float(getattr(s, f)) == pytest.approx(float(getattr(g, f)) * k * sc**2, rel=1e-12)
    np.testing.assert_allclose(np.asarray(s.R_CB), np.asarray(g.R_CB) * sc, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(s.R_DB), np.asarray(g.R_DB) * sc, rtol=1e-12)
    # the drag table: C_d*(0) = cd, the G-12's shape; C_m* unchanged
    assert float(s.cd_table(0.0)) == pytest.approx(cd, rel=1e-14)
    a = _alphas()
    np.testing.assert_allclose(np.asarray(jax.vmap(s.cd_table)(a)) / cd, np.asarray(jax.vmap(g.cd_table)(a)) / 0.80, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(jax.vmap(s.cm_table)(a)), np.asarray(jax.vmap(g.cm_table)(a)), rtol=1e-14, atol=1e-15)


def test_overrides_and_bad_arguments():
    s = ps.system_from_spec(16.9, 1.8288, 2.2, R_p=0.7, gravity=9.79, R_CB=[0.0, 0.0, 0.1])
    assert float(s.R_p) == 0.7 and float(s.gravity) == 9.79 and float(s.R_CB[2]) == 0.1
    assert float(s.l_SL) == pytest.approx(14.0 / D_G12 * 1.8288)  # the others still scaled
    with pytest.raises(ValueError, match="mass_kg"):
        ps.system_from_spec(16.9, 1.8288, 2.2, mass=20.0)
    with pytest.raises(ValueError, match=r"unknown ParachuteSystem field\(s\) \['Rp'\]"):
        ps.system_from_spec(16.9, 1.8288, 2.2, Rp=0.7)
    for args, name in (((0.0, 1.8, 2.2), "mass_kg"), ((16.9, -1.0, 2.2), "nominal_diameter_m"),
                       ((16.9, 1.8, float("nan")), "cd"), ((16.9, 1.8, True), "cd"), (("16.9", 1.8, 2.2), "mass_kg")):
        with pytest.raises(ValueError, match=name):
            ps.system_from_spec(*args)
    with pytest.raises(ValueError, match="R_p"):
        ps.system_from_spec(16.9, 1.8288, 2.2, R_p=-0.1)


def test_expected_descent_rate_is_drag_equals_weight():
    s = ps.system_from_spec(16.9, 1.8288, 2.2)
    atm = ps.SiteAtmosphere.from_surface(1401.0, 27.0)
    rho = float(atm.density(1401.0))
    v = float(ps.expected_descent_rate(s, atm, 1401.0))
    assert v == pytest.approx(math.sqrt(2 * 16.9 * G0 / (rho * math.pi * 1.8288**2 / 4 * 2.2)), rel=1e-13)
    assert 7.5 < v < 7.7
    # with the model's drag factors: C_d = theta_1 + theta_2 C_d*(0)
    p = ps.ModelParams(cd_offset=0.1, cd_scale=0.5)
    vp = float(ps.expected_descent_rate(s, atm, 1401.0, params=p))
    assert vp == pytest.approx(v * math.sqrt(2.2 / (0.1 + 0.5 * 2.2)), rel=1e-13)
    # vmappable over altitude; thinner air higher up, faster descent
    vs = jax.vmap(lambda h: ps.expected_descent_rate(s, atm, h))(jnp.array([1401.0, 1801.0, 2401.0]))
    assert np.all(np.diff(np.asarray(vs)) > 0)
    # the G-12 at sea level in ISA: the ~8.4 m/s of its docstring
    assert float(ps.expected_descent_rate(ps.G12(), ps.ISA(), 0.0)) == pytest.approx(8.4, abs=0.1)


def test_small_rocket_canopy_settles_at_the_terminal_speed_at_a_hot_high_site():
    system = ps.system_from_spec(16.9, 1.8288, 2.2)
    atm = ps.SiteAtmosphere.from_surface(1401.0, 27.0)  # datum = the site; Z = -400 m is 1801 m MSL
    assert float(ps.mass_matrix_margin(system, ps.ModelParams(), atm.density(1801.0))) > 0
    S = math.pi * 1.8288**2 / 4

    def v_terminal(h):  # the analytic terminal speed with the local density
        return np.sqrt(2 * 16.9 * G0 / (np.asarray(jax.vmap(atm.density)(jnp.asarray(h))) * S * 2.2))

    v0 = float(v_terminal(np.array([1801.0]))[0])
    ts = jnp.linspace(0.0, 60.0, 601)
    for theta0 in (0.0, 0.05):  # straight down, and released 3 degrees off the vertical
        y0 = jnp.array([0.0, 0, v0, 0, 0, 0, 0, theta0, 0, 0, 0, -400.0])
        traj = ps.simulate(system, y0, ts, atmosphere=atm)
        assert int(traj.status) == 0, traj.message()
        Z, Zdot = np.asarray(traj["Z"]), np.asarray(traj["Zdot"])
        late = np.asarray(ts) >= 20.0
        np.testing.assert_allclose(Zdot[late], v_terminal(1401.0 - Z[late]), rtol=0.01)
        assert abs(Zdot[-1] / v_terminal(np.array([1401.0 - Z[-1]]))[0] - 1) < 1e-3
        assert Z[-1] > 0  # it fell about 455 m at 7.6 m/s: below the site's level by the end
    # with the G-12's sea-level density instead (the silent default), the speed would be 10 % lower
    assert v_terminal(np.array([1401.0]))[0] / math.sqrt(2 * 16.9 * G0 / (1.225 * S * 2.2)) > 1.1


# --- read_system -----------------------------------------------------------------------------


def _json(path, obj):
    path.write_text(json.dumps(obj))
    return path


def test_read_system_spec_and_preset(tmp_path):
    s = ps.read_system(_json(tmp_path / "rocket.json", {"mass_kg": 16.9, "nominal_diameter_m": 1.8288, "cd": 2.2}))
    ref = ps.system_from_spec(16.9, 1.8288, 2.2)
    for f in MASS_FIELDS + ("S_ref", "R_p", "l_SL"):
        np.testing.assert_array_equal(np.asarray(getattr(s, f)), np.asarray(getattr(ref, f)))
    s = ps.read_system(_json(tmp_path / "r2.json", {
        "mass_kg": 16.9, "nominal_diameter_m": 1.8288, "cd": 2.2, "R_p": 0.7, "R_CB": [0, 0, 0.2],
        "cd_table": {"alpha_deg": [0, 20, 90], "values": [2.2, 2.0, 1.0]},
        "cm_table": {"alpha_deg": [0, 30, 90], "values": [0, 0.1, 0.3]}}))
    assert float(s.R_p) == 0.7 and float(s.R_CB[2]) == 0.2
    assert float(s.cd_table(np.deg2rad(20.0))) == pytest.approx(2.0) and float(s.cd_table(np.deg2rad(-20.0))) == pytest.approx(2.0)
    assert float(s.cm_table(np.deg2rad(-30.0))) == pytest.approx(-0.1)
    g = ps.read_system(_json(tmp_path / "g12.json", {"preset": "G12", "mass": 900.0}))
    assert float(g.mass) == 900.0 and float(g.Ixx) == float(ps.G12().Ixx)
    assert float(ps.read_system(_json(tmp_path / "g12b.json", {"preset": "g-12"})).S_ref) == float(ps.G12().S_ref)


@pytest.mark.parametrize(
    "obj, match",
    [
        ({"mass_kg": 16.9, "cd": 2.2}, r"missing key\(s\) \['nominal_diameter_m'\]"),
        ({"mass_kg": 16.9, "nominal_diameter_m": 1.8288, "cd": 2.2, "diameter": 2}, r"unknown key\(s\) \['diameter'\]"),
        ({"mass_kg": "16.9", "nominal_diameter_m": 1.8288, "cd": 2.2}, "key 'mass_kg' must be a number"),
        ({"mass_kg": -1, "nominal_diameter_m": 1.8288, "cd": 2.2}, "key 'mass_kg' must be > 0"),
        ({"mass_kg": 16.9, "nominal_diameter_m": 1.8288, "cd": 2.2, "mass": 3}, "key 'mass' is given by 'mass_kg'"),
        ({"mass_kg": 16.9, "nominal_diameter_m": 1.8288, "cd": 2.2, "R_CB": [0, 0]}, "key 'R_CB' must be a list of 3"),
        ({"mass_kg": 16.9, "nominal_diameter_m": 1.8288, "cd": 2.2, "R_p": -1}, "R_p must be finite and > 0"),
        ({"mass_kg": 16.9, "nominal_diameter_m": 1.8288, "cd": 2.2, "cd_table": [1, 2]}, "key 'cd_table' must be an object"),
        ({"mass_kg": 16.9, "nominal_diameter_m": 1.8288, "cd": 2.2, "cm_table": {"alpha_deg": [0, 10], "values": [0.1, 0.2]}},
         "key 'cm_table'.*odd"),
        ({"preset": "T11"}, "key 'preset' must be one of"),
        ({"preset": "G12", "cd": 0.9}, "key 'preset' cannot be combined"),
        ({"preset": "G12", "massa": 900}, r"unknown key\(s\) \['massa'\]"),
        ({"preset": "G12", "Ixx": None}, "key 'Ixx' must be a number"),
    ],
)
def test_read_system_errors_name_file_and_key(tmp_path, obj, match):
    f = _json(tmp_path / "system.json", obj)
    with pytest.raises(ValueError, match=match) as info:
        ps.read_system(f)
    assert "system.json" in str(info.value)


def test_read_system_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="none.json"):
        ps.read_system(tmp_path / "none.json")
