"""The multistart SPSA study on the parachute cost: determinism, outliers, Table 1, quality."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.estimate._study import initial_guesses

DATA = Path(__file__).resolve().parents[1] / "data" / "synthetic_g12.csv"


@pytest.fixture(scope="module")
def short_data():
    return ps.read_flight_data(DATA).subset(t_max=20.0)


def test_outlier_rule_flags_stuck_and_failed_starts_only():
    costs = np.array([5.1, 5.3, 6.0, 7.2, 5.8, 6.6, 5.5, 60.0, np.inf, 80.0])
    mask, rule = ps.find_outliers(costs)
    assert mask.tolist() == [False] * 7 + [True, True, True]
    assert "median" in rule
    same = np.full(10, 3.0) + 1e-9 * np.arange(10)  # all starts agree: nothing is an outlier
    assert not ps.find_outliers(same)[0].any()
    # a start only 50 % worse is never an outlier, however tight the others are
    tight = np.array([1.0, 1.0 + 1e-6, 1.0 - 1e-6, 1.5])
    assert not ps.find_outliers(tight)[0].any()



def test_fig9_threshold_is_the_outlier_rule():
    """One rule: the report's dashed line (outlier_threshold) is find_outliers' threshold."""
    from parasim_jax.estimate import _study
    from parasim_jax.report import _study_report

    assert _study_report.outlier_threshold is _study.outlier_threshold
    rng = np.random.default_rng(3)
    for k in range(300):
        c = 10 ** rng.normal(0.0, rng.uniform(0.01, 2.0), rng.integers(1, 40))
        c[rng.random(c.size) < 0.1] = np.nan
        for factor in (1.0, 3.0):
            mask, rule = ps.find_outliers(c, factor)
            thr = _study.outlier_threshold(c, factor)
            ok = np.isfinite(c) & (c > 0)
            if not ok.any():
                assert thr is None and mask.all()
                continue
            assert f"(cost > {thr:.6g})" in rule
            far = ok & ~np.isclose(c, thr, rtol=1e-12)  # either side within rounding of the line
            assert np.array_equal(mask[far], c[far] > thr) and mask[~ok].all()
    assert _study.outlier_threshold([np.nan, 0.0, -1.0], 3.0) is None

def test_initial_guesses_draw_only_the_model_factors(short_data):
    sp = ps.paper_parameters({c: float(short_data.channels[c][0]) for c in ps.PAPER_CHANNELS})
    z = initial_guesses(sp, 200, jax.random.PRNGKey(1))
    assert np.all((z[:, :7] >= 0) & (z[:, :7] <= 1))
    assert np.std(z[:, :7], axis=0).min() > 0.25  # uniform on [0, 1]: std 0.289
    np.testing.assert_allclose(z[:, 7:], np.tile(np.asarray(sp.to_normalised(sp.nominal))[7:], (200, 1)))


@pytest.mark.slow  # test_spsa.py::test_alone_equals_batch checks the batch independence in the default suite
def test_a_start_gives_the_same_result_alone_or_in_the_batch(short_data):
    cfg = ps.StudyConfig(n_starts=3, n_iterations=4, chunk_size=2, calibrate=True, seed=7)
    res = ps.run_study(short_data, cfg, progress=False)
    key_init, key_runs = jax.random.split(jax.random.PRNGKey(cfg.seed))
    keys = jax.random.split(key_runs, cfg.n_starts)
    i = 1
    alone = ps.minimize(res.cost.normalised, jnp.asarray(res.z0[i]), keys[i], jnp.zeros(19), jnp.ones(19),
                        spsa=cfg.spsa(), chunk_size=2, progress=False)
    np.testing.assert_allclose(np.asarray(alone.z), np.asarray(res.spsa.z[i]), rtol=0, atol=1e-9)
    assert float(alone.cost) == pytest.approx(float(res.final_cost[i]), rel=1e-9)
    # bookkeeping of the study result
    assert res.theta.shape == (3, 19) and res.final_cost.shape == (3,)
    assert res.n_evaluations == int(np.sum(np.asarray(res.spsa.n_evaluations)))
    assert np.all(res.final_cost <= res.initial_cost + 1e-12)  # blocking never accepts a worse step
    t1 = res.table1()
    assert list(t1) == list(ps.estimate.MODEL_PARAMETER_NAMES)
    assert set(t1["cd_offset"]["initial"]) == {"mean", "median", "std"}
    assert ps.estimate.PAPER_TABLE1["cd_offset"][1] == (0.6249, 0.6743, 0.0893)


def test_polish_checks_its_arguments():
    with pytest.raises(ValueError, match="max_iterations must be an int >= 1"):
        ps.polish_study(object(), 0)
    with pytest.raises(ValueError, match="needs a StudyResult"):
        ps.polish_study(object(), 5)
    for bad in (-1, 2.5):
        with pytest.raises(ValueError, match="polish_iterations"):
            ps.StudyConfig(polish_iterations=bad)
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="pool_slots"):
            ps.StudyConfig(pool_slots=bad)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="gradient_averages"):
            ps.StudyConfig(gradient_averages=bad)
    assert ps.StudyConfig().spsa().gradient_averages == 1  # the paper's algorithm
    assert ps.StudyConfig(gradient_averages=3).spsa().gradient_averages == 3
    for bad in (dict(rescale_every=0), dict(rescale_every=2.5), dict(rescale_every=5, rescale_rho=0.0)):
        with pytest.raises(ValueError, match="rescale"):
            ps.StudyConfig(**bad)
    with pytest.raises(ValueError, match="needs blocking"):
        ps.StudyConfig(rescale_every=5, blocking=False)
    assert ps.StudyConfig().spsa().scaling is None  # the paper's algorithm
    spsa = ps.StudyConfig(rescale_every=25, rescale_rho=0.5).spsa()
    assert (spsa.scaling.every, spsa.scaling.rho, spsa.scaling.max) == (25, 0.5, 10.0)
