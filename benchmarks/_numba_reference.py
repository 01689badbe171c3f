"""A compiled reference for parasim_jax: its vector field and its solver, ported to numba.

What is ported (read from parasim_jax and diffrax 0.7.2, written anew, no code copied):

* the 12-state G-12 vector field of ``parasim_jax.model._dynamics.vector_field`` (Eqns 1-18):
  the body-to-NED matrix, the ISA density (geopotential altitude, the library's Chebyshev
  polynomials of the two layers' pressure, clipped to -2 .. 20 km), a ``TimeTableWind``
  (``Table1D``: clamped cubic spline, held outside the table, the equal-spacing interval
  rule when the table has one), the flight angles with the library's "safe" forms at zero
  airspeed, drag and moment tables (``Table1D`` with the counting interval rule), gravity,
  the moment arms, the apparent masses and the closed-form 2x2 solves of the mass matrix;
* ``diffrax.Tsit5`` (7 stages, FSAL, the embedded error estimate ``b_sol - b_error``, the
  5th-order dense output) stepped by ``diffrax.PIDController(rtol, atol)`` with its defaults
  (pcoeff 0, icoeff 1, dcoeff 0; error order 5; RMS norm of ``error / (atol + rtol
  max(|y0|, |y1|))``; factor ``clip(0.9 / err**(1/5), 1, 10)`` when kept and ``clip(., 0.2, 0.9)``
  when rejected);
* ``diffeqsolve``'s loop as ``ps.simulate`` calls it: first step ``dt0 = 0.01`` s (with
  ``dt0=None`` ``PIDController.init`` would select one, but ``diffeqsolve`` hands it a
  ``WrapTerm``, which is not an ``ODETerm``, so ``_select_initial_step`` returns 0.01), the
  end clipping within 100 ULP of ``t1``, ``SaveAt(ts=...)`` by dense interpolation of every
  accepted step at the sample times it passed, ``max_steps`` and the step statistics;
* the status codes of ``ps.simulate`` that this configuration can give (mass matrix, max
  steps, non-finite state, altitude out of range);
* the PEM cost of ``parasim_jax.estimate`` as its work pool computes it (``_pool.py``): the
  output channels, ``mask * (y - y_hat)``, the diagonal weights, ``+inf`` on a failure.

Everything is a function of plain arrays: :func:`pack_model` turns a ``ParachuteSystem``, a
``TimeTableWind`` and an ``ISA`` into the tuple the compiled functions take, so one
compilation serves every system, wind and atmosphere (as the JAX program takes them as
traced arguments). The batch functions come in a serial form (one core) and a ``prange``
form (numba's threads, as many as ``numba.set_num_threads`` allows); the RHS loop and the
single solve also in a one-iteration ``prange`` form. On the project's machine (AMD Zen 5,
numba 0.68.1, 2026-12-25) the ``prange`` forms run 2.3-2.9x faster than the plain functions
on one thread, with the same results bit for bit (one RHS 0.26 us against 0.65 us, one solve
0.39 ms against 0.86-1.14 ms, the study's points 0.55 ms against 1.30 ms per simulation),
whatever CPU target numba is given; numba evidently compiles a ``prange`` body differently.
``numba_reference.py`` times both forms and takes the faster as the reference.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import njit, prange

from parasim_jax.model import _atmosphere as _atm

_JIT = dict(cache=True, error_model="numpy", fastmath=False)

# --- ISA constants and its pressure polynomials (the library's own coefficients) -----------
_G0 = _atm._G0
_R_AIR = _atm._R_AIR
_T0 = _atm._T0
_P0 = _atm._P0
_LAPSE = _atm._LAPSE
_H_TROP = _atm._H_TROPOPAUSE
_T_TROP = _atm._T_TROPOPAUSE
_H_MIN, _H_MAX = _atm._H_MIN, _atm._H_MAX
_R_EARTH = _atm._R_EARTH
_TROP_COEF = np.array(_atm._TROPOSPHERE.coef)
_TROP_CENTRE, _TROP_HALF = float(_atm._TROPOSPHERE.centre), float(_atm._TROPOSPHERE.half)
_STRAT_COEF = np.array(_atm._STRATOSPHERE.coef)
_STRAT_CENTRE, _STRAT_HALF = float(_atm._STRATOSPHERE.centre), float(_atm._STRATOSPHERE.half)
_TINY = 1e-30

# --- Tsit5 (Tsitouras 2011) as diffrax tabulates it -------------------------------------
_A = np.zeros((7, 7))
_A[1, :1] = [161 / 1000]
_A[2, :2] = [-0.8480655492356988544426874250230774675121177393430391537369234245294192976164141156943e-2,
             0.3354806554923569885444268742502307746751211773934303915373692342452941929761641411569]
_A[3, :3] = [2.897153057105493432130432594192938764924887287701866490314866693455023795137503079289,
             -6.359448489975074843148159912383825625952700647415626703305928850207288721235210244366,
             4.362295432869581411017727318190886861027813359713760212991062156752264926097707165077]
_A[4, :4] = [5.325864828439256604428877920840511317836476253097040101202360397727981648835607691791,
             -11.74888356406282787774717033978577296188744178259862899288666928009020615663593781589,
             7.495539342889836208304604784564358155658679161518186721010132816213648793440552049753,
             -0.9249506636175524925650207933207191611349983406029535244034750452930469056411389539635e-1]
_A[5, :5] = [5.861455442946420028659251486982647890394337666164814434818157239052507339770711679748,
             -12.92096931784710929170611868178335939541780751955743459166312250439928519268343184452,
             8.159367898576158643180400794539253485181918321135053305748355423955009222648673734986,
             -0.7158497328140099722453054252582973869127213147363544882721139659546372402303777878835e-1,
             -0.2826905039406838290900305721271224146717633626879770007617876201276764571291579142206e-1]
_B_SOL = np.array([0.9646076681806522951816731316512876333711995238157997181903319145764851595234062815396e-1,
                   1 / 100,
                   0.4798896504144995747752495322905965199130404621990332488332634944254542060153074523509,
                   1.379008574103741893192274821856872770756462643091360525934940067397245698027561293331,
                   -3.290069515436080679901047585711363850115683290894936158531296799594813811049925401677,
                   2.324710524099773982415355918398765796109060233222962411944060046314465391054716027841,
                   0.0])
_A[6, :6] = _B_SOL[:6]  # FSAL: the last stage is evaluated at the step's solution
# the 4th-order embedded solution's weights (b_error = b_sol - b_hat)
_B_HAT = np.array([0.9468075576583945807478876255758922856117527357724631226139574065785592789071067303271e-1,
                   0.9183565540343253096776363936645313759813746240984095238905939532922955247253608687270e-2,
                   0.4877705284247615707855642599631228241516691959761363774365216240304071651579571959813,
                   1.234297566930478985655109673884237654035539930748192848315425833500484878378061439761,
                   -2.707712349983525454881109975059321670689605166938197378763992255714444407154902012702,
                   1.866628418170587035753719399566211498666255505244122593996591602841258328965767580089,
                   1 / 66])
_B_ERR = _B_SOL - _B_HAT
_C = np.array([0.0, 161 / 1000, 327 / 1000, 9 / 10,
               0.9800255409045096857298102862870245954942137979563024768854764293221195950761080302604, 1.0, 1.0])

# PIDController defaults (pcoeff = dcoeff = 0, icoeff = 1), Tsit5's error order 5
_SAFETY, _FACTORMIN, _FACTORMAX = 0.9, 0.2, 10.0
_COEFF1 = 1.0 / 5.0
_FIRST_STEP = 0.01  # what diffeqsolve's PIDController.init gives with dt0=None (see the docstring)

# Trajectory.status codes of ps.simulate
SUCCESS, MAX_STEPS_REACHED, NONFINITE_STATE, ALTITUDE_OUT_OF_RANGE, MASS_MATRIX_NOT_POSITIVE = 0, 1, 3, 4, 5

# layout of the model's scalar array
(_MASS, _IXX, _IYY, _IZZ, _J1, _RP, _LSL, _SREF, _CREF, _RCB0, _RCB1, _RCB2, _RDB0, _RDB1, _RDB2, _GRAV, _DATUM,
 _TOFF) = range(18)


def _table_arrays(table, vector: bool):
    x = np.ascontiguousarray(np.asarray(table.x, dtype=np.float64))
    y = np.ascontiguousarray(np.asarray(table.y, dtype=np.float64))
    m = np.ascontiguousarray(np.asarray(table.m, dtype=np.float64))
    if vector != (y.ndim == 2):
        raise ValueError(f"table values have shape {y.shape}")
    inv = 0.0 if table.inverse_spacing is None else float(table.inverse_spacing)
    return x, y, m, inv


def pack_model(system, wind, atmosphere):
    """The tuple of arrays the compiled functions take: ``(consts, cd_x, cd_y, cd_m, cd_inv,
    cm_x, cm_y, cm_m, cm_inv, wind_x, wind_y, wind_m, wind_inv)``.

    Args:
        system: a ``ParachuteSystem``; wind: a ``TimeTableWind``; atmosphere: an ``ISA``.
    """
    import parasim_jax as ps

    if type(wind) is not ps.TimeTableWind:
        raise ValueError(f"the numba port has a TimeTableWind only, got {type(wind).__name__}")
    if type(atmosphere) is not ps.ISA:
        raise ValueError(f"the numba port has the ISA only, got {type(atmosphere).__name__}")
    f = lambda v: float(np.asarray(v))
    consts = np.array([
        f(system.mass), f(system.Ixx), f(system.Iyy), f(system.Izz), f(system.J1), f(system.R_p), f(system.l_SL),
        f(system.S_ref), f(system.c_ref), *np.asarray(system.R_CB, dtype=float), *np.asarray(system.R_DB, dtype=float),
        f(system.gravity), f(atmosphere.datum_altitude), f(atmosphere.temperature_offset),
    ])
    return (consts, *_table_arrays(system.cd_table, False), *_table_arrays(system.cm_table, False),
            *_table_arrays(wind.table, True))


# --- the vector field ---------------------------------------------------------------------
@njit(**_JIT)
def _interval(x, inv, xc):
    n = x.shape[0]
    if inv == 0.0:  # count the interior breakpoints passed
        i = 0
        for k in range(1, n - 1):
            if xc >= x[k]:
                i += 1
        return i
    i = int(math.floor((xc - x[0]) * inv))
    i = min(max(i, 0), n - 2)
    if i < n - 2 and xc >= x[min(i + 1, n - 1)]:
        i += 1
    if i > 0 and xc < x[i]:
        i -= 1
    return i


@njit(**_JIT)
def _spline_weights(x, inv, xq):
    n = x.shape[0]
    xc = min(max(xq, x[0]), x[n - 1])
    i = _interval(x, inv, xc)
    x0 = x[i]
    h = x[i + 1] - x0
    t = (xc - x0) / h
    s = 1.0 - t
    return i, s, t, (h * h / 6.0), (s ** 3 - s), (t ** 3 - t)


@njit(**_JIT)
def _table(x, y, m, inv, xq):
    i, s, t, hh, cs, ct = _spline_weights(x, inv, xq)
    return s * y[i] + t * y[i + 1] + hh * (cs * m[i] + ct * m[i + 1])


@njit(**_JIT)
def _table3(x, y, m, inv, xq):
    i, s, t, hh, cs, ct = _spline_weights(x, inv, xq)
    a = s * y[i, 0] + t * y[i + 1, 0] + hh * (cs * m[i, 0] + ct * m[i + 1, 0])
    b = s * y[i, 1] + t * y[i + 1, 1] + hh * (cs * m[i, 1] + ct * m[i + 1, 1])
    c = s * y[i, 2] + t * y[i + 1, 2] + hh * (cs * m[i, 2] + ct * m[i + 1, 2])
    return a, b, c


@njit(**_JIT)
def _horner(coef, centre, half, x):
    s = (x - centre) / half
    out = coef[0]
    for k in range(1, coef.shape[0]):
        out = out * s + coef[k]
    return out


@njit(**_JIT)
def isa_density(altitude, temperature_offset):
    """``ISA.density``: geopotential altitude, the two layers' pressure polynomials."""
    hg = min(max(altitude, _H_MIN), _H_MAX)
    h = _R_EARTH * hg / (_R_EARTH + hg)
    h_trop = min(h, _H_TROP)
    if h > _H_TROP:
        p = _P0 * _horner(_STRAT_COEF, _STRAT_CENTRE, _STRAT_HALF, max(h, _H_TROP))
        temp = _T_TROP + temperature_offset
    else:
        p = _P0 * _horner(_TROP_COEF, _TROP_CENTRE, _TROP_HALF, h_trop)
        temp = (_T0 + _LAPSE * h_trop) + temperature_offset
    return p / (_R_AIR * temp)


