"""SPSA's option objects (Blocking, TailAveraging, GainCalibration, CurvatureScaling): the old
flat keywords build the same SPSA, bad options are refused with the field's name, and the study
and the command line build them in one place."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import parasim_jax as ps  # noqa: F401  (x64)
from parasim_jax.estimate import (SPSA, Blocking, CurvatureScaling, GainCalibration, GainSchedule, StudyConfig,
                                  TailAveraging, minimize, multistart)
from parasim_jax.estimate._spsa import FLAT_OPTIONS, spsa_options


def same(a, b) -> bool:
    """Equal pytrees: the same structure (static fields included) and equal leaves."""
    return jax.tree.structure(a) == jax.tree.structure(b) and bool(eqx.tree_equal(a, b))


G = GainSchedule(a=0.3, c=0.1, A=5.0)

OLD_AND_NEW = [
    (dict(), dict(blocking=Blocking(0.0))),
    (dict(blocking=False), dict(blocking=None)),
    (dict(blocking=True, block_tolerance=0.01), dict(blocking=Blocking(tolerance=0.01))),
    (dict(averaging="tail"), dict(averaging=TailAveraging())),
    (dict(averaging="tail", n_average=7), dict(averaging=TailAveraging(n=7))),
    (dict(calibrate=True), dict(calibration=GainCalibration())),
    (dict(calibrate=True, n_calibration=5, target_step=0.07), dict(calibration=GainCalibration(n=5, target_step=0.07))),
    (dict(rescale_every=4), dict(scaling=CurvatureScaling(4))),
    (dict(rescale_every=4, rescale_rho=0.5, rescale_max=3, rescale_step=0.02),
     dict(scaling=CurvatureScaling(every=4, rho=0.5, max=3.0, step=0.02))),
    # settings of a family that is off are ignored, as they always were
    (dict(n_average=3, n_calibration=4, target_step=0.2, rescale_rho=2.0), dict()),
    (dict(block_tolerance=0.01, averaging="tail", n_average=5, calibrate=True, n_calibration=3, target_step=0.05,
          gradient_averages=2, rescale_every=5, rescale_rho=1.5, rescale_max=2.0),
     dict(blocking=Blocking(0.01), averaging=TailAveraging(5), calibration=GainCalibration(3, 0.05),
          gradient_averages=2, scaling=CurvatureScaling(5, rho=1.5, max=2.0))),
]


@pytest.mark.parametrize("old,new", OLD_AND_NEW)
def test_old_keywords_build_the_same_spsa(old, new):
    a = SPSA(gains=G, num_iterations=12, **old)
    b = SPSA(gains=G, num_iterations=12, **new)
    assert same(a, b)
    assert same(dataclasses.replace(a, num_iterations=3), SPSA(gains=G, num_iterations=3, **new))


def test_defaults_are_the_papers_algorithm():
    spsa = SPSA()
    assert same(spsa.blocking, Blocking()) and float(spsa.blocking.tolerance) == 0.0
    assert (spsa.averaging, spsa.calibration, spsa.scaling, spsa.gradient_averages) == (None, None, None, 1)
    assert (TailAveraging().n, GainCalibration().n, float(GainCalibration().target_step)) == (10, 10, 0.05)
    s = CurvatureScaling(50)
    assert (s.every, s.rho, s.max, s.step) == (50, 1.0, 10.0, 0.01)
    # numpy scalars become the plain numbers they stand for (static fields hash the same)
    assert same(CurvatureScaling(np.int64(5), np.float64(0.5)), CurvatureScaling(5, 0.5))
    assert SPSA(gradient_averages=np.int64(2)).gradient_averages == 2
    assert type(SPSA(gradient_averages=np.int64(2)).gradient_averages) is int


def test_the_option_objects_run_as_the_old_keywords():
    """minimize/multistart with each family on: the two spellings give the same numbers, bit for bit."""
    def cost(t):
        return jnp.sum((t - 0.3) ** 2 * jnp.arange(1.0, 5.0)) + 0.1 * jnp.sum(t**3)

    theta0s = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (2, 4)))
    keys = jr.split(jr.key(1), 2)
    old, new = OLD_AND_NEW[-1]
    a = multistart(cost, theta0s, keys, -1.0, 1.0, spsa=SPSA(gains=G, num_iterations=11, **old), chunk_size=5,
                   progress=False)
    b = multistart(cost, theta0s, keys, -1.0, 1.0, spsa=SPSA(gains=G, num_iterations=11, **new), chunk_size=5,
                   progress=False)
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)  # NaN where an iteration evaluated nothing
    assert jax.tree.structure(a) == jax.tree.structure(b) and len(la) == len(lb)
    for u, v in zip(la, lb):
        u, v = (jr.key_data(w) if jnp.issubdtype(w.dtype, jax.dtypes.prng_key) else w for w in (u, v))
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    assert int(a.n_evaluations[0]) > 1 + 6 + 5 * 11  # calibration, 2 q + 1 per iteration, scaling
    c = minimize(cost, theta0s[0], keys[0], -1.0, 1.0, spsa=SPSA(gains=G, num_iterations=11, **new), chunk_size=5,
                 progress=False)
    np.testing.assert_array_equal(np.asarray(c.z), np.asarray(a.z[0]))


def test_the_tolerances_are_array_leaves():
    """Blocking.tolerance and GainCalibration.target_step are traced (like the gains), so another
    value reuses the compiled program, and a traced value may build the option."""
    spsa = SPSA(calibration=GainCalibration(target_step=0.1), blocking=Blocking(0.2))
    leaves = jax.tree.leaves(spsa)
    assert any(x is spsa.blocking.tolerance for x in leaves)
    assert any(x is spsa.calibration.target_step for x in leaves)
    doubled = eqx.filter_jit(lambda tol: Blocking(tol).tolerance * 2)(jnp.asarray(0.25))
    assert float(doubled) == 0.5


@pytest.mark.parametrize("build,words", [
    (lambda: Blocking(-1.0), "Blocking.tolerance (block_tolerance) must be a finite number >= 0"),
    (lambda: Blocking(float("nan")), "block_tolerance"),
    (lambda: Blocking(float("inf")), "block_tolerance"),
    (lambda: Blocking(jnp.ones(2)), "block_tolerance"),
    (lambda: Blocking(True), "block_tolerance"),
    (lambda: TailAveraging(0), "TailAveraging.n (n_average) must be an int >= 1"),
    (lambda: TailAveraging(2.5), "n_average"),
    (lambda: GainCalibration(n=0), "GainCalibration.n (n_calibration) must be an int >= 1"),
    (lambda: GainCalibration(target_step=0.0), "GainCalibration.target_step (target_step) must be a finite number > 0"),
    (lambda: GainCalibration(target_step=-0.1), "target_step"),
    (lambda: CurvatureScaling(0), "CurvatureScaling.every (rescale_every) must be an int >= 1"),
    (lambda: CurvatureScaling(True), "rescale_every"),
    (lambda: CurvatureScaling(5, rho=0.0), "CurvatureScaling.rho (rescale_rho) must be a finite number > 0"),
    (lambda: CurvatureScaling(5, max=0.5), "CurvatureScaling.max (rescale_max) must be a finite number >= 1"),
    (lambda: CurvatureScaling(5, step=np.inf), "CurvatureScaling.step (rescale_step)"),
    (lambda: SPSA(blocking=None, scaling=CurvatureScaling(5)), "needs blocking"),
    (lambda: SPSA(blocking=False, rescale_every=5), "needs blocking"),
    (lambda: SPSA(averaging=TailAveraging), "averaging must be None or a TailAveraging"),
    (lambda: SPSA(scaling=50), "scaling must be None or a CurvatureScaling"),
    (lambda: SPSA(blocking="yes"), "SPSA blocking must be None or a Blocking (or True/False, the old spelling)"),
    (lambda: StudyConfig(blocking="yes"), "blocking must be True or False"),
    (lambda: SPSA(averaging="polyak"), "averaging must be None, 'tail' or a TailAveraging"),
    (lambda: SPSA(blocking=Blocking(0.1), block_tolerance=0.2), "give blocking= or the old keyword"),
    (lambda: SPSA(calibration=GainCalibration(), target_step=0.2), "give calibration= or the old keyword"),
    (lambda: SPSA(calibration=GainCalibration(), calibrate=True), "not both"),
    (lambda: SPSA(scaling=CurvatureScaling(5), rescale_rho=2.0), "give scaling="),
    (lambda: SPSA(averaging=TailAveraging(), n_average=3), "give averaging="),
    (lambda: SPSA(num_iterations=-1), "num_iterations"),
    # a setting of a family that is off is still checked
    (lambda: SPSA(rescale_rho=0.0), "rescale_rho"),
    (lambda: SPSA(n_calibration=0), "n_calibration"),
])
def test_bad_options_are_refused_with_their_name(build, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        build()


def test_an_unknown_keyword_is_a_type_error():
    with pytest.raises(TypeError, match="rescale_evry"):
        SPSA(rescale_evry=5)
    with pytest.raises(TypeError, match="unknown SPSA option"):
        spsa_options(tolerance=0.1)


def test_flat_options_defaults_are_the_option_objects_defaults():
    opts = spsa_options(blocking=True, averaging="tail", calibrate=True, rescale_every=7)
    assert same(opts["blocking"], Blocking()) and same(opts["averaging"], TailAveraging())
    assert same(opts["calibration"], GainCalibration()) and same(opts["scaling"], CurvatureScaling(7))
    off = spsa_options(blocking=False)
    assert list(off) == ["blocking", "averaging", "calibration", "scaling"] and set(off.values()) == {None}
    assert set(FLAT_OPTIONS) == {"blocking", "block_tolerance", "averaging", "n_average", "calibrate", "n_calibration",
                                 "target_step", "rescale_every", "rescale_rho", "rescale_max", "rescale_step"}


def test_study_config_builds_the_options_in_one_place():
    rec = StudyConfig.recommended(n_iterations=7)
    assert same(rec.spsa(), SPSA(gains=GainSchedule(A=100.0), num_iterations=7,
                                 calibration=GainCalibration(target_step=0.1)))
    assert same(StudyConfig.paper().spsa(), SPSA())
    cfg = StudyConfig(block_tolerance=0.01, averaging="tail", blocking=True, gradient_averages=2, rescale_every=25,
                      rescale_rho=0.5, rescale_max=np.float64(4.0))
    assert same(cfg.spsa(), SPSA(blocking=Blocking(0.01), averaging=TailAveraging(), gradient_averages=2,
                                 scaling=CurvatureScaling(25, rho=0.5, max=4.0)))
    assert cfg.spsa_options()["scaling"].max == 4.0
    # the fields a user sets (and the checkpoint fingerprint lists) are the flat ones, unchanged
    names = [f.name for f in dataclasses.fields(StudyConfig)]
    assert names == ["n_starts", "n_iterations", "seed", "a", "c", "A", "alpha", "gamma", "blocking",
                     "block_tolerance", "calibrate", "target_step", "averaging", "channels", "chunk_size",
                     "outlier_factor", "polish_iterations", "pool_slots", "gradient_averages", "rescale_every",
                     "rescale_rho", "rescale_max"]
    with pytest.raises(ValueError, match="block_tolerance"):
        StudyConfig(blocking=False, block_tolerance=-1.0)


def test_compare_config_builds_the_studys_spsa():
    from parasim_jax.estimate import CompareConfig

    cc = CompareConfig(spsa_iterations=9, spsa_target_step=0.08)
    assert same(cc.spsa("spsa-paper"), SPSA(num_iterations=9))
    assert same(cc.spsa("spsa-calibrated"), SPSA(num_iterations=9, calibration=GainCalibration(target_step=0.08)))
