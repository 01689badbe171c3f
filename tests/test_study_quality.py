"""Estimation quality of the SPSA study on synthetic data with known truth (no hidden effect).

Iteration budget: 12 starts x 600 iterations, Spall's calibrated gains (target first step 0.1 in
normalised units), stability constant A = 100, the paper's other gains (alpha 0.602, gamma 0.101,
c 0.01), blocking. ``benchmarks/study_quality.py`` measures the same with 40 starts x 1000.

Two noise floors: the expected one, ``E[H(theta_true)]`` (``ps.noise_floor``), and the realised
one, ``H(theta_true)`` on this record. This record's noise draw puts the realised floor 15 % above
the expected one, and the best fit these data allow (Levenberg-Marquardt from the truth) is 1.108 x
the expected floor; so "within 10 % of the floor" is measured against the realised floor.
"""

from pathlib import Path

import jax
import numpy as np
import pytest

import parasim_jax as ps

DATA = Path(__file__).resolve().parents[1] / "data" / "synthetic_g12.csv"
N_STARTS, N_ITER = 12, 600


@pytest.fixture(scope="module")
def study():
    data = ps.read_flight_data(DATA)
    truth = ps.read_truth(DATA.with_suffix(".truth.json"))
    cfg = ps.StudyConfig(n_starts=N_STARTS, n_iterations=N_ITER, chunk_size=200, calibrate=True, target_step=0.1,
                         A=100.0, seed=3)
    res = ps.run_study(data, cfg, progress=False)
    known = {**truth["params"], **truth["y0"]}
    realised = float(res.cost(np.array([known[n] for n in res.space.names])))
    floor = ps.noise_floor(truth, np.asarray(res.cost.weights), len(data))
    # the realised floor is this record's draw of the expected one (sd of H about 7 % here)
    assert 0.8 < realised / floor < 1.3
    # the flight's typical total angle of attack, along the median model's trajectory
    tr = res.cost.predict(res.median_theta())
    fc = jax.vmap(lambda t, s: ps.flight_conditions(t, s, res.cost.system, res.cost.wind, res.cost.atmosphere))(tr.ts, tr.states)
    alpha_typ = float(np.median(np.abs(np.asarray(fc.alpha_T))))
    cd_star = float(res.cost.system.cd_table(alpha_typ))
    return res, truth, realised, cd_star


def _cd_eff(theta, space, cd_star):
    return theta[:, space.index("cd_offset")] + theta[:, space.index("cd_scale")] * cd_star


def test_effective_drag_is_found_within_2_percent_and_its_spread_collapses(study):
    res, truth, _, cd_star = study
    inl = res.inliers
    assert inl.sum() >= N_STARTS - 2
    true_cd = truth["params"]["cd_offset"] + truth["params"]["cd_scale"] * cd_star
    est = _cd_eff(res.theta[inl], res.space, cd_star)
    # the paper's single model is built from the median estimates
    med_theta = res.median_theta()[None, :]
    assert abs(_cd_eff(med_theta, res.space, cd_star)[0] - true_cd) / true_cd < 0.02
    assert abs(np.median(est) - true_cd) / true_cd < 0.02
    # and most starts on their own (measured: 10 of 12 here, the two lagging starts at 2.4-2.5 %;
    # 90 % of 40 starts x 1000 iterations in benchmarks/study_quality.py)
    assert np.mean(np.abs(est - true_cd) / true_cd < 0.02) >= 0.75
    init = _cd_eff(res.theta0[inl], res.space, cd_star)
    assert np.std(est) <= 0.25 * np.std(init)


def test_moment_and_apparent_mass_scales_keep_their_initial_spread(study):
    """The paper's finding: C_m and the apparent masses are not identifiable from X, Y, Z and rates."""
    res = study[0]
    t1 = res.table1()
    for n in ("cm_scale", "a11_scale", "a15_scale", "a33_scale", "a55_scale"):
        ratio = t1[n]["estimate"]["std"] / t1[n]["initial"]["std"]
        assert 0.6 < ratio < 1.4, (n, ratio)
    # while the C_d parameters' spread shrinks (the offset/scale split is only weakly identified)
    assert t1["cd_scale"]["estimate"]["std"] < 0.8 * t1["cd_scale"]["initial"]["std"]


def test_inlier_costs_approach_the_noise_floor(study):
    res, _, realised, _ = study
    ratio = res.final_cost[res.inliers] / realised
    # the median start is within 10 % of the realised floor, and most starts are; some lag
    # (benchmarks/study_quality.py, 40 x 1000: median 1.058, 72 % within 10 %)
    assert np.median(ratio) < 1.10
    assert np.mean(ratio < 1.10) >= 0.5


@pytest.mark.xfail(strict=True, reason="some inlier starts lag (up to 1.8 x the realised floor) at this budget")
def test_every_inlier_within_10_percent_of_the_noise_floor(study):
    res, _, realised, _ = study
    assert np.all(res.final_cost[res.inliers] / realised < 1.10)