@njit(**_JIT)
def _safe_atan2(y, x):
    if x * x + y * y > _TINY:
        return math.atan2(y, x)
    return 0.0


@njit(**_JIT)
def _safe_hypot2(a, b):
    s = a * a + b * b
    return math.sqrt(s) if s > _TINY else 0.0


@njit(**_JIT)
def _apparent_mass(c, th, rho):
    A11 = th[3] * (math.pi / 3.0) * rho * c[_RP] ** 3
    A15 = 0.2 * th[4] * A11 * math.sqrt(c[_RP] ** 2 + c[_LSL] ** 2)
    A33 = 2.0 * th[5] * A11
    A55 = 0.192 * th[6] * c[_RP] ** 2 * A11
    return A11, A15, A33, A55


@njit(**_JIT)
def mass_matrix_margin(model, th, rho):
    """``mass_matrix_margin``: > 0 where the coupled mass matrix is positive definite."""
    c = model[0]
    A11, A15, A33, A55 = _apparent_mass(c, th, rho)
    mx = c[_MASS] + A11
    cc = c[_J1] + A15
    det_q = mx * (c[_IYY] + A55) - cc * cc
    det_p = mx * (c[_IXX] + A55) - cc * cc
    scale = mx * (max(c[_IXX], c[_IYY]) + abs(A55))
    return min(min(det_q, det_p) / scale, min(mx, c[_MASS] + A33) / c[_MASS])


