"""Estimation quality of the SPSA study on synthetic data with known truth (no hidden effect).

Iteration budget: 12 starts x 600 iterations, Spall's calibrated gains (target first step 0.1 in
normalised units), stability constant A = 100, the paper's other gains (alpha 0.602, gamma 0.101,
c 0.01), blocking. ``benchmarks/study_quality.py`` measures the same with 40 starts x 1000.

Two noise floors: the expected one, ``E[H(theta_true)]`` (``ps.noise_floor``), and the realised
one, ``H(theta_true)`` on this record. This record's noise draw puts the realised floor 15 % above
the expected one, so against the expected floor the true parameters themselves would miss the
target (fits get below them only by absorbing noise); "within 10 % of the floor" is therefore
measured against the realised floor.

SPSA alone leaves a few starts behind (the strict xfail below); the same starts refined by
Levenberg-Marquardt (``ps.polish_study``, exact Jacobians) all reach the target.
"""

import json
from pathlib import Path

import jax
import numpy as np
import pytest

pytestmark = pytest.mark.slow  # 12 starts x 600 SPSA iterations and the polish

import parasim_jax as ps  # noqa: E402  (after the marker, as the file reads)

DATA = Path(__file__).resolve().parents[1] / "data" / "synthetic_g12.csv"
N_STARTS, N_ITER = 12, 600
POLISH_ITER = 100  # Levenberg-Marquardt iterations at most (measured: 18-100, median 43)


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


@pytest.mark.xfail(strict=True, reason="SPSA alone leaves some inlier starts lagging (here 1.33 and 2.05 x the "
                   "realised floor) along the cost's ill-conditioned directions at this budget")
def test_every_inlier_within_10_percent_of_the_noise_floor(study):
    res, _, realised, _ = study
    assert np.all(res.final_cost[res.inliers] / realised < 1.10)


@pytest.fixture(scope="module")
def polished(study):
    """The same study's starts, each refined by Levenberg-Marquardt (``ps.polish_study``)."""
    return ps.polish_study(study[0], POLISH_ITER, progress=False)


def test_the_polish_starts_where_spsa_ended_and_only_goes_down(study, polished):
    res = study[0]
    np.testing.assert_array_equal(polished.spsa_final_cost, res.final_cost)
    start = np.asarray(polished.polish.history.cost)[:, 0]
    # its first point is SPSA's end point, moved at most POLISH_MARGIN inside the box
    np.testing.assert_allclose(start, res.final_cost, rtol=1e-3)
    assert np.all(polished.final_cost <= start)
    assert polished.config.polish_iterations == POLISH_ITER and polished.polish_s > 0
    assert polished.wall_s == pytest.approx(res.wall_s + polished.polish_s)


def test_after_the_polish_every_inlier_is_within_10_percent_and_its_drag_within_2_percent(study, polished):
    """The lagging starts were not in other minima: Levenberg-Marquardt from SPSA's end points
    brings every inlier within 10 % of the realised floor (measured: max 1.057 of 12)."""
    _, truth, realised, cd_star = study
    inl = polished.inliers
    assert inl.sum() >= N_STARTS - 1
    assert np.all(polished.final_cost[inl] / realised < 1.10)
    true_cd = truth["params"]["cd_offset"] + truth["params"]["cd_scale"] * cd_star
    est = _cd_eff(polished.theta[inl], polished.space, cd_star)
    assert np.all(np.abs(est - true_cd) / true_cd < 0.02)
    assert np.std(est) <= 0.25 * np.std(_cd_eff(polished.theta0[inl], polished.space, cd_star))


def test_the_run_folder_reports_the_polish(study, polished, tmp_path):
    from parasim_jax.report._study_report import write_study_run

    data = ps.read_flight_data(DATA)
    out = write_study_run(polished, data, tmp_path / "run", truth=DATA.with_suffix(".truth.json"))
    s = json.loads((out / "summary.json").read_text())
    pol = s["polish"]
    assert pol["max_iterations"] == POLISH_ITER and len(pol["iterations"]) == N_STARTS
    assert max(pol["iterations"]) <= POLISH_ITER and pol["n_jacobians"] > 0
    spsa_r = pol["spsa_final_cost_ratio"]["realised"]
    assert spsa_r["max"] == pytest.approx(float(np.max(study[0].final_cost[polished.inliers]) / study[2]), rel=1e-12)
    assert [st["spsa_final_cost"] for st in s["starts"]] == pytest.approx(list(study[0].final_cost), rel=1e-15)
    assert s["noise_floor"]["realised"]["final_cost_ratio"]["fraction_within_10_percent"] == 1.0
    assert "- polish: after SPSA, every start refined by Levenberg-Marquardt" in (out / "report.md").read_text()
