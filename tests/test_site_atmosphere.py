"""SiteAtmosphere, SoundingAtmosphere and their readers, against independent expectations."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import parasim_jax as ps

# constants written out here, not imported (ISO 2533 / US Standard Atmosphere 1976)
G0, R, R0 = 9.80665, 287.05287, 6356766.0


def _isa_pressure_by_hand(h):
    """ISA troposphere pressure [Pa] at geometric altitude h [m]: geopotential H = r0 h/(r0 + h),
    p = 101325 (1 - 0.0065 H / 288.15) ** (g0 / (0.0065 R))."""
    H = R0 * h / (R0 + h)
    return 101325.0 * (1.0 - 0.0065 * H / 288.15) ** (G0 / (0.0065 * R))


def _site(**kw):
    args = dict(datum_altitude=0.0, elevation=0.0, temperature=288.15, pressure=101325.0)
    args.update(kw)
    return ps.SiteAtmosphere(**args)


def test_with_isa_sea_level_values_it_is_isa_at_the_geopotential_altitude():
    """ISA evaluates its layers at geopotential altitude H(h); SiteAtmosphere takes the altitude
    as it is (constant g0). Fed H(h), it must equal ISA to rounding (ISA's pressure polynomial
    matches the closed form to 2e-14, test_atmosphere.py): asserted at 1e-12, far inside the
    1e-6 asked for. Fed h itself, the two differ by the geopotential correction h - H = h^2/(r0 + h)
    (3.9 m at 5 km) times the density's logarithmic slope: asserted to within 2 % of that estimate."""
    site = _site()
    h = np.linspace(0.0, 5000.0, 101)
    H = R0 * h / (R0 + h)
    isa = np.asarray(jax.vmap(ps.ISA().density)(h))
    np.testing.assert_allclose(np.asarray(jax.vmap(site.density)(H)), isa, rtol=1e-12, atol=0)
    raw = np.asarray(jax.vmap(site.density)(h)) / isa - 1.0
    dlnrho_dh = np.asarray(jax.vmap(jax.grad(lambda x: jnp.log(site.density(x))))(H))
    expected = dlnrho_dh * (h - H)  # first order: rho(h) = rho(H) + rho'(H) (h - H)
    np.testing.assert_allclose(raw[1:], expected[1:], rtol=0.02)
    assert 3.5e-4 < abs(raw[-1]) < 5e-4  # 4e-4 at 5 km, as the docstring says


def test_hot_high_site_density_is_station_pressure_over_r_t():
    p_s = _isa_pressure_by_hand(1401.0)
    assert float(ps.isa_pressure(1401.0)) == pytest.approx(p_s, rel=1e-12)
    atm = ps.SiteAtmosphere.from_surface(1401.0, 27.0)
    assert float(atm.datum_altitude) == 1401.0 and float(atm.pressure) == pytest.approx(p_s, rel=1e-12)
    rho_hand = p_s / (R * (27.0 + 273.15))
    assert float(atm.density(1401.0)) == pytest.approx(rho_hand, rel=1e-12)
    assert 0.99 < rho_hand < 1.0  # ~0.993 kg/m^3, against ISA's 1.0575 at 1401 m and 1.225 at sea level
    assert float(ps.ISA().density(1401.0)) / rho_hand - 1 > 0.06
    # 400 m above the site, by hand: T = T_s - 2.6 K, p = p_s (T/T_s)^(g0/(0.0065 R))
    T = 300.15 - 0.0065 * 400.0
    p = p_s * (T / 300.15) ** (G0 / (0.0065 * R))
    assert float(atm.temperature_at(1801.0)) == pytest.approx(T, rel=1e-14)
    assert float(atm.pressure_at(1801.0)) == pytest.approx(p, rel=1e-12)
    assert float(atm.density(1801.0)) == pytest.approx(p / (R * T), rel=1e-12)
    # a measured station pressure and another datum
    atm2 = ps.SiteAtmosphere.from_surface(1401.0, 27.0, pressure_pa=86000.0, datum_altitude=1000.0)
    assert float(atm2.density(1401.0)) == pytest.approx(86000.0 / (R * 300.15), rel=1e-12)
    assert float(atm2.altitude(-401.0)) == pytest.approx(1401.0)


