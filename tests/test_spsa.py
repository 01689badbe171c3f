"""Tests of the generic constrained SPSA optimiser (parasim_jax.estimate._spsa).

Fixed seeds, x64, explicit tolerances. The peer check runs noisyopt's independent
implementation (``minimizeSPSA``, v0.2.3) on Spall's skewed-quartic loss with identical gains
and compares the distributions of final losses over 100 seeds.
"""

import numpy as np
import pytest
import scipy.stats

import parasim_jax  # noqa: F401  (float64)
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr

from parasim_jax.estimate import SPSA, GainSchedule, minimize, multistart
from parasim_jax.estimate._spsa import _coordinate_curvature, _water_filled_scale

from ._interrupt import interrupt_on_calls

P = 10
B_NP = np.triu(np.ones((P, P))) / P
B = jnp.asarray(B_NP)


def skewed_quartic(theta):
    """Spall's skewed quartic: t'B'Bt + 0.1 sum((Bt)^3) + 0.01 sum((Bt)^4), B = triu(ones)/p."""
    bt = B @ theta
    return bt @ bt + 0.1 * jnp.sum(bt**3) + 0.01 * jnp.sum(bt**4)


def skewed_quartic_np(theta):
    bt = B_NP @ theta
    return bt @ bt + 0.1 * np.sum(bt**3) + 0.01 * np.sum(bt**4)


# Separable quadratic with its minimum (2, -2, 0.5, 0) partly outside the box [-1, 1]^4.
Q_DIAG = jnp.array([1.0, 2.0, 0.5, 1.5])
Q_OPT = jnp.array([2.0, -2.0, 0.5, 0.0])
BOX_LO, BOX_HI = -1.0, 1.0


def box_quadratic(theta):
    # NaN outside the box: any evaluation at an infeasible point would show up as a
    # non-finite cost (n_nonfinite > 0).
    inside = jnp.all((theta >= BOX_LO) & (theta <= BOX_HI))
    return jnp.where(inside, 0.5 * jnp.sum(Q_DIAG * (theta - Q_OPT) ** 2), jnp.nan)


def test_skewed_quartic_initial_value():
    assert float(skewed_quartic(jnp.ones(P))) == pytest.approx(4.177833, abs=1e-9)
    assert skewed_quartic_np(np.ones(P)) == pytest.approx(4.177833, abs=1e-9)


def test_gain_sequences_match_formulas():
    g = GainSchedule()
    assert (float(g.a), float(g.c), float(g.A), float(g.alpha), float(g.gamma)) == (1.0, 0.01, 10.0, 0.602, 0.101)
    g = GainSchedule(a=0.3, c=0.2, A=5.0, alpha=0.7, gamma=0.15)
    k = np.arange(1, 31)
    np.testing.assert_allclose(g.step_size(k), 0.3 / (5.0 + k) ** 0.7, rtol=1e-15)
    np.testing.assert_allclose(g.perturbation_size(k), 0.2 / k**0.15, rtol=1e-15)
    # ... and the run uses them with k = 1, 2, ...
    res = minimize(skewed_quartic, jnp.ones(P), jr.key(0), spsa=SPSA(gains=g, num_iterations=30), progress=False)
    np.testing.assert_allclose(res.history.a_k[1:], 0.3 / (5.0 + k) ** 0.7, rtol=1e-15)
    np.testing.assert_allclose(res.history.c_k[1:], 0.2 / k**0.15, rtol=1e-15)
    assert np.isnan(res.history.a_k[0]) and np.isnan(res.history.c_k[0])


def _random_quadratic(seed, p):
    """``h(t) = t'Qt / 2 + b't`` with a random positive definite ``Q``, a random point and the
    exact gradient there: ``(h, theta, grad)``."""
    rng = np.random.default_rng(seed)
    m = rng.normal(size=(p, p))
    Q = jnp.asarray(m @ m.T + p * np.eye(p))
    b = jnp.asarray(rng.normal(size=p))
    theta = jnp.asarray(rng.normal(size=p))
    return (lambda t: 0.5 * t @ Q @ t + b @ t), theta, np.asarray(Q @ theta + b)


def test_gradient_estimate_unbiased_on_quadratic():
    # For a quadratic the two-sided SP estimate is g_i = (g . Delta) / Delta_i exactly, so
    # E[g_hat] = g and Var(g_hat_i) = sum_{j != i} g_j^2 (Bernoulli +-1).
    h, theta, true = _random_quadratic(1, 5)
    n = 20000
    spsa = SPSA()
    inf = jnp.full(5, jnp.inf)
    g, _ = jax.jit(jax.vmap(lambda k: spsa.gradient_estimate(h, theta, k, 0.05, -inf, inf)))(jr.split(jr.key(2), n))
    sigma = np.sqrt((np.sum(true**2) - true**2) / n)
    err = np.asarray(g.mean(axis=0)) - true
    assert np.all(np.abs(err) < 4.5 * sigma), (err, sigma)