@njit(**_JIT)
def rhs(t, y, th, model, dy):
    """``vector_field(t, y, system, ModelParams(th), wind, ISA)`` into ``dy``."""
    c = model[0]
    u, v, w, p, q, r = y[0], y[1], y[2], y[3], y[4], y[5]
    phi, theta, psi = y[6], y[7], y[8]
    cph, sph = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    cps, sps = math.cos(psi), math.sin(psi)
    d00 = cps * cth
    d01 = cps * sth * sph - sps * cph
    d02 = cps * sth * cph + sps * sph
    d10 = sps * cth
    d11 = sps * sth * sph + cps * cph
    d12 = sps * sth * cph - cps * sph
    d20 = -sth
    d21 = cth * sph
    d22 = cth * cph
    rho = isa_density(c[_DATUM] - y[11], c[_TOFF])
    wn, we, wd = _table3(model[9], model[10], model[11], model[12], t)
    # wind in body axes (dcm^T wind), then the air-relative velocity (Eqn 8)
    va0 = u - (d00 * wn + d10 * we + d20 * wd)
    va1 = v - (d01 * wn + d11 * we + d21 * wd)
    va2 = w - (d02 * wn + d12 * we + d22 * wd)
    s3 = va0 * va0 + va1 * va1 + va2 * va2
    airspeed = math.sqrt(s3) if s3 > _TINY else 0.0
    alpha_T = _safe_atan2(_safe_hypot2(va0, va1), va2)
    sw = va2 + (1.0 if va2 == 0.0 else 0.0)
    sgn = 1.0 if sw > 0.0 else (-1.0 if sw < 0.0 else 0.0)
    alpha = _safe_atan2(va0 * sgn, abs(va2))
    beta = _safe_atan2(va1, _safe_hypot2(va0, va2))
    qbar = 0.5 * rho * airspeed ** 2
    # aerodynamics (Eqns 12, 14, 16, 17)
    cd = th[0] + th[1] * _table(model[1], model[2], model[3], model[4], alpha_T)
    fa = -0.5 * rho * airspeed * c[_SREF] * cd
    Fa0, Fa1, Fa2 = fa * va0, fa * va1, fa * va2
    k = qbar * c[_SREF] * c[_CREF] * th[2]
    Ma0 = k * -_table(model[5], model[6], model[7], model[8], beta)
    Ma1 = k * _table(model[5], model[6], model[7], model[8], alpha)
    Ma2 = k * 0.0
    mg = c[_MASS] * c[_GRAV]
    Fg0, Fg1, Fg2 = mg * -sth, mg * (cth * sph), mg * (cth * cph)
    F0, F1, F2 = Fa0 + Fg0, Fa1 + Fg1, Fa2 + Fg2
    rc0, rc1, rc2 = c[_RCB0], c[_RCB1], c[_RCB2]
    rd0, rd1, rd2 = c[_RDB0], c[_RDB1], c[_RDB2]
    M0 = Ma0 + (rc1 * Fa2 - rc2 * Fa1) + (rd1 * Fg2 - rd2 * Fg1)
    M1 = Ma1 + (rc2 * Fa0 - rc0 * Fa2) + (rd2 * Fg0 - rd0 * Fg2)
    M2 = Ma2 + (rc0 * Fa1 - rc1 * Fa0) + (rd0 * Fg1 - rd1 * Fg0)
    # the mass matrix of Eqns 1-2, in closed form
    A11, A15, A33, A55 = _apparent_mass(c, th, rho)
    m = c[_MASS]
    mx = m + A11
    mz = m + A33
    cc = c[_J1] + A15
    Ixa = c[_IXX] + A55
    Iya = c[_IYY] + A55
    dA = A33 - A11
    b1 = F0 + mx * v * r - mz * q * w - cc * r * p
    b2 = M1 - cc * (q * w - r * v) - (c[_IXX] + A55 - c[_IZZ]) * p * r + dA * u * w
    det_uq = mx * Iya - cc * cc
    dy[0] = (Iya * b1 - cc * b2) / det_uq
    dy[4] = (mx * b2 - cc * b1) / det_uq
    b3 = F1 - mx * u * r + mz * p * w - cc * q * r
    b4 = M0 + cc * (u * r - p * w) + (c[_IYY] + A55 - c[_IZZ]) * q * r - dA * v * w
    det_vp = mx * Ixa - cc * cc
    dy[1] = (Ixa * b3 + cc * b4) / det_vp
    dy[3] = (mx * b4 + cc * b3) / det_vp
    dy[2] = (F2 + mx * (u * q - v * p) + cc * (p * p + q * q)) / mz
    dy[5] = (M2 - (c[_IYY] - c[_IXX]) * p * q) / c[_IZZ]
    # Euler kinematics (Eqn 6) and position (Eqn 7)
    tth, secth = math.tan(theta), 1.0 / math.cos(theta)
    dy[6] = p + (q * sph + r * cph) * tth
    dy[7] = q * cph - r * sph
    dy[8] = (q * sph + r * cph) * secth
    dy[9] = d00 * u + d01 * v + d02 * w
    dy[10] = d10 * u + d11 * v + d12 * w
    dy[11] = d20 * u + d21 * v + d22 * w