@pytest.mark.parametrize("lapse", [-0.0065, -0.0098, 0.0, 1e-9, -1e-7, 0.004])
def test_altitude_from_pressure_inverts_pressure_at(lapse):
    atm = ps.SiteAtmosphere.from_surface(1401.0, 27.0, lapse_rate=lapse)
    h = np.linspace(-500.0, 6000.0, 66)
    p = np.asarray(jax.vmap(atm.pressure_at)(h))
    back = atm.altitude_from_pressure(p)  # NumPy in, NumPy out
    assert isinstance(back, np.ndarray) and back.shape == h.shape
    np.testing.assert_allclose(back, h, rtol=0, atol=1e-9)
    back_jax = jax.jit(lambda q: atm.altitude_from_pressure(q))(jnp.asarray(p))  # JAX, traced
    np.testing.assert_allclose(np.asarray(back_jax), h, rtol=0, atol=1e-9)
    assert float(atm.altitude_from_pressure(float(atm.pressure))) == pytest.approx(1401.0, abs=1e-9)


def test_isothermal_limit_is_the_exponential_atmosphere_and_smooth_in_the_lapse_rate():
    h = np.linspace(-1000.0, 8000.0, 37)
    iso = _site(lapse_rate=0.0)
    expo = 101325.0 * np.exp(-G0 * h / (R * 288.15)) / (R * 288.15)
    rho = np.asarray(jax.vmap(iso.density)(h))
    assert np.all(np.isfinite(rho))
    np.testing.assert_allclose(rho, expo, rtol=1e-13)
    # continuity across L = 0, and d rho / d L finite and equal to a central difference
    for L in (1e-12, -1e-12):
        np.testing.assert_allclose(np.asarray(jax.vmap(_site(lapse_rate=L).density)(h)), expo, rtol=1e-9)

    def rho_of_L(L, hh):
        return _site(lapse_rate=L).density(hh)

    g = np.asarray(jax.vmap(jax.grad(rho_of_L), in_axes=(None, 0))(0.0, h))
    assert np.all(np.isfinite(g))
    eps = 1e-6
    fd = (np.asarray(jax.vmap(lambda hh: rho_of_L(eps, hh))(h)) - np.asarray(jax.vmap(lambda hh: rho_of_L(-eps, hh))(h))) / (2 * eps)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-12)
    assert float(jax.grad(rho_of_L)(0.0, 0.0)) == 0.0  # at the site the pressure is p_s whatever L
    assert float(iso.altitude_from_pressure(float(iso.pressure_at(3000.0)))) == pytest.approx(3000.0, abs=1e-9)


def test_density_gradient_with_respect_to_temperature_matches_central_difference():
    def rho(T_c, h):
        return ps.SiteAtmosphere.from_surface(1401.0, T_c).density(h)

    for h in (1401.0, 1801.0, 3000.0):
        g = float(jax.grad(rho)(27.0, h))
        eps = 1e-4
        fd = (float(rho(27.0 + eps, h)) - float(rho(27.0 - eps, h))) / (2 * eps)
        assert np.isfinite(g) and g < 0
        assert g == pytest.approx(fd, rel=1e-7)
    # at the site, rho = p_s/(R T): d rho/dT = -rho / T exactly
    assert float(jax.grad(rho)(27.0, 1401.0)) == pytest.approx(-float(rho(27.0, 1401.0)) / 300.15, rel=1e-12)
    # vmappable over the fields too
    temps = jnp.array([-10.0, 0.0, 27.0, 40.0])
    batch = jax.vmap(lambda t: rho(t, 1801.0))(temps)
    np.testing.assert_allclose(np.asarray(batch), [float(rho(float(t), 1801.0)) for t in temps], rtol=1e-14)
    # and with respect to pressure and elevation
    gp = jax.grad(lambda p: ps.SiteAtmosphere.from_surface(1401.0, 27.0, pressure_pa=p).density(1801.0))(85000.0)
    assert float(gp) == pytest.approx(float(ps.SiteAtmosphere.from_surface(1401.0, 27.0, pressure_pa=85000.0).density(1801.0)) / 85000.0, rel=1e-12)


