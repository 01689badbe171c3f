import jax
import numpy as np
import pytest

import parasim_jax as ps

# U.S. Standard Atmosphere 1976 (= ISO 2533 below 32 km) tabulated density [kg/m^3] at
# geometric altitude [m]
ISA_TABLE = [(-1000.0, 1.3470), (0.0, 1.2250), (1000.0, 1.1117), (3000.0, 0.90925), (5000.0, 0.73643),
             (11000.0, 0.36480), (15000.0, 0.19476), (20000.0, 0.088910)]


@pytest.mark.parametrize("h, rho", ISA_TABLE)
def test_isa_density_matches_published_table(h, rho):
    assert float(ps.ISA().density(h)) == pytest.approx(rho, rel=2e-4)


def test_isa_temperature_and_datum():
    isa = ps.ISA(datum_altitude=1500.0)
    assert float(isa.temperature(0.0)) == pytest.approx(288.15)
    assert float(isa.temperature(11019.1)) == pytest.approx(216.65, abs=1e-3)  # tropopause: H = 11 km
    assert float(isa.altitude(-500.0)) == pytest.approx(2000.0)  # Z = -500 m is 500 m above the datum


def test_isa_is_differentiable_and_decreasing():
    drho = jax.vmap(jax.grad(ps.ISA().density))(np.linspace(-1500, 19500, 50))
    assert np.all(np.isfinite(drho)) and np.all(drho < 0)
    # hydrostatic check at sea level: d(rho)/dh = -rho g / (R T) * (1 + L R / g)
    g, R, T, L = 9.80665, 287.05287, 288.15, -0.0065
    expected = -1.225 * g / (R * T) * (1 + L * R / g)
    assert float(jax.grad(ps.ISA().density)(0.0)) == pytest.approx(expected, rel=1e-3)


def test_temperature_offset_lowers_density():
    assert float(ps.ISA(temperature_offset=15.0).density(0.0)) == pytest.approx(1.225 * 288.15 / 303.15, rel=2e-4)


def _isa_closed_form(h, dT=0.0):
    """rho(h) from the layer formulas written out in NumPy: p/P0 = (T/T0)^(-g/(L R)) below the
    tropopause and P11/P0 exp(-g (H - 11 km)/(R T11)) above, rho = p / (R (T + dT))."""
    g, R, T0, L, P0, H11 = 9.80665, 287.05287, 288.15, -0.0065, 101325.0, 11000.0
    T11 = T0 + L * H11
    H = 6356766.0 * h / (6356766.0 + h)
    T = np.where(H > H11, T11, T0 + L * np.minimum(H, H11))
    p = np.where(H > H11, P0 * (T11 / T0) ** (-g / (L * R)) * np.exp(-g * (H - H11) / (R * T11)),
                 P0 * (T / T0) ** (-g / (L * R)))
    return p / (R * (T + dT))


def test_isa_density_equals_the_layer_formulas_to_rounding():
    # the density evaluates the layers' pressure profiles as polynomials (no pow/exp in the
    # vector field): equal to the closed forms over the whole range and at the tropopause
    h = np.concatenate([np.linspace(-2000.0, 20000.0, 20001), [11019.05, 11019.1, 11019.15]])
    for dT in (0.0, 15.0):
        rho = np.asarray(jax.vmap(ps.ISA(temperature_offset=dT).density)(h))
        np.testing.assert_allclose(rho, _isa_closed_form(h, dT), rtol=2e-14, atol=0)
    # and so is its derivative (central differences of the closed form)
    hh = np.linspace(-1990.0, 19990.0, 23)
    d = np.asarray(jax.vmap(jax.grad(ps.ISA().density))(hh))
    np.testing.assert_allclose(d, (_isa_closed_form(hh + 0.01) - _isa_closed_form(hh - 0.01)) / 0.02, rtol=1e-7)
