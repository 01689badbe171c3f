"""The work pool that evaluates SPSA's batches of PEM costs (``estimate/_pool.py``).

The reference is ``jax.vmap`` of the cost, i.e. diffrax's ``diffeqsolve``: the pool must take
exactly its steps (same count per simulation) and give the same costs to rounding.
"""

import dataclasses
from pathlib import Path

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.estimate._pool import can_pool, default_slots, pooled_costs
from parasim_jax._simulate import MAX_STEPS_REACHED
from parasim_jax.estimate._study import study_setup

DATA = Path(__file__).resolve().parents[1] / "data" / "synthetic_g12.csv"
N = 12
SLOTS = 3


@pytest.fixture(scope="module")
def setup():
    data = ps.read_flight_data(DATA).subset(t_max=30.0)
    space, cost, _, _ = study_setup(data, ps.PAPER_CHANNELS, 1, 0)
    rng = np.random.default_rng(3)
    z = np.tile(np.asarray(space.to_normalised(space.nominal)), (N, 1))
    z[:, :7] = rng.uniform(size=(N, 7))
    z[N // 2:, :7] = rng.integers(0, 2, size=(N - N // 2, 7))  # box corners: the stiff ones
    theta = np.array(jax.vmap(space.from_normalised)(jnp.asarray(z)))
    theta[1, space.index("a11_scale")] = -50.0  # no physical body: the mass matrix is not positive
    theta = jnp.asarray(theta)
    pool = jax.jit(lambda c, th, thr: pooled_costs(c, th, thr, slots=SLOTS, return_steps=True))
    exact, status = jax.jit(jax.vmap(lambda th: cost.value_and_status(th)))(theta)
    steps = jax.jit(jax.vmap(lambda th: cost.predict(th).num_steps))(theta)
    return dict(data=data, space=space, cost=cost, theta=theta, pool=pool, exact=np.asarray(exact),
                status=np.asarray(status), steps=np.asarray(steps))


def test_the_pool_takes_diffeqsolves_steps_and_gives_its_costs(setup):
    s = setup
    y, steps = s["pool"](s["cost"], s["theta"], None)
    y, steps = np.asarray(y), np.asarray(steps)
    assert np.isinf(s["exact"][1]) and s["status"][1] != 0  # the invalid body fails in diffrax too
    assert np.array_equal(np.isinf(y), np.isinf(s["exact"]))
    ok = np.isfinite(s["exact"])
    assert ok.sum() == N - 1
    np.testing.assert_array_equal(steps[ok], s["steps"][ok])
    np.testing.assert_allclose(y[ok], s["exact"][ok], rtol=1e-10)


def test_a_threshold_stops_only_the_simulations_above_it(setup):
    s = setup
    exact = s["exact"]
    ok = np.flatnonzero(np.isfinite(exact))
    thr = np.full(N, np.inf)
    low, high, nan = ok[:4], ok[4:7], ok[7:9]
    thr[low] = 0.5 * exact[low]      # above the threshold: stopped early, any value above it
    thr[high] = 2.0 * exact[high]    # below: the exact cost
    thr[nan] = np.nan                # NaN: the exact cost
    y, steps = s["pool"](s["cost"], s["theta"], jnp.asarray(thr))
    y, steps = np.asarray(y), np.asarray(steps)
    assert np.all(y[low] > thr[low])
    assert np.all(steps[low] < s["steps"][low])
    keep = np.concatenate([high, nan, ok[9:]])
    np.testing.assert_allclose(y[keep], exact[keep], rtol=1e-10)
    np.testing.assert_array_equal(steps[keep], s["steps"][keep])


def test_failures_and_batch_shapes(setup):
    s = setup
    # a step budget the stiff points exceed: +inf exactly where diffrax reports MAX_STEPS_REACHED
    short = dataclasses.replace(s["cost"], max_steps=150)
    status = np.asarray(jax.vmap(lambda th: short.predict(th).status)(s["theta"]))
    y, _ = s["pool"](short, s["theta"], None)
    assert 0 < np.sum(status == MAX_STEPS_REACHED) < N
    np.testing.assert_array_equal(np.isinf(np.asarray(y)), status != 0)
    # one simulation, more slots than simulations, an empty batch
    one = pooled_costs(s["cost"], s["theta"][:1], slots=4)
    np.testing.assert_allclose(np.asarray(one), s["exact"][:1], rtol=1e-10)
    assert pooled_costs(s["cost"], s["theta"][:0]).shape == (0,)
    assert [default_slots(n, "cpu", fused=False) for n in (1, 2, 10, 20, 40, 400)] == [1, 2, 2, 4, 8, 8]
    assert [default_slots(n, "cpu", fused=True) for n in (1, 2, 10, 40, 400)] == [1, 2, 2, 2, 2]
    assert default_slots(40, "cpu") == 2  # parasim_jax's import switches the fused loops on
    assert default_slots(40, "gpu") == 40


def test_evaluate_batch_pools_or_falls_back_to_vmap(setup):
    s = setup
    z = jax.vmap(s["space"].to_normalised)(s["theta"][2:6])
    exact = s["exact"][2:6]
    assert can_pool(s["cost"])
    np.testing.assert_allclose(np.asarray(jax.jit(lambda zz: s["cost"].normalised.evaluate_batch(zz))(z)), exact, rtol=1e-10)
    # pool_slots=0, an output effect (needs the whole trajectory), a clipping controller: vmap
    plain = dataclasses.replace(s["cost"], pool_slots=0)
    lagged = ps.make_pem_cost(s["data"], s["space"], effects={"lag": ps.MeasurementLag()})
    clipped = ps.make_pem_cost(s["data"], s["space"], stepsize_controller=diffrax.PIDController(
        rtol=1e-6, atol=1e-6, step_ts=jnp.asarray(s["data"].t)))
    implicit = dataclasses.replace(s["cost"], solver=diffrax.Kvaerno3())  # (not run: only can_pool)
    assert not can_pool(lagged) and not can_pool(clipped) and not can_pool(implicit)
    for c in (plain, lagged):
        np.testing.assert_allclose(np.asarray(c.normalised.evaluate_batch(z)), np.asarray(jax.vmap(c.normalised)(z)),
                                   rtol=1e-12)
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="pool_slots"):
            ps.make_pem_cost(s["data"], s["space"], pool_slots=bad)