@pytest.mark.parametrize("q", [1, 3])
def test_gradient_averaging_steps_along_the_mean_of_q_estimates(q):
    # One unbounded iteration without blocking: theta_1 = theta_0 - a_1 mean_j g_j, where g_j is
    # the two-sided estimate of Delta_j; q = 1 draws Delta from the iteration's key itself (the
    # paper's algorithm), q > 1 one Delta per key split from it.
    gains = GainSchedule(a=0.2, c=0.05, A=3.0)
    spsa = SPSA(gains=gains, blocking=False, gradient_averages=q)
    theta0 = jnp.linspace(-0.4, 0.7, P)
    state = spsa.init(skewed_quartic, theta0, jr.key(31))
    new, row = jax.jit(lambda s: spsa.step(skewed_quartic, s))(state)
    _, sub = jr.split(state.key)
    deltas = [jr.rademacher(sub, (P,), dtype=theta0.dtype)] if q == 1 else \
        [jr.rademacher(k, (P,), dtype=theta0.dtype) for k in jr.split(sub, q)]
    assert len({tuple(np.asarray(d)) for d in deltas}) == q  # each estimate has its own Delta
    c1, a1 = gains.perturbation_size(1), gains.step_size(1)
    ghat = [(skewed_quartic_np(theta0 + c1 * d) - skewed_quartic_np(theta0 - c1 * d)) / (2 * c1) / np.asarray(d)
            for d in deltas]
    np.testing.assert_allclose(new.z, np.asarray(theta0) - a1 * np.mean(ghat, axis=0), rtol=0, atol=1e-12)
    assert int(new.n_evaluations) == 1 + 2 * q
    # the history's y+ / y- are those of the first Delta
    np.testing.assert_allclose(row.cost_plus, skewed_quartic_np(theta0 + c1 * deltas[0]), rtol=1e-13)
    np.testing.assert_allclose(row.cost_minus, skewed_quartic_np(theta0 - c1 * deltas[0]), rtol=1e-13)


def test_gradient_averaging_divides_the_estimate_variance_by_q():
    # On a quadratic every estimate is g_i + sum_{j != i} g_j Delta_j / Delta_i exactly, so the
    # mean of q independent ones is unbiased with variance sum_{j != i} g_j^2 / q. Recovered from
    # one step, g_hat = (theta_0 - theta_1) / a_1, over many keys.
    h, theta0, true = _random_quadratic(5, 6)
    var1 = np.sum(true**2) - true**2
    gains = GainSchedule(a=0.01, c=0.05, A=0.0)
    a1 = float(gains.step_size(1))
    n = 8000
    for q in (1, 4):
        spsa = SPSA(gains=gains, blocking=False, gradient_averages=q)
        step = jax.jit(jax.vmap(lambda k: spsa.step(h, spsa.init(h, theta0, k))[0].z))
        g = (np.asarray(theta0) - np.asarray(step(jr.split(jr.key(40 + q), n)))) / a1
        np.testing.assert_array_less(np.abs(g.mean(axis=0) - true), 4.5 * np.sqrt(var1 / q / n))
        # sample variance of n draws: relative standard error about sqrt(2 / n) = 1.6 % (kurtosis aside)
        np.testing.assert_allclose(g.var(axis=0), var1 / q, rtol=0.08)


@pytest.mark.parametrize("blocking", [True, False])
def test_iterates_stay_in_box_and_reach_projected_optimum(blocking):
    spsa = SPSA(gains=GainSchedule(a=0.5, c=0.1, A=10.0), num_iterations=400, blocking=blocking)
    theta0s = jnp.array([[0.0, 0.0, 0.0, 0.0], [-1.0, 1.0, -0.9, 0.9], [0.9, -0.9, 1.0, -1.0]])
    res = multistart(box_quadratic, theta0s, jr.split(jr.key(3), 3), BOX_LO, BOX_HI, spsa=spsa,
                     chunk_size=100, progress=False)
    th = np.asarray(res.history.z)
    assert th.min() >= BOX_LO and th.max() <= BOX_HI
    assert np.all(np.asarray(res.n_nonfinite) == 0)  # perturbed points were projected too
    projected = np.broadcast_to(np.clip(np.asarray(Q_OPT), BOX_LO, BOX_HI), res.z.shape)
    if blocking:
        np.testing.assert_allclose(res.z, projected, atol=2e-2)
    else:
        # At a constrained optimum the gradient of the active components (here -1 and 2) does
        # not vanish, so their SP cross terms g_j Delta_j / Delta_i keep adding O(a_k) noise to
        # the free components: the plain projected iteration gets there, but slowly.
        np.testing.assert_allclose(res.z[:, :2], projected[:, :2], atol=2e-2)
        np.testing.assert_allclose(res.z, projected, atol=0.35)