@njit(**_JIT)
def outputs(y, out):
    """The 12 output channels of ``OUTPUT_NAMES`` (X, Y, Z, Xdot, Ydot, Zdot, phi, theta, psi, p, q, r)."""
    cph, sph = math.cos(y[6]), math.sin(y[6])
    cth, sth = math.cos(y[7]), math.sin(y[7])
    cps, sps = math.cos(y[8]), math.sin(y[8])
    u, v, w = y[0], y[1], y[2]
    out[0], out[1], out[2] = y[9], y[10], y[11]
    out[3] = cps * cth * u + (cps * sth * sph - sps * cph) * v + (cps * sth * cph + sps * sph) * w
    out[4] = sps * cth * u + (sps * sth * sph + cps * cph) * v + (sps * sth * cph - cps * sph) * w
    out[5] = -sth * u + cth * sph * v + cth * cph * w
    out[6], out[7], out[8] = y[6], y[7], y[8]
    out[9], out[10], out[11] = y[3], y[4], y[5]


@njit(**_JIT)
def rhs_loop(n, h, y0, th, model):
    """``n`` explicit-Euler updates ``y <- y + h f(t, y)`` (the RHS timing loop)."""
    y = y0.copy()
    dy = np.empty(12)
    for i in range(n):
        rhs(i * 1e-3, y, th, model, dy)
        for j in range(12):
            y[j] = y[j] + h * dy[j]
    return y