def test_validity_range_is_per_instance():
    hot = ps.SiteAtmosphere.from_surface(1401.0, 27.0)
    assert (hot.h_min, hot.h_max) == (-2000.0, 11000.0)  # 150 K would be at 24.5 km: the 11 km cap
    # a cold site with a steep lapse rate reaches 150 K at 1401 + (200 - 150)/0.01 = 6401 m
    cold = ps.SiteAtmosphere(datum_altitude=1401.0, elevation=1401.0, temperature=200.0, pressure=80000.0, lapse_rate=-0.01)
    assert cold.h_max == pytest.approx(6401.0)
    assert bool(cold.in_range(6400.0)) and not bool(cold.in_range(6402.0))
    assert float(cold.density(7000.0)) == pytest.approx(float(cold.density(6401.0)), rel=1e-14)  # held
    assert float(cold.temperature_at(9000.0)) == pytest.approx(150.0)
    # an inversion (T rising with altitude) has a lower 150 K limit: 1401 - (160 - 150)/0.02 = 901 m
    inv = ps.SiteAtmosphere(datum_altitude=1401.0, elevation=1401.0, temperature=160.0, pressure=80000.0, lapse_rate=0.02)
    assert inv.h_min == pytest.approx(901.0) and inv.h_max == 11000.0
    assert not bool(inv.in_range(900.0)) and bool(inv.in_range(902.0))
    np.testing.assert_array_equal(np.asarray(cold.in_range(jnp.array([0.0, 6000.0, 6500.0]))), [True, True, False])
    # the class-level range of AbstractAtmosphere is not what is used
    assert ps.SiteAtmosphere.__dict__["h_max"] is not ps.AbstractAtmosphere.h_max


def test_simulate_rejects_a_start_outside_this_instances_range():
    cold = ps.SiteAtmosphere(datum_altitude=1401.0, elevation=1401.0, temperature=200.0, pressure=80000.0, lapse_rate=-0.01)
    y0 = jnp.array([0, 0, 8.0, 0, 0, 0, 0, 0, 0, 0, 0, -5100.0])  # 6501 m MSL, above h_max = 6401 m
    with pytest.raises(ValueError, match="outside the atmosphere model's range"):
        ps.simulate(ps.G12(), y0, jnp.linspace(0, 1, 3), atmosphere=cold)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(temperature=0.0), r"temperature must be > 0 \[K\]"),
        (dict(temperature=-5.0), r"temperature must be > 0 \[K\]"),
        (dict(temperature=27.0), "150 K floor.*Celsius"),
        (dict(pressure=0.0), r"pressure must be > 0 \[Pa\]"),
        (dict(pressure=float("nan")), r"pressure must be finite \[Pa\]"),
        (dict(temperature=float("inf")), r"temperature must be finite \[K\]"),
        (dict(lapse_rate=float("nan")), r"lapse_rate must be finite \[K/m\]"),
        (dict(elevation=15000.0), "elevation"),
        (dict(datum_altitude=float("nan")), r"datum_altitude must be finite \[m\]"),
    ],
)
def test_bad_surface_values_raise(kw, match):
    with pytest.raises(ValueError, match=match):
        _site(**kw)


# --- sounding ------------------------------------------------------------------------------


def _profile(spacing, top=4401.0):
    """Levels from a SiteAtmosphere (the truth the table must reproduce)."""
    truth = ps.SiteAtmosphere.from_surface(1401.0, 27.0)
    h = np.arange(1401.0, top + 0.5, spacing)
    return truth, h, np.asarray(jax.vmap(truth.temperature_at)(h)), np.asarray(jax.vmap(truth.pressure_at)(h))


@pytest.mark.parametrize("spacing, tol", [(100.0, 1e-4), (300.0, 3e-4)])
def test_sounding_reproduces_the_profile_it_was_sampled_from(spacing, tol):
    truth, h, T, p = _profile(spacing)
    s = ps.SoundingAtmosphere.from_table(h, T, p, datum_altitude=1401.0)
    rho = np.asarray(jax.vmap(s.density)(jnp.asarray(h)))
    np.testing.assert_allclose(rho, p / (R * T), rtol=1e-13)  # exact at the levels
    hq = np.linspace(h[0], h[-1], 3001)
    err = np.max(np.abs(np.asarray(jax.vmap(s.density)(hq)) / np.asarray(jax.vmap(truth.density)(hq)) - 1))
    assert err < tol
    # the documented reason for taking the line out: a plain clamped spline of ln p and T
    # misses by far more in the end intervals
    lnp, tt = ps.Table1D.from_points(h, np.log(p)), ps.Table1D.from_points(h, T)
    plain = np.exp(np.asarray(jax.vmap(lnp)(hq))) / (R * np.asarray(jax.vmap(tt)(hq)))
    assert np.max(np.abs(plain / np.asarray(jax.vmap(truth.density)(hq)) - 1)) > 10 * err