def test_block_tolerance_bounds_each_accepted_increase():
    # gains that overshoot on the quartic (151 of 800 steps blocked without a tolerance): with
    # one, some steps that raise the cost are accepted, none by more than the tolerance, and
    # fewer steps are blocked
    tol = 0.1
    spsa0 = SPSA(gains=GainSchedule(a=10.0, c=0.1, A=1.0), num_iterations=100)
    spsa = eqx.tree_at(lambda s: s.blocking.tolerance, spsa0, jnp.asarray(tol))
    keys = jr.split(jr.key(4), 8)
    res = multistart(skewed_quartic, jnp.ones((8, P)), keys, spsa=spsa, progress=False)
    res0 = multistart(skewed_quartic, jnp.ones((8, P)), keys, spsa=spsa0, progress=False)
    d = np.diff(np.asarray(res.history.cost), axis=1)
    assert np.all(d <= tol) and np.any(d > 0)
    assert int(np.sum(res.n_blocked)) < int(np.sum(res0.n_blocked))


def test_study_config_passes_and_checks_the_block_tolerance():
    from parasim_jax.estimate import StudyConfig

    assert float(StudyConfig(block_tolerance=0.02).spsa().blocking.tolerance) == 0.02
    assert float(StudyConfig().spsa().blocking.tolerance) == 0.0
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="block_tolerance"):
            StudyConfig(block_tolerance=bad)


def test_blocking_never_increases_cost():
    # a = 10 with A = 1 overshoots on the quartic, so many steps get blocked (151 of 800).
    spsa = SPSA(gains=GainSchedule(a=10.0, c=0.1, A=1.0), num_iterations=100)
    res = multistart(skewed_quartic, jnp.ones((8, P)), jr.split(jr.key(4), 8), spsa=spsa, progress=False)
    c = np.asarray(res.history.cost)
    assert np.all(np.diff(c, axis=1) <= 0.0)
    np.testing.assert_allclose(c, jax.vmap(jax.vmap(skewed_quartic))(res.history.z), rtol=1e-13, atol=0)
    assert np.all(np.asarray(res.history.blocked).sum(axis=1) == np.asarray(res.n_blocked))
    assert int(np.sum(res.n_blocked)) > 100
    # A blocked row keeps the previous iterate.
    blocked = np.asarray(res.history.blocked)
    np.testing.assert_array_equal(th := np.asarray(res.history.z)[:, 1:][blocked[:, 1:]],
                                  np.asarray(res.history.z)[:, :-1][blocked[:, 1:]])
    assert th.size > 0


@pytest.mark.parametrize("bad", [jnp.inf, jnp.nan])
@pytest.mark.parametrize("blocking", [True, False])
def test_nonfinite_cost_never_reaches_theta(bad, blocking):
    def cost(t):  # undefined (inf/NaN) for t_0 > 0.3
        return jnp.where(t[0] > 0.3, bad, jnp.sum((t - 1.0) ** 2))

    spsa = SPSA(gains=GainSchedule(a=0.2, c=0.1, A=5.0), num_iterations=60, blocking=blocking)
    res = multistart(cost, jnp.full((4, 3), 0.25), jr.split(jr.key(5), 4), -2.0, 2.0, spsa=spsa, progress=False)
    assert np.all(np.isfinite(res.history.z))
    assert np.all(np.isfinite(res.z))
    assert np.all(np.asarray(res.n_nonfinite) > 0)
    np.testing.assert_array_equal(np.asarray(res.history.nonfinite).sum(axis=1), res.n_nonfinite)
    nf = np.asarray(res.history.nonfinite)[:, 1:]
    th = np.asarray(res.history.z)
    np.testing.assert_array_equal(th[:, 1:][nf], th[:, :-1][nf])  # zero step
    if blocking:
        assert np.all(np.asarray(res.history.z)[..., 0] <= 0.3)
        assert np.all(np.isfinite(res.history.cost))


def _counting(cost):
    """Wrap ``cost`` so that every evaluation (also inside vmap) increments a host counter."""
    calls = [0]

    def host(y):
        calls[0] += 1
        return y

    def wrapped(t):
        y = cost(t)
        return jax.pure_callback(host, jax.ShapeDtypeStruct((), y.dtype), y, vmap_method="sequential")

    return wrapped, calls


@pytest.mark.parametrize(
    "kwargs, expected",
    [
        (dict(blocking=True), 1 + 3 * 20),
        pytest.param(dict(blocking=False), 1 + 2 * 20 + 1, marks=pytest.mark.slow),  # + the final evaluation
        (dict(blocking=True, calibrate=True, n_calibration=4), 1 + 8 + 3 * 20),
        pytest.param(dict(blocking=True, averaging="tail", n_average=5), 1 + 3 * 20 + 1,
                     marks=pytest.mark.slow),  # + H(theta_average)
        (dict(blocking=True, gradient_averages=3), 1 + 7 * 20),  # 2 q perturbed points + the candidate
        pytest.param(dict(blocking=False, gradient_averages=2), 1 + 4 * 20 + 1, marks=pytest.mark.slow),
        # + 2 p curvature points before iterations 1, 9 and 17 (and only then: the branch is a cond)
        (dict(blocking=True, rescale_every=8), 1 + 3 * 20 + 3 * 2 * P),
    ],
)
def test_evaluation_count(kwargs, expected):
    cost, calls = _counting(skewed_quartic)
    spsa = SPSA(gains=GainSchedule(a=0.1, c=0.1, A=1.0), num_iterations=20, **kwargs)
    res = minimize(cost, jnp.ones(P), jr.key(6), spsa=spsa, chunk_size=7, progress=False)
    assert int(res.n_evaluations) == expected
    assert calls[0] == expected


