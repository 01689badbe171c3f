"""The numba reference of benchmarks/numba_reference.py (``benchmarks/_numba_reference.py``) takes
the same steps as ``ps.simulate`` and agrees with it to rounding, on a short descent.

The benchmark states its speed targets as ratios against this port, so the port must be the
same computation: the same vector field, the same Tsit5 steps accepted and rejected, the same
dense output at the sample times.
"""

import sys
from pathlib import Path

import pytest

numba = pytest.importorskip("numba")

# benchmark tooling, not the library: numba compiles for about 20 s on a fresh clone
pytestmark = pytest.mark.slow

import diffrax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import parasim_jax as ps  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import _numba_reference as nr  # noqa: E402

T_END = 15.0
Y0 = np.array([0.5, -0.3, 8.0, 0.0, 0.02, 0.01, 0.03, 0.05, 0.0, 0.0, 0.0, -1000.0])
# the nominal factors and a point of the paper's box with large apparent masses (a stiffer ODE)
THETAS = [np.array([0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]), np.array([0.7, 1.2, 1.8, 2.5, 0.5, 2.8, 2.9])]


def _wind():
    t = np.linspace(0.0, 120.0, 13)
    return ps.TimeTableWind.from_table(t, np.stack([3.0 + np.sin(2 * np.pi * t / 120.0), 1.5 * np.cos(2 * np.pi * t / 90.0),
                                                    0.2 * np.sin(2 * np.pi * t / 60.0)], axis=1))


@pytest.mark.parametrize("k", range(len(THETAS)))
def test_numba_port_takes_the_steps_of_simulate(k):
    system, wind, atm = ps.G12(), _wind(), ps.ISA()
    ts = np.linspace(0.0, T_END, 151)
    theta = THETAS[k]
    ys, status, n_steps, n_acc, n_rej = nr.simulate(system, Y0, ts, theta, wind, atm)
    params = ps.ModelParams.from_array(jnp.asarray(theta))
    tr = ps.simulate(system, jnp.asarray(Y0), jnp.asarray(ts), params=params, wind=wind, atmosphere=atm)
    ref = np.asarray(tr.states)
    assert status == int(tr.status) == 0
    assert n_steps == int(tr.num_steps)
    # accepted and rejected separately: diffeqsolve's own statistics, as ps.simulate calls it
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, args: ps.vector_field(t, y, system, params, wind, atm)), diffrax.Tsit5(),
        t0=ts[0], t1=ts[-1], dt0=None, y0=jnp.asarray(Y0), saveat=diffrax.SaveAt(ts=jnp.asarray(ts)),
        stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-6), max_steps=8192,
    )
    assert (n_acc, n_rej) == (int(sol.stats["num_accepted_steps"]), int(sol.stats["num_rejected_steps"]))
    if k == 0:
        assert n_rej > 0  # the controller's rejection branch is exercised (the steps grow 10x from 0.01 s)
    scale = np.maximum(np.abs(ref).max(axis=0), 1e-3)  # per state; angles and rates near 0 by their own size
    rel = np.abs(ys - ref).max(axis=0) / scale
    assert rel.max() < 1e-9, dict(zip(ps.STATE_NAMES, rel))


def test_numba_pem_cost_stops_where_the_pool_stops():
    """The port's PEM cost with thresholds (benchmarks/study_reference.py replays the study's
    candidates with them) stops after the same step as the work pool, above the threshold,
    and gives the exact cost under it."""
    import jax

    from parasim_jax.estimate._pool import pooled_costs
    from parasim_jax.estimate._study import study_setup

    data = ps.read_flight_data(Path(__file__).resolve().parents[1] / "data" / "synthetic_g12.csv").subset(t_max=20.0)
    space, cost, _, _ = study_setup(data, ps.PAPER_CHANNELS, 1, 0)
    rng = np.random.default_rng(5)
    z = np.tile(np.asarray(space.to_normalised(space.nominal)), (6, 1))
    z[:, :7] = rng.uniform(size=(6, 7))
    theta = jax.vmap(space.from_normalised)(jnp.asarray(z))
    exact = np.asarray(pooled_costs(cost, theta))
    thr = np.array([np.inf, 0.5 * exact[1], 0.9 * exact[2], 2.0 * exact[3], -np.inf, 0.1 * exact[5]])
    y_pool, s_pool = (np.asarray(a) for a in pooled_costs(cost, theta, jnp.asarray(thr), slots=2, return_steps=True))

    costs, steps = np.empty(6), np.empty(6, dtype=np.int64)
    nr.pem_costs(*nr.pem_arguments(cost, theta), thr, costs, steps)
    np.testing.assert_array_equal(steps, s_pool)
    stopped = thr < exact
    assert stopped.tolist() == [False, True, True, False, True, True]
    assert np.all(costs[stopped] > thr[stopped]) and np.all(costs[stopped] < exact[stopped])
    assert steps[4] == 1  # -inf: one step
    np.testing.assert_allclose(costs, y_pool, rtol=1e-10)