class _TwoCalls(eqx.Module):
    """A pooled cost without ``pools``: SPSA then calls its pool twice an iteration."""

    inner: object

    def __call__(self, z):
        return self.inner(z)

    def evaluate_batch(self, z, threshold=None):
        return self.inner.evaluate_batch(z, threshold)


def test_one_pool_call_an_iteration_gives_the_two_calls_numbers(setup):
    """SPSA's perturbed points and blocked candidates through one pool call (two passes of a
    loop) are the numbers of two separate calls."""
    s = setup
    space, cost = s["space"], s["cost"]
    assert cost.normalised.pools and not hasattr(_TwoCalls(cost.normalised), "pools")
    z0 = jnp.asarray(np.asarray(jax.vmap(space.to_normalised)(s["theta"][np.array([2, 3, 4, 8])])))
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    kw = dict(lower=jnp.zeros(len(space)), upper=jnp.ones(len(space)), spsa=ps.SPSA(ps.GainSchedule(a=0.02), num_iterations=4),
              chunk_size=4, progress=False)
    one = ps.multistart(cost.normalised, z0, keys, **kw)
    two = ps.multistart(_TwoCalls(cost.normalised), z0, keys, **kw)
    blocked = np.asarray(one.history.blocked)
    assert 0 < blocked.sum() < blocked[:, 1:].size  # both branches of the blocking test are taken
    np.testing.assert_array_equal(blocked, np.asarray(two.history.blocked))
    np.testing.assert_allclose(np.asarray(one.history.z), np.asarray(two.history.z), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(one.history.cost), np.asarray(two.history.cost), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(one.history.cost_plus), np.asarray(two.history.cost_plus), rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(one.n_evaluations), np.asarray(two.n_evaluations))


@pytest.mark.slow  # the study (test_study.py, test_study_cli.py) runs SPSA through the pool in the default suite
def test_spsa_with_the_pool_follows_the_vmapped_cost(setup):
    """The blocking evaluation stops rejected candidates early: the iterates are unchanged."""
    s = setup
    space, cost = s["space"], s["cost"]
    z0 = jnp.asarray(np.asarray(jax.vmap(space.to_normalised)(s["theta"][2:5])))
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    spsa = ps.SPSA(num_iterations=6)  # the paper's gains: most steps are blocked
    kw = dict(lower=jnp.zeros(len(space)), upper=jnp.ones(len(space)), spsa=spsa, chunk_size=6, progress=False)
    pooled = ps.multistart(cost.normalised, z0, keys, **kw)
    plain = ps.multistart(lambda z: cost.normalised(z), z0, keys, **kw)  # no evaluate_batch: vmap
    assert int(np.sum(np.asarray(pooled.n_blocked))) > 0
    np.testing.assert_array_equal(np.asarray(pooled.history.blocked), np.asarray(plain.history.blocked))
    np.testing.assert_allclose(np.asarray(pooled.history.z), np.asarray(plain.history.z), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(pooled.history.cost), np.asarray(plain.history.cost), rtol=1e-9)