def test_state_level_count_without_blocking():
    spsa = SPSA(blocking=False)
    state = spsa.init(skewed_quartic, jnp.ones(P), jr.key(7))
    state, hist = eqx.filter_jit(spsa.run_chunk)(skewed_quartic, state, 30)
    assert int(state.n_evaluations) == 1 + 2 * 30
    assert np.all(np.isnan(hist.cost)) and np.all(~np.asarray(hist.blocked))


def test_chunks_equal_one_run():
    spsa = SPSA(gains=GainSchedule(a=0.3, c=0.1, A=5.0), num_iterations=100, averaging="tail")
    run = eqx.filter_jit(spsa.run_chunk)
    s0 = spsa.init(skewed_quartic, jnp.ones(P), jr.key(8), -0.5, 1.5)
    s_one, h_one = run(skewed_quartic, s0, 100)
    s, hs = s0, []
    for _ in range(4):
        s, h = run(skewed_quartic, s, 25)
        hs.append(h)
    h_four = jax.tree.map(lambda *x: jnp.concatenate(x), *hs)
    for a, b in zip(jax.tree.leaves((s_one, h_one)), jax.tree.leaves((s, h_four))):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jr.key_data(a), jr.key_data(b)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-13)
    # minimize with different chunk sizes (7 leaves a remainder of 2)
    r = [minimize(skewed_quartic, jnp.ones(P), jr.key(8), -0.5, 1.5, spsa=spsa, chunk_size=n, progress=False)
         for n in (100, 25, 7)]
    for other in r[1:]:
        np.testing.assert_allclose(other.history.z, r[0].history.z, rtol=0, atol=1e-13)
        np.testing.assert_allclose(other.z_average, r[0].z_average, rtol=0, atol=1e-13)
    np.testing.assert_allclose(r[0].history.z[1:], h_one.z, rtol=0, atol=1e-13)
    # tail average = mean of the last n_average iterates
    np.testing.assert_allclose(r[0].z_average, r[0].history.z[-10:].mean(axis=0), rtol=0, atol=1e-13)


def test_no_recompilation_between_chunks_and_calls():
    traces = [0]

    def cost(t):
        traces[0] += 1  # Python side effect: runs only while tracing
        return skewed_quartic(t)

    spsa = SPSA(gains=GainSchedule(a=0.1, c=0.1, A=1.0), num_iterations=100)
    minimize(cost, jnp.ones(P), jr.key(9), spsa=spsa, chunk_size=25, progress=False)
    first = traces[0]
    minimize(cost, 0.5 * jnp.ones(P), jr.key(10), spsa=spsa, chunk_size=25, progress=False)
    assert traces[0] == first
    # one chunk length = one trace of the chunk body: 100 iterations cost no more traces than 25
    traces[0] = 0
    spsa25 = SPSA(gains=GainSchedule(a=0.2, c=0.1, A=1.0), num_iterations=25)
    spsa100 = SPSA(gains=GainSchedule(a=0.2, c=0.1, A=1.0), num_iterations=100)

    def cost2(t):
        traces[0] += 1
        return skewed_quartic(t)

    minimize(cost2, jnp.ones(P), jr.key(9), spsa=spsa25, chunk_size=25, progress=False)
    n25 = traces[0]

    def cost3(t):
        traces[0] += 1
        return skewed_quartic(t)

    traces[0] = 0
    minimize(cost3, jnp.ones(P), jr.key(9), spsa=spsa100, chunk_size=25, progress=False)
    assert traces[0] == n25


def test_calibration_sets_first_step():
    # Linear cost H = theta_0: every SP gradient element has magnitude |Delta_0 / Delta_i| = 1,
    # so a = target * (A + 1)^alpha exactly.
    spsa = SPSA(gains=GainSchedule(A=10.0), calibrate=True, n_calibration=7, target_step=0.03)
    state = spsa.init(lambda t: t[0], jnp.zeros(4), jr.key(11))
    assert float(state.gains.a) == pytest.approx(0.03 * 11.0**0.602, rel=1e-14)
    assert int(state.n_evaluations) == 1 + 14
    # zero gradient: keep the given a
    state = spsa.init(lambda t: 0.0 * t[0], jnp.zeros(4), jr.key(11))
    assert float(state.gains.a) == 1.0


