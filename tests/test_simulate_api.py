"""simulate(): derivatives against finite differences, compilation, batches, bad input."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import parasim_jax as ps

from ._fd import central_fd

# Derivative checks use a fixed-step Tsit5: the discrete solution is then a smooth function of
# the parameters, so central differences of it converge to what autodiff computes (adaptive
# step selection would add step-sequence noise to the differences, not to the derivative).
TS_GRAD = jnp.array([0.0, 1.0, 2.0, 3.0])
FIXED = dict(solver=diffrax.Tsit5(), stepsize_controller=diffrax.ConstantStepSize(), dt0=0.01, max_steps=400)
GRAD_CASES = {
    "steady descent, alpha_T = 0": ([0, 0, 8.4, 0, 0, 0, 0, 0, 0, 0, 0, -1000.0], (0.0, 0.0, 0.0)),
    "released at rest, zero airspeed": ([0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, -1000.0], (0.0, 0.0, 0.0)),
    "swinging in wind": ([0.8, -0.4, 8.0, 0.05, -0.04, 0.02, 0.06, 0.1, 0.4, 5.0, -3.0, -800.0], (3.0, -1.5, 0.0)),
}
THETA_NOMINAL = np.array([0.05, 0.95, 1.1, 1.2, 0.9, 1.05, 0.8])


def _outputs_fn(system, wind, adjoint=diffrax.RecursiveCheckpointAdjoint()):
    def f(theta19):
        tr = ps.simulate(system, theta19[7:], TS_GRAD, params=ps.ModelParams.from_array(theta19[:7]), wind=wind,
                         adjoint=adjoint, **FIXED)
        return jnp.stack([tr[n] for n in ps.OUTPUT_NAMES], axis=1)[1:].ravel()
    return f


def _central_fd(f, x, rel=1e-5):
    return central_fd(f, x, rel)


# The two singular cases (alpha_T = 0, zero airspeed) are `slow`: test_dynamics.py checks the
# derivatives there for NaNs in the default suite, and the swinging flight checks every entry here.
@pytest.mark.parametrize("case", [
    pytest.param(c, marks=pytest.mark.slow) if c != "swinging in wind" else c for c in GRAD_CASES])
def test_autodiff_wrt_all_19_parameters_matches_central_differences(g12, case):
    y0, wind = GRAD_CASES[case]
    x = np.concatenate([THETA_NOMINAL, np.asarray(y0, dtype=float)])
    f = _outputs_fn(g12, ps.ConstantWind(wind))
    f_jit = jax.jit(f)
    J_rev = np.asarray(jax.jit(jax.jacrev(f))(jnp.asarray(x)))
    J_fd = _central_fd(f_jit, x)
    assert J_rev.shape == (12 * 3, 19)
    assert np.all(np.isfinite(J_rev))
    # rtol 1e-4 on every entry; entries that vanish analytically are compared absolutely at a
    # level far below the column's size (FD round-off on positions ~1e3 m is ~1e-8 / 1e-5).
    atol = 1e-7 * np.maximum(np.max(np.abs(J_fd), axis=0, keepdims=True), 1.0)
    err = np.abs(J_rev - J_fd)
    bad = err > 1e-4 * np.abs(J_fd) + atol
    assert not bad.any(), (
        f"{bad.sum()} entries differ; worst (output, param) {np.unravel_index(np.argmax(err / (np.abs(J_fd) + atol)), err.shape)}"
    )


@pytest.mark.slow  # forward mode through the solver is checked against central differences in test_gradient.py
def test_forward_mode_jacobian_matches_reverse_mode(g12):
    y0, wind = GRAD_CASES["swinging in wind"]
    x = jnp.asarray(np.concatenate([THETA_NOMINAL, y0]))
    J_fwd = jax.jit(jax.jacfwd(_outputs_fn(g12, ps.ConstantWind(wind), adjoint=diffrax.ForwardMode())))(x)
    J_rev = jax.jit(jax.jacrev(_outputs_fn(g12, ps.ConstantWind(wind))))(x)
    np.testing.assert_allclose(J_fwd, J_rev, rtol=1e-9, atol=1e-9)


@pytest.mark.slow  # the adaptive solver's reverse-mode gradient is checked against central differences on
# the PEM cost in test_gradient.py (default suite); this compares it with the fixed-step one (20 s cold)
def test_adaptive_solver_gradient_is_finite_and_close_to_fixed_step(g12):
    y0, wind = GRAD_CASES["swinging in wind"]

    def loss(theta, adaptive):
        kw = dict(rtol=1e-9, atol=1e-9) if adaptive else FIXED
        tr = ps.simulate(g12, jnp.asarray(y0), TS_GRAD, params=ps.ModelParams.from_array(theta),
                         wind=ps.ConstantWind(wind), **kw)
        return jnp.sum(tr["X"] ** 2 + tr["Zdot"] ** 2)

    g_ad = jax.grad(loss)(jnp.asarray(THETA_NOMINAL), True)
    g_fx = jax.grad(loss)(jnp.asarray(THETA_NOMINAL), False)
    assert np.all(np.isfinite(g_ad))
    np.testing.assert_allclose(g_ad, g_fx, rtol=1e-5, atol=1e-6 * float(np.max(np.abs(g_fx))))


class _TraceCounter(ps.AbstractEffect):
    """An effect that adds nothing and counts how often the vector field is traced."""

    calls: list = eqx.field(static=True)

    def force_moment(self, t, state, fc, system):
        self.calls.append(1)
        return super().force_moment(t, state, fc, system)


def test_second_call_does_not_retrace(g12):
    counter = _TraceCounter(calls=[])
    y0 = jnp.array([0, 0, 8.0, 0, 0, 0, 0, 0.05, 0, 0, 0, -1000.0])
    ts = jnp.linspace(0, 5, 11)
    ps.simulate(g12, y0, ts, effects=(counter,), params=ps.ModelParams(cd_scale=1.0))
    n_first = len(counter.calls)
    assert n_first > 0
    tr = ps.simulate(g12, y0 + 0.1, ts + 1.0, effects=(counter,), params=ps.ModelParams(cd_scale=0.9),
                     wind=ps.ConstantWind((2.0, 1.0, 0.0)))
    jax.block_until_ready(tr)
    assert len(counter.calls) == n_first

    # and the user-level pattern: a jitted wrapper is traced once for many parameter values
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def descent_rate(theta):
        return ps.simulate(g12, y0, ts, params=ps.ModelParams.from_array(theta))["Zdot"][-1]

    for k in range(3):
        descent_rate(jnp.asarray(THETA_NOMINAL) * (1 + 0.1 * k))


def test_vmapped_batch_reports_failures_per_trajectory():
    system = ps.G12()
    y0 = jnp.array([0, 0, 8.4, 0, 0, 0, 0, 0.05, 0, 0, 0, -1000.0])
    ts = jnp.linspace(0, 60, 61)
    thetas = jnp.array([
        [0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0],  # nominal: fine
        [0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0],  # no apparent mass: a fast, stiff rotation mode
        [0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
    ])
    run = jax.jit(jax.vmap(lambda th: ps.simulate(system, y0, ts, params=ps.ModelParams.from_array(th),
                                                  max_steps=120)))
    tr = run(thetas)
    status = np.asarray(tr.status)
    assert status.tolist()[0] == 0 and status.tolist()[2] == 0
    assert status[1] == 1  # MAX_STEPS_REACHED, only for that member
    assert tr.message()[1].startswith("the solver reached max_steps")
    assert np.all(np.isfinite(np.asarray(tr.states)[[0, 2]]))
    # an unphysical body inside a batch is flagged and not integrated
    thin = ps.G12(Ixx=1e5, Iyy=1e5)
    both = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), system, thin)
    tr2 = jax.vmap(lambda s: ps.simulate(s, y0, ts))(both)
    assert np.asarray(tr2.status).tolist() == [0, 5]


Y0 = [0, 0, 8.0, 0, 0, 0, 0, 0, 0, 0, 0, -1000.0]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(ts=[0.0, 2.0, 1.0]), "ts .*decreasing values 2.0 -> 1.0 at indices 1, 2"),
        (dict(ts=[0.0, 1.0, 1.0]), "duplicate"),
        (dict(ts=[[0.0, 1.0]]), "1-D"),
        (dict(y0=Y0[:11]), "shape"),
        (dict(y0=Y0[:3] + [np.nan] + Y0[4:]), "non-finite value in p=nan"),
        (dict(y0=Y0[:11] + [-30000.0]), "altitude 30000.0 m .*outside"),
        (dict(y0=Y0[:11] + [5000.0]), "altitude -5000.0 m .*outside"),
        (dict(t0=0.5), "t0 = 0.5"),
    ],
)
def test_bad_simulate_input_raises_clear_errors(g12, kwargs, match):
    args = dict(y0=Y0, ts=[0.0, 1.0, 2.0])
    args.update(kwargs)
    y0, ts = args.pop("y0"), args.pop("ts")
    with pytest.raises(ValueError, match=match):
        ps.simulate(g12, y0, ts, **args)


@pytest.mark.parametrize("field, value", [("mass", 0.0), ("mass", -5.0), ("S_ref", -1.0), ("R_p", 0.0),
                                          ("Izz", np.nan)])
def test_bad_system_raises(field, value):
    with pytest.raises(ValueError, match=f"ParachuteSystem.{field} must be finite and > 0"):
        ps.G12(**{field: value})


def test_traced_bad_values_raise_inside_jit(g12):
    y0 = jnp.asarray(Y0)

    @jax.jit
    def run(mass, y0):
        return ps.simulate(ps.G12(mass=mass), y0, jnp.array([0.0, 1.0]))["Z"]

    run(1060.0, y0)  # fine
    with pytest.raises(Exception, match="mass must be finite and > 0"):
        jax.block_until_ready(run(-1.0, y0))
    with pytest.raises(Exception, match="NaN or inf"):
        jax.block_until_ready(run(1060.0, y0.at[2].set(jnp.nan)))


def test_bad_wind_tables_raise():
    with pytest.raises(ValueError, match="TimeTableWind times.*decreasing"):
        ps.TimeTableWind.from_table([0.0, 10.0, 5.0], [[1, 0], [2, 0], [3, 0]])
    with pytest.raises(ValueError, match="AltitudeTableWind altitudes.*duplicate"):
        ps.AltitudeTableWind.from_table([0.0, 100.0, 100.0], [[1, 0], [2, 0], [3, 0]])
    with pytest.raises(ValueError, match="shape"):
        ps.TimeTableWind.from_table([0.0, 10.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="3-vector"):
        ps.ConstantWind((1.0, 2.0))


def test_altitude_wind_profile_is_used_by_altitude():
    w = ps.AltitudeTableWind.from_table([0.0, 500.0, 1000.0], [[1.0, 0.0], [3.0, 1.0], [5.0, 2.0]])
    np.testing.assert_allclose(w(0.0, jnp.array([0.0, 0.0, -500.0])), [3.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(w(99.0, jnp.array([0.0, 0.0, -1000.0])), [5.0, 2.0, 0.0], atol=1e-12)


def test_custom_effect_adds_force():
    """The extension point: a constant body-axis side force changes the trajectory as F/m."""

    class SideForce(ps.AbstractEffect):
        fy: jax.Array = eqx.field(converter=jnp.asarray, default=0.0)

        def force_moment(self, t, state, fc, system):
            return jnp.array([0.0, 1.0, 0.0]) * self.fy, jnp.zeros(3)

    off = ps.ModelParams(cd_offset=0.0, cd_scale=0.0, cm_scale=0.0, a11_scale=0.0, a15_scale=0.0,
                         a33_scale=0.0, a55_scale=0.0)
    system = ps.G12(R_DB=jnp.zeros(3), J1=0.0)  # force through B = mass centre: no rotation
    y0 = jnp.array([0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, -1000.0])
    ts = jnp.linspace(0, 4, 5)
    tr = ps.simulate(system, y0, ts, params=off, effects=(SideForce(fy=530.0),), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(tr["Y"], 0.5 * 530.0 / 1060.0 * np.asarray(ts) ** 2, atol=1e-7)
    tr0 = ps.simulate(system, y0, ts, params=off, effects=(SideForce(),), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(tr0["Y"], 0.0, atol=1e-12)  # the default means "no effect"


def test_batch_vmap_over_devices_equals_vmap(g12):
    """The device-sharded batch gives the same trajectories and statuses as plain vmap."""
    y0 = jnp.array([0, 0, 8.4, 0, 0, 0, 0, 0.05, 0, 0, 0, -1000.0])
    ts = jnp.linspace(0, 30, 31)
    thetas = jnp.asarray(np.random.default_rng(3).uniform([0.4, 0, 0.5, 0, 0, 0, 0], [1, 1.5, 2, 3, 3, 3, 3], (5, 7)))

    def one(th):
        return ps.simulate(g12, y0, ts, params=ps.ModelParams.from_array(th), max_steps=150)

    a = jax.jit(jax.vmap(one))(thetas)
    # 5 members: padded to a multiple of the devices; on a fused-loop CPU "auto" is lanes=1
    for lanes in ("auto", None, 2):
        b = jax.jit(ps.batch_vmap(one, lanes=lanes))(thetas)
        np.testing.assert_array_equal(np.asarray(a.status), np.asarray(b.status))
        np.testing.assert_array_equal(np.asarray(a.num_steps), np.asarray(b.num_steps))
        np.testing.assert_allclose(np.asarray(a.states), np.asarray(b.states), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="same leading batch size"):
        ps.batch_vmap(lambda x, y: x + y)(jnp.ones(3), jnp.ones(4))
    for bad in (0, 1.5, True, "all"):
        with pytest.raises(ValueError, match="lanes must be"):
            ps.batch_vmap(one, lanes=bad)