def test_sounding_is_held_outside_and_in_range_within_the_margin():
    _, h, T, p = _profile(250.0)
    s = ps.SoundingAtmosphere.from_table(h, T, p, datum_altitude=1401.0, margin=50.0)
    assert (s.h_min, s.h_max) == (h[0] - 50.0, h[-1] + 50.0)
    assert float(s.density(0.0)) == pytest.approx(p[0] / (R * T[0]), rel=1e-13)
    assert float(s.density(9000.0)) == pytest.approx(p[-1] / (R * T[-1]), rel=1e-13)
    np.testing.assert_array_equal(np.asarray(jax.vmap(s.in_range)(jnp.array([h[0] - 51, h[0] - 49, h[-1] + 49, h[-1] + 51]))),
                                  [False, True, True, False])
    # differentiable with respect to the tabulated values
    g = jax.grad(lambda TT: ps.SoundingAtmosphere.from_table(h, TT, p, 1401.0).density(h[3]))(jnp.asarray(T))
    assert float(g[3]) == pytest.approx(-p[3] / (R * T[3] ** 2), rel=1e-10)


@pytest.mark.parametrize(
    "T_bad, p_bad, match",
    [((2, -1.0), None, "temperature must be finite and > 0.*index 2"),
     (None, (3, 1e9), "pressure must fall with altitude.*indices 2, 3")],
)
def test_sounding_table_validation(T_bad, p_bad, match):
    _, h, T, p = _profile(500.0)
    T, p = T.copy(), p.copy()
    if T_bad:
        T[T_bad[0]] = T_bad[1]
    if p_bad:
        p[p_bad[0]] = p_bad[1]
    with pytest.raises(ValueError, match=match):
        ps.SoundingAtmosphere.from_table(h, T, p, 1401.0)


def _write_sounding(path, h, T, p, wind=None, extra_header=""):
    cols = "altitude_m,temperature_K,pressure_Pa" + (",wind_north_mps,wind_east_mps" if wind is not None else "") + extra_header
    lines = [cols]
    for i in range(len(h)):
        row = [repr(float(h[i])), repr(float(T[i])), repr(float(p[i]))]
        if wind is not None:
            row += [repr(float(wind[i, 0])), repr(float(wind[i, 1]))]
        lines.append(",".join(row) + ("," + "x" if extra_header else ""))
    path.write_text("\n".join(lines) + "\n")


def test_read_sounding_with_wind(tmp_path):
    _, h, T, p = _profile(200.0)
    wind = np.stack([np.linspace(2.0, 6.0, len(h)), np.linspace(-1.0, 3.0, len(h)) ** 2], axis=1)
    f = tmp_path / "sonde.csv"
    _write_sounding(f, h, T, p, wind, extra_header=",note")  # an extra column is ignored
    atm, w = ps.read_sounding(f, datum_altitude=1401.0)
    assert isinstance(atm, ps.SoundingAtmosphere) and isinstance(w, ps.AltitudeTableWind)
    np.testing.assert_allclose(np.asarray(jax.vmap(atm.density)(jnp.asarray(h))), p / (R * T), rtol=1e-13)
    # the wind table is against altitude above the datum: the level at 2001 m MSL is 600 m up
    k = int(np.flatnonzero(h == 2001.0)[0])
    got = np.asarray(w(0.0, jnp.array([0.0, 0.0, -600.0])))
    np.testing.assert_allclose(got, [wind[k, 0], wind[k, 1], 0.0], atol=1e-12)
    # without wind columns: no wind
    f2 = tmp_path / "no_wind.csv"
    _write_sounding(f2, h, T, p)
    assert ps.read_sounding(f2, 1401.0)[1] is None


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda L: [L[0].replace("temperature_K", "temperature_C")] + L[1:], "missing column.*'temperature_K'.*kelvin"),
        (lambda L: [L[0] + ",wind_north_mps"] + [x + ",1.0" for x in L[1:]], "'wind_north_mps' without 'wind_east_mps'"),
        (lambda L: L[:3] + [L[3].replace(L[3].split(",")[1], "warm")] + L[4:], r"column 'temperature_K', row 3 \(line 4\).*'warm' is not a number"),
        (lambda L: L[:3] + [L[1]] + L[4:], r"'altitude_m' must be strictly increasing.*row 3 \(line 4\)"),
        (lambda L: L[:4] + [",".join(L[4].split(",")[:2] + ["99999.0"])] + L[5:], r"column 'pressure_Pa', row 4 \(line 5\).*fall with altitude"),
        (lambda L: L[:2] + [",".join([L[2].split(",")[0], "0", L[2].split(",")[2]])] + L[3:], r"column 'temperature_K', row 2 \(line 3\).*must be > 0"),
        (lambda L: L[:2], "at least 2 data rows"),
    ],
)
def test_read_sounding_errors_name_file_column_and_row(tmp_path, edit, match):
    _, h, T, p = _profile(500.0)
    f = tmp_path / "bad_sonde.csv"
    _write_sounding(f, h, T, p)
    f.write_text("\n".join(edit(f.read_text().splitlines())) + "\n")
    with pytest.raises(ValueError, match=match) as info:
        ps.read_sounding(f, 1401.0)
    assert "bad_sonde.csv" in str(info.value)