def test_structural_errors():
    with pytest.raises(ValueError):
        SPSA(averaging="polyak")
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="gradient_averages"):
            SPSA(gradient_averages=bad)
    for bad in (0, -2, 2.5, True):
        with pytest.raises(ValueError, match="rescale_every"):
            SPSA(rescale_every=bad)
    for name in ("rescale_rho", "rescale_max", "rescale_step"):
        for bad in (0.0, -1.0, np.inf, np.nan, True):
            with pytest.raises(ValueError, match=name):
                SPSA(rescale_every=5, **{name: bad})
    with pytest.raises(ValueError, match="needs blocking"):
        SPSA(rescale_every=5, blocking=False)
    with pytest.raises(ValueError):
        SPSA().init(skewed_quartic, jnp.ones((2, P)), jr.key(0))
    with pytest.raises(ValueError):
        SPSA().init(lambda t: t, jnp.ones(P), jr.key(0))
    with pytest.raises(ValueError):
        minimize(skewed_quartic, jnp.ones(P), jr.key(0), chunk_size=0, progress=False)


# one configuration in the default suite; gradient averaging and curvature rescaling are `slow`
@pytest.mark.parametrize("kwargs", [dict(gradient_averages=1), pytest.param(dict(gradient_averages=2), marks=pytest.mark.slow),
                                    pytest.param(dict(rescale_every=7), marks=pytest.mark.slow)])
def test_alone_equals_batch(kwargs):
    spsa = SPSA(gains=GainSchedule(a=0.5, c=0.1, A=2.0), num_iterations=60, calibrate=True,
                averaging="tail", n_average=8, target_step=0.1, **kwargs)
    rng = np.random.default_rng(12)
    theta0s = jnp.asarray(rng.uniform(-0.5, 1.5, size=(5, P)))
    keys = jr.split(jr.key(12), 5)
    # With the curvature scaling the compiled loops of 5 starts and of 1 round differently in the
    # last bits from the refresh before iteration 36 on (the first difference: 1.6e-12 in one y+),
    # and the iteration carries that forward (at most 3e-10 absolute by iteration 60, on values of
    # order 1); the blocking decisions and the evaluation counts stay exactly the same.
    tol = 1e-9 if "rescale_every" in kwargs else 1e-12
    batch = multistart(skewed_quartic, theta0s, keys, -0.5, 1.5, spsa=spsa, chunk_size=20, progress=False)
    assert batch.history.z.shape == (5, 61, P)
    for i in range(5):
        alone = minimize(skewed_quartic, theta0s[i], keys[i], -0.5, 1.5, spsa=spsa, chunk_size=20, progress=False)
        for a, b in zip(jax.tree.leaves(eqx.filter(alone, eqx.is_inexact_array)),
                        jax.tree.leaves(eqx.filter(jax.tree.map(lambda x: x[i], batch), eqx.is_inexact_array))):
            np.testing.assert_allclose(a, b, rtol=0, atol=tol, equal_nan=True)
        assert int(alone.n_blocked) == int(batch.n_blocked[i])
        assert int(alone.n_evaluations) == int(batch.n_evaluations[i])


# ---- peer check against noisyopt.minimizeSPSA -----------------------------------------------

# noisyopt 0.2.3: a_k = a / (k + 1 + 0.01 niter)^alpha, c_k = c / (k + 1)^gamma for k = 0..niter-1,
# i.e. ours with A = 0.01 niter and k = 1..niter. No blocking, no bounds (noisyopt's bounded
# branch divides by the projected distance xplus - xminus, ours by 2 c_k).
PEER_NITER = 100
PEER_GAINS = dict(a=0.1, c=0.1, alpha=0.602, gamma=0.101)  # final losses spread over ~0.1-0.8


def peer_losses(n_seeds, niter=PEER_NITER, gains=PEER_GAINS):
    """Final skewed-quartic losses of noisyopt (numpy seeds 0..n-1) and of our multistart."""
    noisyopt = pytest.importorskip("noisyopt")
    theirs = []
    for seed in range(n_seeds):
        np.random.seed(seed)  # noisyopt draws Delta from numpy's global RNG
        r = noisyopt.minimizeSPSA(skewed_quartic_np, np.ones(P), niter=niter, paired=False, **gains)
        theirs.append(skewed_quartic_np(r.x))
    spsa = SPSA(gains=GainSchedule(A=0.01 * niter, **gains), num_iterations=niter, blocking=False)
    res = multistart(skewed_quartic, jnp.ones((n_seeds, P)), jr.split(jr.key(2024), n_seeds), spsa=spsa,
                     chunk_size=niter, progress=False)
    return np.asarray(theirs), np.asarray(res.cost)


def bootstrap_quantile_diff_ci(x, y, qs=(0.25, 0.5, 0.75), n_boot=4000, level=0.99, seed=0):
    rng = np.random.default_rng(seed)
    bx = np.quantile(rng.choice(x, (n_boot, x.size)), qs, axis=1)
    by = np.quantile(rng.choice(y, (n_boot, y.size)), qs, axis=1)
    d = bx - by
    lo, hi = np.quantile(d, [(1 - level) / 2, (1 + level) / 2], axis=1)
    return lo, hi