@njit(parallel=True, **_JIT)
def rhs_loop_parallel(n, h, y0, th, model, out):
    """:func:`rhs_loop` as the body of a one-iteration ``prange`` (result into ``out``): the
    faster form on the project's machine (see the module docstring)."""
    for _ in prange(1):
        out[:] = rhs_loop(n, h, y0, th, model)


# --- Tsit5 with the PID controller ----------------------------------------------------------
@njit(**_JIT)
def _tsit5_step(t0, t1, y0, f0, th, model, K, ystage, y1, yerr, ftmp):
    """One Tsit5 step from ``(t0, y0)`` to ``t1`` with ``f0 = f(t0, y0)``: the stage
    increments ``K[i] = dt f_i`` (the dense information), ``y1``, ``yerr``; returns nothing
    (``ftmp`` ends as ``f(t1, y1)``, the next step's ``f0``)."""
    dt = t1 - t0
    for j in range(12):
        K[0, j] = f0[j] * dt
    for i in range(1, 7):
        for j in range(12):
            inc = 0.0
            for s in range(i):
                inc += _A[i, s] * K[s, j]
            ystage[j] = y0[j] + inc
        ti = t1 if _C[i] == 1.0 else t0 + _C[i] * dt
        rhs(ti, ystage, th, model, ftmp)
        for j in range(12):
            K[i, j] = ftmp[j] * dt
    for j in range(12):
        y1[j] = ystage[j]  # the last stage is at the solution (FSAL)
        e = 0.0
        for s in range(7):
            e += _B_ERR[s] * K[s, j]
        yerr[j] = e