def test_read_sounding_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.csv"):
        ps.read_sounding(tmp_path / "nope.csv", 0.0)


# --- read_atmosphere -------------------------------------------------------------------------


def _json(path, obj):
    path.write_text(json.dumps(obj))
    return path


def test_read_atmosphere_models(tmp_path):
    atm, w = ps.read_atmosphere(_json(tmp_path / "isa.json", {"model": "isa", "temperature_offset_K": 15}), 1401.0)
    assert isinstance(atm, ps.ISA) and w is None
    assert float(atm.temperature_offset) == 15.0 and float(atm.datum_altitude) == 1401.0
    atm, _ = ps.read_atmosphere(_json(tmp_path / "isa0.json", {"model": "isa"}), 0.0)
    assert float(atm.temperature_offset) == 0.0
    atm, w = ps.read_atmosphere(_json(tmp_path / "site.json", {"model": "site", "elevation_m": 1401, "temperature_C": 27}), 1401.0)
    assert isinstance(atm, ps.SiteAtmosphere) and w is None
    assert float(atm.density(1401.0)) == pytest.approx(_isa_pressure_by_hand(1401.0) / (R * 300.15), rel=1e-12)
    atm, _ = ps.read_atmosphere(_json(tmp_path / "site2.json", {"model": "site", "elevation_m": 1401.0, "temperature_C": 27.0,
                                                                 "pressure_Pa": 86000, "lapse_rate_K_per_m": 0}), 1000.0)
    assert float(atm.pressure) == 86000.0 and float(atm.lapse_rate) == 0.0 and float(atm.datum_altitude) == 1000.0
    # a sounding next to the JSON file, named relative to it
    _, h, T, p = _profile(500.0)
    (tmp_path / "sub").mkdir()
    _write_sounding(tmp_path / "sub" / "sonde.csv", h, T, p, np.ones((len(h), 2)))
    atm, w = ps.read_atmosphere(_json(tmp_path / "sub" / "snd.json", {"model": "sounding", "file": "sonde.csv"}), 1401.0)
    assert isinstance(atm, ps.SoundingAtmosphere) and isinstance(w, ps.AltitudeTableWind)
    atm, _ = ps.read_atmosphere(_json(tmp_path / "abs.json", {"model": "sounding", "file": str(tmp_path / "sub" / "sonde.csv"),
                                                               "margin_m": 10}), 1401.0)
    assert atm.h_min == h[0] - 10.0


@pytest.mark.parametrize(
    "obj, match",
    [
        ({"temperature_offset_K": 0}, "missing key 'model'"),
        ({"model": "us76"}, "key 'model' must be one of"),
        ({"model": "isa", "temperature_offset": 5}, r"unknown key\(s\) \['temperature_offset'\]"),
        ({"model": "isa", "temperature_offset_K": "5"}, "key 'temperature_offset_K' must be a number"),
        ({"model": "site", "temperature_C": 27}, "missing key 'elevation_m'"),
        ({"model": "site", "elevation_m": 1401, "temperature_C": True}, "key 'temperature_C' must be a number"),
        ({"model": "site", "elevation_m": 1401, "temperature_C": 27, "pressure_Pa": -3}, "key 'pressure_Pa' must be > 0"),
        ({"model": "site", "elevation_m": 1401, "temperature_C": -300}, "temperature must be > 0"),
        ({"model": "sounding"}, "missing key 'file'"),
        ({"model": "sounding", "file": 3}, "key 'file' must be a file name"),
        ([1, 2], "must be a JSON object"),
    ],
)
def test_read_atmosphere_errors_name_file_and_key(tmp_path, obj, match):
    f = _json(tmp_path / "atm.json", obj)
    with pytest.raises(ValueError, match=match) as info:
        ps.read_atmosphere(f, 0.0)
    assert "atm.json" in str(info.value)


def test_read_atmosphere_missing_sounding_file(tmp_path):
    f = _json(tmp_path / "atm.json", {"model": "sounding", "file": "gone.csv"})
    with pytest.raises(FileNotFoundError, match="atm.json.*'file'.*gone.csv"):
        ps.read_atmosphere(f, 0.0)
    (tmp_path / "broken.json").write_text("{model: isa}")
    with pytest.raises(ValueError, match="broken.json: not valid JSON"):
        ps.read_atmosphere(tmp_path / "broken.json", 0.0)