def test_peer_noisyopt_skewed_quartic():
    theirs, ours = peer_losses(100)
    assert np.all(np.isfinite(theirs)) and np.all(np.isfinite(ours))
    assert np.quantile(ours, 0.1) > 0.05 and np.quantile(ours, 0.9) < 2.0  # non-trivial, not ~0
    lo, hi = bootstrap_quantile_diff_ci(theirs, ours)
    assert np.all(lo <= 0.0) and np.all(hi >= 0.0), (lo, hi)
    ks = scipy.stats.ks_2samp(theirs, ours)
    assert ks.pvalue > 0.01, ks


@pytest.mark.parametrize("calibrate", [False, True])
def test_init_rejects_a_non_scalar_cost_and_counts_the_calibration(calibrate):
    with pytest.raises(ValueError, match="cost must return a scalar"):
        SPSA(calibrate=calibrate).init(lambda th: 2.0 * th, jnp.ones(3), jr.PRNGKey(0))
    # H(theta0) is evaluated once, inside the calibration batch when calibrating
    s = SPSA(calibrate=calibrate, n_calibration=4).init(lambda th: jnp.sum(th**2), jnp.ones(3), jr.PRNGKey(0))
    assert float(s.cost) == pytest.approx(3.0, rel=1e-15)
    assert int(s.n_evaluations) == (1 + 2 * 4 if calibrate else 1)


# ---- Ctrl-C between chunks ------------------------------------------------------------------


@pytest.mark.parametrize("batched", [pytest.param(False, marks=pytest.mark.slow), True])
def test_interrupt_keeps_the_finished_chunks(monkeypatch, batched):
    import parasim_jax as ps
    from parasim_jax.estimate import _spsa

    def spsa_for(n):
        return SPSA(gains=GainSchedule(a=0.3, c=0.1, A=5.0), num_iterations=n, averaging="tail", n_average=10)

    theta0s, keys = jnp.ones((2, P)), jr.split(jr.key(21), 2)

    def run(s):
        if batched:
            return multistart(skewed_quartic, theta0s, keys, -0.5, 1.5, spsa=s, chunk_size=10, progress=False)
        return minimize(skewed_quartic, theta0s[0], keys[0], -0.5, 1.5, spsa=s, chunk_size=10, progress=False)

    expected = run(spsa_for(30))  # what 30 iterations give
    interrupt_on_calls(monkeypatch, _spsa, "_chunk_batch" if batched else "_chunk", {4})
    with pytest.raises(ps.Interrupted, match="after 30 of 50 iterations") as stop:
        run(spsa_for(50))
    assert isinstance(stop.value, KeyboardInterrupt)  # a script that does not catch it still stops
    assert (stop.value.completed, stop.value.requested) == (30, 50)
    got = stop.value.result
    assert got.history.z.shape[-2] == 31  # the initial row + 30 iterations, none of the dropped chunk
    for name in ("z", "cost", "best_z", "best_cost", "history", "n_evaluations", "n_blocked"):
        for a, b in zip(jax.tree.leaves(getattr(got, name)), jax.tree.leaves(getattr(expected, name))):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-13, equal_nan=True, err_msg=name)
    # stopped before the averaging window (iterations 41..50): the average falls back to the iterate
    np.testing.assert_array_equal(got.z_average, got.z)


class _BatchedQuartic(eqx.Module):
    """The skewed quartic with an ``evaluate_batch`` that, like the parachute cost's work pool,
    may return any value above the threshold for a point whose cost exceeds it."""

    def __call__(self, theta):
        return skewed_quartic(theta)

    def evaluate_batch(self, points, threshold=None):
        y = jax.vmap(skewed_quartic)(points)
        if threshold is None:
            return y
        # a threshold comes only with the blocking evaluation: one per start, and H(theta_k) + tol
        return jnp.where(y > threshold, threshold + 1e6, y)


@pytest.mark.parametrize("batched", [False, True])
def test_evaluate_batch_is_used_with_the_blocking_threshold(batched):
    spsa = SPSA(gains=GainSchedule(a=10.0, c=0.1, A=2.0), num_iterations=30, block_tolerance=0.01)
    rng = np.random.default_rng(5)
    theta0s = jnp.asarray(rng.uniform(-0.5, 1.5, size=(4, P)))
    keys = jr.split(jr.key(5), 4)
    runs = []
    for cost in (_BatchedQuartic(), skewed_quartic):
        if batched:
            runs.append(multistart(cost, theta0s, keys, -0.5, 1.5, spsa=spsa, chunk_size=10, progress=False))
        else:
            runs.append(minimize(cost, theta0s[0], keys[0], -0.5, 1.5, spsa=spsa, chunk_size=10, progress=False))
    withb, plain = runs
    assert 0 < int(np.sum(np.asarray(plain.n_blocked))) < 30 * (4 if batched else 1)  # both outcomes occur
    for a, b in zip(jax.tree.leaves(eqx.filter(withb, eqx.is_inexact_array)),
                    jax.tree.leaves(eqx.filter(plain, eqx.is_inexact_array))):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, equal_nan=True)