@njit(**_JIT)
def _interpolate(tp, tn, y0, K, tq, out):
    """Tsit5's dense output on the step ``[tp, tn]`` at ``tq``."""
    t = 0.0 if tp == tn else (tq - tp) / (tn - tp)
    t2 = t ** 2
    b0 = -1.0530884977290216 * t * (t - 1.3299890189751412) * (t2 - 1.4364028541716351 * t + 0.7139816917074209)
    b1 = 0.1017 * t2 * (t2 - 2.1966568338249754 * t + 1.2949852507374631)
    b2 = 2.490627285651252793 * t2 * (t2 - 2.38535645472061657 * t + 1.57803468208092486)
    b3 = -16.54810288924490272 * (t - 1.21712927295533244) * (t - 0.61620406037800089) * t2
    b4 = 47.37952196281928122 * (t - 1.203071208372362603) * (t - 0.658047292653547382) * t2
    b5 = -34.87065786149660974 * (t - 1.2) * (t - 0.666666666666666667) * t2
    b6 = 2.5 * (t - 1) * (t - 0.6) * t2
    for j in range(12):
        out[j] = y0[j] + (b0 * K[0, j] + b1 * K[1, j] + b2 * K[2, j] + b3 * K[3, j] + b4 * K[4, j]
                          + b5 * K[5, j] + b6 * K[6, j])


@njit(**_JIT)
def _adapt(tp, tn, y0, y1, yerr, rtol, atol, t_end, t_end_floor):
    """PIDController.adapt_step_size (default coefficients) and diffeqsolve's end clipping.

    Returns ``(keep, tprev, tnext)``."""
    nan = False
    for j in range(12):
        if math.isnan(y1[j]):
            nan = True
    ss = 0.0
    for j in range(12):
        yj = y0[j] if nan else y1[j]
        e = yerr[j]
        if math.isnan(e):
            e = math.inf
        s = e / (atol + max(abs(y0[j]), abs(yj)) * rtol)
        ss += s * s
    scaled = math.sqrt(ss) / math.sqrt(12.0)
    keep = scaled < 1.0
    inv = 1.0 / scaled
    f = _SAFETY * inv ** _COEFF1
    lo, hi = (1.0, _FACTORMAX) if keep else (_FACTORMIN, _SAFETY)
    f = min(max(f, lo), hi)
    dt = (tn - tp) * f
    nt0 = tn if keep else tp
    nt1 = nt0 + dt
    nt0 = min(nt0, t_end)
    if nt1 > t_end_floor:
        nt1 = t_end if keep else nt0 + 0.5 * (t_end - nt0)
    return keep, nt0, nt1


def end_floor(t_end: float) -> float:
    """``t1`` less 100 ULP (diffeqsolve's threshold for clipping a step to the end)."""
    x = float(t_end)
    for _ in range(100):
        x = float(np.nextafter(x, -np.inf))
    return x


@njit(**_JIT)
def _status_of_states(model, ys):
    for i in range(ys.shape[0]):
        for j in range(12):
            if not math.isfinite(ys[i, j]):
                return NONFINITE_STATE
    datum = model[0][_DATUM]
    for i in range(ys.shape[0]):
        h = datum - ys[i, 11]
        if not (h >= _H_MIN and h <= _H_MAX):
            return ALTITUDE_OUT_OF_RANGE
    return SUCCESS


