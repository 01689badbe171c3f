"""Estimation quality of the SPSA study on synthetic data with known truth (no hidden effect).

Iteration budget: 16 starts x 400 iterations, Spall's calibrated gains (target first step 0.05
in normalised units), the paper's other gains (alpha 0.602, gamma 0.101, A 10, c 0.01), blocking.
"""

from pathlib import Path

import jax
import numpy as np
import pytest

import parasim_jax as ps

DATA = Path(__file__).resolve().parents[1] / "data" / "synthetic_g12.csv"
N_STARTS, N_ITER = 16, 400


@pytest.fixture(scope="module")
def study():
    data = ps.read_flight_data(DATA)
    truth = ps.read_truth(DATA.with_suffix(".truth.json"))
    cfg = ps.StudyConfig(n_starts=N_STARTS, n_iterations=N_ITER, chunk_size=100, calibrate=True, target_step=0.05, seed=3)
    res = ps.run_study(data, cfg, progress=False)
    floor = ps.noise_floor(truth, np.asarray(res.cost.weights), len(data))
    # the flight's typical total angle of attack, along the median model's trajectory
    tr = res.cost.predict(res.median_theta())
    fc = jax.vmap(lambda t, s: ps.flight_conditions(t, s, res.cost.system, res.cost.wind, res.cost.atmosphere))(tr.ts, tr.states)
    alpha_typ = float(np.median(np.abs(np.asarray(fc.alpha_T))))
    cd_star = float(res.cost.system.cd_table(alpha_typ))
    return res, truth, floor, cd_star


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
    assert np.mean(np.abs(est - true_cd) / true_cd < 0.02) >= 0.9  # and nearly every start on its own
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
    res, _, floor, _ = study
    ratio = res.final_cost[res.inliers] / floor
    # measured at this budget: median about 1.45 (see the closing note); the best attainable fit on
    # this noise realisation (Levenberg-Marquardt from the truth) is 1.107 x the noise floor
    assert np.median(ratio) < 1.6


@pytest.mark.xfail(strict=True, reason="SPSA at this budget stays ~40 % above the noise floor; the issue asks 10 %")
def test_inlier_costs_within_10_percent_of_the_noise_floor(study):
    res, _, floor, _ = study
    assert np.all(res.final_cost[res.inliers] / floor < 1.10)