# ---- diagonal curvature scaling (rescale_every) ----------------------------------------------

def test_water_filled_scale_shrinks_only_the_stiffest_coordinates_to_one_level():
    rng = np.random.default_rng(3)
    for _ in range(50):
        d = rng.lognormal(0.0, 3.0, size=12)
        budget = float(rng.uniform(0.05, 1.2) * d.sum())
        s = np.asarray(_water_filled_scale(jnp.asarray(d), budget))
        if d.sum() <= budget:
            np.testing.assert_array_equal(s, 1.0)
            continue
        np.testing.assert_allclose(np.sum(s**2 * d), budget, rtol=1e-12)
        shrunk = s < 1
        level = s[shrunk] ** 2 * d[shrunk]
        np.testing.assert_allclose(level, level[0], rtol=1e-12)  # one level tau ...
        assert np.all(d[~shrunk] <= level[0] * (1 + 1e-12))  # ... above every untouched curvature
        assert d[shrunk].min() >= d[~shrunk].max(initial=0.0)
    np.testing.assert_array_equal(_water_filled_scale(jnp.zeros(4), 1.0), 1.0)


def _capped_levels_by_bisection(d, budget, s_max):
    """``s_i**2 d_i = min(tau, s_max**2 d_i)`` with their sum = budget, tau by bisection (numpy)."""
    u = s_max**2 * d
    if u.sum() <= budget:
        return np.full_like(d, s_max)
    lo, hi = 0.0, u.max()
    for _ in range(200):
        tau = 0.5 * (lo + hi)
        lo, hi = (tau, hi) if np.minimum(tau, u).sum() < budget else (lo, tau)
    return np.sqrt(np.minimum(0.5 * (lo + hi), u) / d)


def test_capped_water_filling_equalises_the_scaled_curvatures_up_to_the_cap():
    rng = np.random.default_rng(4)
    for _ in range(50):
        d = rng.lognormal(0.0, 3.0, size=12)
        s_max = float(rng.uniform(1.0, 20.0))
        budget = float(rng.uniform(0.02, 1.5) * s_max**2 * d.sum())
        s = np.asarray(_water_filled_scale(jnp.asarray(d), budget, s_max))
        np.testing.assert_allclose(s, _capped_levels_by_bisection(d, budget, s_max), rtol=1e-9)
        assert np.all(s <= s_max * (1 + 1e-12))
    d = np.array([4.0, 0.0, 1.0])  # a coordinate without a measured curvature keeps scale 1
    np.testing.assert_allclose(_water_filled_scale(jnp.asarray(d), 1e6, 3.0), [3.0, 1.0, 3.0])


def test_coordinate_curvature_is_the_hessian_diagonal_of_a_quadratic_and_zero_at_a_bound():
    m = np.random.default_rng(5).normal(size=(6, 6))
    a = jnp.asarray(m @ m.T)  # the Hessian

    def cost(t):
        return 0.5 * t @ a @ t + 0.3 * t[0]

    theta = jnp.array([0.2, 0.5, 0.5, 0.5, 0.5, 1.0])  # the last coordinate on the upper bound
    h = 0.01 * jnp.eye(6)
    points = jnp.clip(jnp.concatenate([theta + h, theta - h]), 0.0, 1.0)
    d = np.asarray(_coordinate_curvature(theta, points, jax.vmap(cost)(points), cost(theta)))
    np.testing.assert_allclose(d[:5], np.diag(np.asarray(a))[:5], rtol=1e-9)
    assert d[5] == 0.0


def _stiff_quadratic(theta):
    """Separable quadratic in [0, 1]^6 with one coordinate 10^4 times stiffer than the rest."""
    w = jnp.array([1e4, 1.0, 2.0, 0.5, 1.0, 3.0])
    return 0.5 * jnp.sum(w * (theta - 0.3) ** 2)


def test_rescaling_frees_a_start_that_one_stiff_coordinate_blocks():
    """With a gain suited to the soft coordinates every plain SPSA step overshoots along the
    stiff one and is blocked; the curvature scaling shrinks that coordinate to the budget
    rho / a_k and the start converges."""
    gains = GainSchedule(a=0.5, c=0.01, A=10.0)
    theta0 = jnp.full(6, 0.9)
    plain = minimize(_stiff_quadratic, theta0, jr.key(1), 0.0, 1.0,
                     spsa=SPSA(gains=gains, num_iterations=200), chunk_size=100, progress=False)
    scaled = minimize(_stiff_quadratic, theta0, jr.key(1), 0.0, 1.0,
                      spsa=SPSA(gains=gains, num_iterations=200, rescale_every=50), chunk_size=100, progress=False)
    assert int(plain.n_blocked) >= 190
    assert int(scaled.n_blocked) <= 20 and float(scaled.cost) < 1e-3 * float(plain.cost)
    # the last refresh (before iteration 151): the stiff coordinate shrinks, the soft ones grow
    # (default cap 10), all to the levels that put sum s^2 D at rho / a_k
    s = np.asarray(scaled.state.scale)
    w = np.array([1e4, 1.0, 2.0, 0.5, 1.0, 3.0])
    budget = 1.0 / float(gains.step_size(151.0))
    assert s[0] < 1 and np.all(s[1:] > 1)
    np.testing.assert_allclose(np.sum(s**2 * w), budget, rtol=1e-6)
    np.testing.assert_allclose(s, _capped_levels_by_bisection(w, budget, 10.0), rtol=1e-6)