@njit(**_JIT)
def solve(ts, y0, th, model, rtol, atol, max_steps, t_end_floor, ys):
    """``ps.simulate(system, y0, ts, params=ModelParams(th), wind, atmosphere)``: the states at
    ``ts`` into ``ys`` ``(len(ts), 12)`` (``inf`` where never reached, as diffrax).

    Returns ``(status, num_steps, num_accepted, num_rejected)``."""
    n_ts = ts.shape[0]
    for i in range(n_ts):
        for j in range(12):
            ys[i, j] = math.inf
    t0, t_end = ts[0], ts[n_ts - 1]
    if not (mass_matrix_margin(model, th, isa_density(model[0][_DATUM] - y0[11], model[0][_TOFF])) > 0):
        for i in range(n_ts):
            ys[i, :] = y0  # frozen (ps.simulate integrates a zero vector field)
        return MASS_MATRIX_NOT_POSITIVE, 0, 0, 0
    K = np.empty((7, 12))
    y = y0.copy()
    f0 = np.empty(12)
    ystage = np.empty(12)
    y1 = np.empty(12)
    yerr = np.empty(12)
    ftmp = np.empty(12)
    rhs(t0, y, th, model, f0)
    tp = t0
    tn = min(t0 + _FIRST_STEP, t_end)
    n_steps = n_acc = 0
    j = 0
    while tp < t_end and n_steps < max_steps:
        _tsit5_step(tp, tn, y, f0, th, model, K, ystage, y1, yerr, ftmp)
        keep, ntp, ntn = _adapt(tp, tn, y, y1, yerr, rtol, atol, t_end, t_end_floor)
        n_steps += 1
        if keep:
            n_acc += 1
            while j < n_ts and ts[j] <= tn:
                _interpolate(tp, tn, y, K, ts[j], ys[j])
                j += 1
            y[:] = y1
            f0[:] = ftmp
        tp, tn = ntp, ntn
    if tp < t_end:
        return MAX_STEPS_REACHED, n_steps, n_acc, n_steps - n_acc
    return _status_of_states(model, ys), n_steps, n_acc, n_steps - n_acc


@njit(**_JIT)
def solve_batch(ts, y0s, ths, model, rtol, atol, max_steps, t_end_floor, ys, stats):
    """:func:`solve` for every row of ``y0s`` / ``ths``, one after the other (one core)."""
    for b in range(ths.shape[0]):
        s = solve(ts, y0s[b], ths[b], model, rtol, atol, max_steps, t_end_floor, ys[b])
        stats[b, 0], stats[b, 1], stats[b, 2], stats[b, 3] = s


@njit(parallel=True, **_JIT)
def solve_parallel(ts, y0, th, model, rtol, atol, max_steps, t_end_floor, ys, stats):
    """:func:`solve` as the body of a one-iteration ``prange`` (its four counts into ``stats``)."""
    for _ in prange(1):
        s = solve(ts, y0, th, model, rtol, atol, max_steps, t_end_floor, ys)
        stats[0], stats[1], stats[2], stats[3] = s


@njit(parallel=True, **_JIT)
def solve_batch_parallel(ts, y0s, ths, model, rtol, atol, max_steps, t_end_floor, ys, stats):
    """:func:`solve_batch` with the batch split over numba's threads (``prange``)."""
    for b in prange(ths.shape[0]):
        s = solve(ts, y0s[b], ths[b], model, rtol, atol, max_steps, t_end_floor, ys[b])
        stats[b, 0], stats[b, 1], stats[b, 2], stats[b, 3] = s


# --- the PEM cost as the estimation work pool computes it ------------------------------------
@njit(**_JIT)
def pem_cost(ts, y0, th, model, rtol, atol, max_steps, t_end_floor, y_meas, mask, weights, channels, thr):
    """``PEMCost(theta)`` by ``pooled_costs``: sample by sample, ``+inf`` on a failure, and
    stopped after the step at which the partial cost passes ``thr`` (``+inf``: never), as
    the pool stops a candidate that blocking will reject.

    Returns ``(cost, num_steps)``: where stopped, the partial cost (above ``thr``)."""
    n_ts = ts.shape[0]
    t0, t_end = ts[0], ts[n_ts - 1]
    datum = model[0][_DATUM]
    ok = mass_matrix_margin(model, th, isa_density(datum - y0[11], model[0][_TOFF])) > 0
    for j in range(12):
        ok = ok and math.isfinite(y0[j])
    if not ok:
        return math.inf, 0
    K = np.empty((7, 12))
    y = y0.copy()
    f0 = np.empty(12)
    ystage = np.empty(12)
    y1 = np.empty(12)
    yerr = np.empty(12)
    ftmp = np.empty(12)
    ysave = np.empty(12)
    out = np.empty(12)
    rhs(t0, y, th, model, f0)
    tp = t0
    tn = min(t0 + _FIRST_STEP, t_end)
    n_steps = 0
    j = 0
    acc = 0.0
    while j < n_ts:
        if n_steps >= max_steps:
            return math.inf, n_steps
        _tsit5_step(tp, tn, y, f0, th, model, K, ystage, y1, yerr, ftmp)
        keep, ntp, ntn = _adapt(tp, tn, y, y1, yerr, rtol, atol, t_end, t_end_floor)
        n_steps += 1
        if keep:
            while j < n_ts and ts[j] <= tn:
                _interpolate(tp, tn, y, K, ts[j], ysave)
                outputs(ysave, out)
                for c in range(channels.shape[0]):
                    mc = mask[j, c]
                    e = mc * ((y_meas[j, c] - out[channels[c]]) if mc > 0 else 0.0)
                    if not math.isfinite(e):
                        return math.inf, n_steps
                    acc += e * e * weights[c]
                h = datum - ysave[11]
                if not (h >= _H_MIN and h <= _H_MAX):
                    return math.inf, n_steps
                j += 1
            for i in range(12):
                if not math.isfinite(y1[i]):
                    return math.inf, n_steps
            y[:] = y1
            f0[:] = ftmp
        tp, tn = ntp, ntn
        if acc > thr and j < n_ts:
            return acc, n_steps
    return acc, n_steps