def test_the_old_theta_names_still_read_with_a_deprecation_warning():
    # the normalised iterate is z everywhere (theta means physical values); the old names remain
    g = GainSchedule(a=0.1, c=0.1, A=5.0)
    res = minimize(skewed_quartic, jnp.ones(P), jr.key(0), spsa=SPSA(gains=g, num_iterations=3), progress=False)
    for obj, old, new in ((res, "theta", "z"), (res, "best_theta", "best_z"), (res.history, "theta", "z"),
                          (res.state, "theta", "z")):
        with pytest.warns(DeprecationWarning, match=rf"{type(obj).__name__}\.{old} is deprecated"):
            value = getattr(obj, old)
        np.testing.assert_array_equal(np.asarray(value), np.asarray(getattr(obj, new)))
    with pytest.warns(DeprecationWarning, match="theta_average"):
        assert res.theta_average is None and res.z_average is None  # no averaging
    spsa = SPSA(gains=g, num_iterations=3)
    with pytest.warns(DeprecationWarning, match=r"SPSA.init\(theta0=...\) is deprecated"):
        old = spsa.init(skewed_quartic, theta0=jnp.ones(P), key=jr.key(1))
    new = spsa.init(skewed_quartic, jnp.ones(P), jr.key(1))
    np.testing.assert_array_equal(np.asarray(old.z), np.asarray(new.z))
    with pytest.raises(TypeError, match="got the start twice"):
        spsa.init(skewed_quartic, jnp.ones(P), jr.key(1), theta0=jnp.ones(P))
    with pytest.raises(TypeError, match="'key'"):
        spsa.init(skewed_quartic, jnp.ones(P))


def _chunk_compiles(records):
    """The threads in which ``_chunk_batch`` was compiled, from JAX's compile log."""
    return [r.threadName for r in records if "Compiling jit(_chunk_batch)" in r.getMessage()]


@pytest.mark.parametrize("n_starts", [6, 7])  # 7: padded to the device count, so no precompile on 2+ devices
def test_first_chunk_compiled_in_the_background_gives_the_same_run(n_starts, caplog, monkeypatch):
    """multistart compiles its first chunk in a background thread while the starts are
    initialised; the first chunk then runs that program (no second compile on the main
    thread) and the run is the one without it, bit for bit. The cost's shapes (p = 5 and
    these start counts) are this test's own, so the program is compiled here."""
    import logging

    import parasim_jax.estimate._spsa as spsa_mod

    def cost(t):
        return jnp.sum((t - 0.3) ** 2 * jnp.arange(1.0, 6.0)) + 0.1 * jnp.sin(7.0 * t[0])

    spsa = SPSA(gains=GainSchedule(a=0.1, c=0.05, A=5.0), num_iterations=7, blocking=True)
    keys = jr.split(jr.key(11), n_starts)
    z0 = jnp.linspace(0.1, 0.9, n_starts * 5).reshape(n_starts, 5)
    caplog.set_level(logging.WARNING, logger="jax._src.interpreters.pxla")
    # the global setting, not the jax.log_compiles() context: that one is the calling thread's
    was = jax.config.jax_log_compiles
    jax.config.update("jax_log_compiles", True)
    try:
        res = multistart(cost, z0, keys, 0.0, 1.0, spsa=spsa, chunk_size=3, progress=False)
    finally:
        jax.config.update("jax_log_compiles", was)
    threads = _chunk_compiles(caplog.records)
    background = len(jax.local_devices()) == 1 or n_starts % len(jax.local_devices()) == 0
    # chunks of 3, 3 and 1 iterations: two programs, the first of them compiled in the background
    assert threads == (["parasim_jax-compile", "MainThread"] if background else ["MainThread", "MainThread"])
    monkeypatch.setattr(spsa_mod, "PRECOMPILE_CHUNK", False)
    ref = multistart(cost, z0, keys, 0.0, 1.0, spsa=spsa, chunk_size=3, progress=False)
    as_np = lambda a: np.asarray(jr.key_data(a) if jnp.issubdtype(a.dtype, jax.dtypes.prng_key) else a)  # noqa: E731
    for a, b in zip(jax.tree.leaves(res), jax.tree.leaves(ref)):
        np.testing.assert_array_equal(as_np(a), as_np(b))