@njit(**_JIT)
def pem_costs(ts, y0s, ths, model, rtol, atol, max_steps, t_end_floor, y_meas, mask, weights, channels, thrs, costs,
              steps):
    """:func:`pem_cost` for every row (thresholds ``thrs``), one after the other (one core)."""
    for b in range(ths.shape[0]):
        costs[b], steps[b] = pem_cost(ts, y0s[b], ths[b], model, rtol, atol, max_steps, t_end_floor, y_meas, mask,
                                      weights, channels, thrs[b])


@njit(parallel=True, **_JIT)
def pem_costs_parallel(ts, y0s, ths, model, rtol, atol, max_steps, t_end_floor, y_meas, mask, weights, channels,
                       thrs, costs, steps):
    """:func:`pem_costs` with the batch split over numba's threads (``prange``)."""
    for b in prange(ths.shape[0]):
        costs[b], steps[b] = pem_cost(ts, y0s[b], ths[b], model, rtol, atol, max_steps, t_end_floor, y_meas, mask,
                                      weights, channels, thrs[b])


# --- conveniences ----------------------------------------------------------------------------
def simulate(system, y0, ts, theta, wind, atmosphere, rtol=1e-6, atol=1e-6, max_steps=8192):
    """The numba port of ``ps.simulate`` (Tsit5, PIDController(rtol, atol)).

    Returns ``(states (n, 12), status, num_steps, num_accepted, num_rejected)``."""
    ts = np.ascontiguousarray(np.asarray(ts, dtype=np.float64))
    ys = np.empty((ts.shape[0], 12))
    s = solve(ts, np.ascontiguousarray(np.asarray(y0, dtype=np.float64)),
              np.ascontiguousarray(np.asarray(theta, dtype=np.float64)), pack_model(system, wind, atmosphere),
              float(rtol), float(atol), int(max_steps), end_floor(ts[-1]), ys)
    return (ys, *s)


def pem_arguments(cost, theta):
    """:func:`pem_costs`' arguments up to ``channels`` for a ``PEMCost`` at physical parameter
    vectors ``theta`` ``(N, p)``: each row's theta_1..7 and initial state (``space.assemble``),
    the packed model and the cost's samples, mask, weights and channels. Append ``thrs``,
    ``costs`` and ``steps``."""
    import jax
    import jax.numpy as jnp

    from parasim_jax import OUTPUT_NAMES

    def assemble(th):
        params, y0, _ = cost.space.assemble(th, cost.fixed, cost.effects)
        return params.to_array(), y0

    ths, y0s = (np.ascontiguousarray(np.asarray(a)) for a in jax.jit(jax.vmap(assemble))(jnp.asarray(theta)))
    ts = np.ascontiguousarray(np.asarray(cost.ts))
    channels = np.array([OUTPUT_NAMES.index(c) for c in cost.channels], dtype=np.int64)
    return (ts, y0s, ths, pack_model(cost.system, cost.wind, cost.atmosphere), cost.rtol, cost.atol, cost.max_steps,
            end_floor(ts[-1]), np.ascontiguousarray(np.asarray(cost.y)), np.ascontiguousarray(np.asarray(cost.mask)),
            np.ascontiguousarray(np.asarray(cost.weights)), channels)


def threading_layer() -> str:
    """numba's threading layer in use (after a parallel function ran)."""
    try:
        return numba.threading_layer()
    except ValueError:  # no parallel function has run yet
        return "none yet"
