"""The study CLI (``python -m parasim_jax.run``), its run folder, and the study report's parts.

JAX compiles dominate the time, so the file runs one tiny CLI study in a subprocess (started
first, so it compiles while this process builds its own small study) and one small
in-process study shared by the figure and writer tests.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

import parasim_jax as ps  # noqa: F401  (x64)
from parasim_jax.data import noise_floor, read_flight_data, read_truth
from parasim_jax.estimate._study import PAPER_TABLE1, StudyConfig, run_study
from parasim_jax.report import _study_report as rep

from ._interrupt import interrupt_on_calls

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "data" / "synthetic_g12.csv"
TRUTH = REPO / "data" / "synthetic_g12.truth.json"
OPTIONS = ("--data", "--truth", "--resume", "--output", "--spikes", "--paper", "--starts", "--iterations", "--seed", "--a", "--c", "--A", "--alpha",
           "--gamma", "--no-blocking", "--calibrate", "--target-step", "--averaging", "--channels", "--chunk-size",
           "--yaw-rate-bound", "--block-tolerance", "--polish", "--pool-slots", "--gradient-averages", "--rescale-every",
           "--rescale-rho", "--rescale-max", "--quiet")
TINY = ("--starts", "4", "--iterations", "6", "--chunk-size", "3", "--calibrate", "--yaw-rate-bound", "0.05",
        "--gradient-averages", "2", "--rescale-every", "4", "--quiet")


def _cmd(*args):
    return [sys.executable, "-m", "parasim_jax.run", *map(str, args)]


def _env():
    return dict(os.environ, MPLBACKEND="Agg")


def _run_cli(*args, timeout=300):
    return subprocess.run(_cmd(*args), capture_output=True, text=True, cwd=REPO, env=_env(), timeout=timeout)


@pytest.fixture(scope="module")
def cli_started(tmp_path_factory):
    """The tiny CLI study, started in the background (collected by ``cli_run``)."""
    out = tmp_path_factory.mktemp("study_cli") / "tmp"
    proc = subprocess.Popen(_cmd(*TINY, "--output", out), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=REPO, env=_env())
    yield out, proc
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


@pytest.fixture(scope="module")
def cli_run(cli_started):
    out, proc = cli_started
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, f"CLI failed ({proc.returncode}):\nstdout:\n{stdout}\nstderr:\n{stderr}"
    return out, stdout, stderr


@pytest.fixture(scope="module")
def small(cli_started):
    """One small in-process study (3 starts x 4 iterations on the first 30 s) and its data."""
    data = read_flight_data(DATA).subset(t_max=30)
    result = run_study(data, StudyConfig(n_starts=3, n_iterations=4, chunk_size=2, calibrate=True), progress=False)
    return result, data, rep.median_model(result)


# --- cross-correlation ------------------------------------------------------------------------


def test_cross_correlation_peaks_at_known_lag():
    rng = np.random.default_rng(1)
    lag, dt, n = 7, 0.5, 400
    x = rng.standard_normal(n + lag)
    u, e = x[lag:], x[:-lag]  # e(k) = u(k - lag): the error follows the input by `lag` samples
    xc = rep.cross_correlation(u, e, dt=dt, max_lag=30)
    assert xc.peak_lag_s == pytest.approx(lag * dt, abs=1e-12)
    assert xc.r[np.argmax(np.abs(xc.r))] > 0.9
    np.testing.assert_allclose(xc.lags_s, np.arange(-30, 31) * dt, rtol=0, atol=1e-12)
    auto = rep.cross_correlation(u, u, dt=dt, max_lag=10)
    np.testing.assert_allclose(auto.r[10], 1.0, rtol=0, atol=1e-12)  # lag 0 of a signal with itself
    np.testing.assert_allclose(auto.r, auto.r[::-1], rtol=0, atol=1e-12)  # even in the lag


def test_cross_correlation_white_noise_within_bounds():
    rng = np.random.default_rng(2)
    n = 2000
    xc = rep.cross_correlation(rng.standard_normal(n) + 3.0, rng.standard_normal(n), dt=1.0, max_lag=100)
    assert xc.bound == pytest.approx(2.58 / np.sqrt(n), rel=2e-3)
    assert xc.fraction_outside <= 0.05  # 1 % expected at 99 %
    assert np.max(np.abs(xc.r)) < 3 * xc.bound


@pytest.mark.parametrize("u, e, match", [
    (np.ones(10), np.arange(10.0), "constant"),
    (np.arange(10.0), np.arange(9.0), "samples"),
    (np.array([0.0, np.nan, 1.0, 2.0]), np.arange(4.0), "finite"),
])
def test_cross_correlation_errors(u, e, match):
    with pytest.raises(ValueError, match=match):
        rep.cross_correlation(u, e)


# --- figure functions and the writer on a small study ----------------------------------------


def _check_figure(fig, fig_no: str):
    assert isinstance(fig, Figure)
    titles = [fig.get_suptitle()] + [ax.get_title() for ax in fig.axes]
    assert any(fig_no in t for t in titles), titles
    shown = [ax for ax in fig.axes if ax.axison or ax.name == "3d"]  # Axes3D hides its 2-D frame
    assert any(ax.get_xlabel() for ax in shown)  # shared x axes: labelled on the bottom row only
    for ax in shown:
        labels = [ax.get_xlabel(), ax.get_ylabel()] + ([ax.get_zlabel()] if hasattr(ax, "get_zlabel") else [])
        for lab in labels:
            if lab or lab is labels[1]:  # every y label must exist; every label needs a unit
                assert "[" in lab and "]" in lab, f"axis label without unit: {lab!r} ({ax.get_title()!r})"


def test_figure_functions(small, tmp_path):
    result, data, traj = small
    figs = {
        "Fig. 9": rep.plot_cost_histogram(result, noise_floor=0.1),
        "Figs 10-15": rep.plot_fit(result, data, traj),
        "Fig. 16": rep.plot_ground_track_fit(result, data, traj),
        "Fig. 17": rep.plot_trajectory_3d_fit(result, data, traj),
        "Figs 18-23": rep.plot_errors(result, data, traj),
        "Fig. 24": rep.plot_wind_error_xcorr(result, data, traj),
        "Convergence": rep.plot_convergence(result, noise_floor=0.1),
    }
    for fig_no, fig in figs.items():
        _check_figure(fig, fig_no)
        fig.savefig(tmp_path / "f.png", dpi=50)
    assert len(figs["Figs 10-15"].axes) == 6 and len(figs["Figs 18-23"].axes) == 6
    if "matplotlib.pyplot" in sys.modules:  # nothing registered with pyplot
        assert sys.modules["matplotlib.pyplot"].get_fignums() == []
    xc = rep.wind_error_xcorr(result, data, traj)
    assert np.all(np.isfinite(xc.r)) and np.all(np.abs(xc.r) <= 1 + 1e-12) and xc.n == len(data)
    with pytest.raises(ValueError, match="samples"):
        rep.plot_fit(result, read_flight_data(DATA), traj)  # not the data the study ran on


def test_write_study_run_numbers(small, tmp_path):
    result, data, _ = small
    truth = read_truth(TRUTH)
    out = rep.write_study_run(result, data, tmp_path / "run", truth=truth, extra={"note": "test"})
    s = json.loads((out / "summary.json").read_text())
    assert tuple(s) == rep.SUMMARY_KEYS and s["extra"] == {"note": "test"}
    weights = dict(zip(result.cost.channels, np.asarray(result.cost.weights).tolist()))
    floor = noise_floor(truth, weights, len(data))
    assert s["noise_floor"]["value"] == pytest.approx(floor, rel=1e-12)
    alpha = s["effective_cd"]["alpha_T_typical_rad"]
    cd_star = float(result.cost.system.cd_table(alpha))
    sp, inl = result.space, result.inliers
    cd = result.theta[:, sp.index("cd_offset")] + result.theta[:, sp.index("cd_scale")] * cd_star
    assert s["effective_cd"]["estimate"]["median"] == pytest.approx(float(np.median(cd[inl])), rel=1e-12)
    assert s["truth"]["effective_cd"]["truth"] == pytest.approx(0.5 + 0.3 * cd_star, rel=1e-12)
    assert 0 < alpha < np.pi / 2
    # without truth: no noise floor, no truth comparison, same files
    out2 = rep.write_study_run(result, data, tmp_path / "run2")
    s2 = json.loads((out2 / "summary.json").read_text())
    assert s2["noise_floor"] is None and s2["truth"] is None
    assert "unknown" in (out2 / "report.md").read_text()


# --- the CLI ------------------------------------------------------------------------------------


def test_cli_help_lists_every_option(capsys):
    """(In this process: a fresh one is about 3 s of imports; cli_run is the CLI's own process.)"""
    from parasim_jax.cli.run import main

    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for opt in OPTIONS:
        assert opt in out, opt
    assert "synthetic_g12.csv" in out


@pytest.mark.parametrize("args, fragments", [
    (("--data", "/no/such/flight.csv"), ["--data", "does not exist", "/no/such/flight.csv"]),
    (("--channels", "X,Q"), ["--channels", "unknown channel", "Q"]),
    (("--starts", "0"), ["--starts", ">= 1", "'0'"]),
    (("--iterations", "many"), ["--iterations", "integer", "'many'"]),
    (("--a", "nan"), ["--a", "finite"]),
    (("--yaw-rate-bound", "0"), ["--yaw-rate-bound", "> 0", "'0'"]),
    (("--block-tolerance", "-0.1"), ["--block-tolerance", ">= 0", "'-0.1'"]),
    (("--block-tolerance", "0.01", "--no-blocking"), ["--block-tolerance", "only acts with blocking"]),
    (("--polish", "-3"), ["--polish", ">= 0", "'-3'"]),
    (("--pool-slots", "-1"), ["--pool-slots", ">= 0", "'-1'"]),
    (("--gradient-averages", "0"), ["--gradient-averages", ">= 1", "'0'"]),
    (("--rescale-every", "0"), ["--rescale-every", ">= 1", "'0'"]),
    (("--rescale-every", "5", "--no-blocking"), ["--rescale-every", "needs blocking"]),
    (("--rescale-rho", "2"), ["--rescale-rho", "only acts with --rescale-every"]),
    (("--rescale-every", "5", "--rescale-max", "0.5"), ["--rescale-max", ">= 1", "'0.5'"]),
], ids=["missing-data", "unknown-channel", "zero-starts", "bad-int", "nan-gain", "zero-yaw-rate-bound",
        "negative-block-tolerance", "block-tolerance-without-blocking", "negative-polish", "negative-pool-slots",
        "zero-gradient-averages", "zero-rescale-every", "rescale-without-blocking", "rescale-rho-alone",
        "rescale-max-below-one"])
def test_cli_bad_inputs_exit_2(args, fragments, tmp_path, capsys):
    # in-process (every check happens before any work); test_cli_bad_input_exit_status_of_the_process
    # checks the status a shell sees
    from parasim_jax.cli import run as cli

    with pytest.raises(SystemExit) as e:
        cli.main([*args, "--quiet", "--output", str(tmp_path / "out")])
    assert e.value.code == 2
    msg = capsys.readouterr().err.strip().splitlines()[-1]
    for frag in fragments:
        assert frag in msg, f"{frag!r} not in {msg!r}"
    assert not (tmp_path / "out").exists()


def test_cli_bad_input_exit_status_of_the_process(tmp_path):
    proc = _run_cli("--starts", "0", "--quiet", "--output", tmp_path / "out")
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "--starts" in proc.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "out").exists()


def test_cli_prints_where_and_summary(cli_run):
    out, stdout, stderr = cli_run
    lines = stdout.strip().splitlines()
    assert lines[0] == f"wrote {out.resolve()}"
    assert len(lines) == 8, stdout  # the folder + a 7-line summary (the default polishes: SPSA's own end too)
    assert "4 x 6 iterations" in lines[1] and lines[2] == "  settings: custom"  # TINY's gradient averages and rescaling
    assert "SPSA alone ended at a median" in lines[3] and "realised floor" in lines[3]
    assert "outliers" in lines[4] and "expected noise floor" in lines[5] and "realised floor" in lines[5]
    assert "effective C_d" in lines[6] and "truth" in lines[6] and "compile" in lines[7] and "polish" in lines[7]
    assert "SPSA x4" not in stderr  # --quiet: no progress bar


def test_cli_run_folder(cli_run):
    out, _, _ = cli_run
    for name in ("summary.json", "table1.csv", "starts.csv", "report.md"):
        assert (out / name).is_file(), name
    s = json.loads((out / "summary.json").read_text())
    assert tuple(s) == rep.SUMMARY_KEYS and s["schema_version"] == 1 and s["tool"] == "python -m parasim_jax.run"
    box = {p["name"]: (p["lower"], p["upper"]) for p in s["parameter_space"]}
    assert box["r0"] == (-0.05, 0.05) and box["q0"] == (-0.3, 0.3)  # --yaw-rate-bound 0.05
    assert s["data"]["path"] == str(DATA.resolve()) and s["data"]["name"] == "synthetic_g12"
    cfg = s["config"]
    assert set(cfg) == set(StudyConfig.__dataclass_fields__) | {"preset"}
    assert cfg["preset"] == "custom"  # TINY's gradient averages and rescaling are neither preset's
    assert (cfg["n_starts"], cfg["n_iterations"], cfg["chunk_size"], cfg["calibrate"]) == (4, 6, 3, True)
    assert cfg["block_tolerance"] == 0.0 and cfg["gradient_averages"] == 2
    assert cfg["rescale_every"] == 4 and cfg["rescale_rho"] == 1.0 and cfg["rescale_max"] == 10.0
    assert [p["name"] for p in s["parameter_space"]][:7] == list(PAPER_TABLE1)
    assert all({"name", "unit", "nominal", "lower", "upper"} <= set(p) for p in s["parameter_space"])
    assert len(s["starts"]) == 4
    names = [p["name"] for p in s["parameter_space"]]
    for i, st in enumerate(s["starts"]):
        assert st["index"] == i
        assert {"initial_theta", "final_theta", "initial_cost", "final_cost", "outlier", "n_evaluations",
                "n_blocked", "effective_cd_initial", "effective_cd_final"} <= set(st)
        assert list(st["initial_theta"]) == names and list(st["final_theta"]) == names
        assert st["final_cost"] <= st["initial_cost"] + 1e-12  # blocking never accepts a worse step
    assert list(s["table1"]) == list(PAPER_TABLE1) and list(s["paper_table1"]) == list(PAPER_TABLE1)
    assert s["paper_table1"]["cd_offset"]["estimate"]["median"] == pytest.approx(0.6743, abs=0)
    assert isinstance(s["outlier_rule"], str) and s["n_outliers"] == sum(st["outlier"] for st in s["starts"])
    assert s["noise_floor"]["value"] > 0 and set(s["noise_floor"]["final_cost_ratio"]) >= {"median", "q25", "q75"}
    assert s["truth"]["effective_cd"]["error_percent"] is not None
    assert s["truth"]["file"] == str(TRUTH.resolve())  # found next to the data
    assert s["n_evaluations_total"] == sum(st["n_evaluations"] for st in s["starts"])
    # H(theta_0), 10 calibration pairs, 2 x 2 perturbed points + the candidate per iteration, and
    # 2 x 19 curvature points before iterations 1 and 5
    assert all(st["n_evaluations"] == 1 + 2 * 10 + (2 * 2 + 1) * 6 + 2 * 2 * 19 for st in s["starts"])
    assert s["wall_s"] > 0 and s["compile_s"] >= 0 and s["run_s"] >= 0
    with open(out / "table1.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == rep.TABLE1_CSV_COLUMNS and [r[0] for r in rows[1:]] == list(PAPER_TABLE1)
    with open(out / "starts.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert len(rows) == 5 and rows[0][:len(rep.STARTS_CSV_FIXED)] == list(rep.STARTS_CSV_FIXED)


def test_cli_figures_and_report(cli_run):
    out, _, _ = cli_run
    report = (out / "report.md").read_text()
    for stem in rep.FIGURES:
        png = out / "figures" / f"{stem}.png"
        assert png.is_file() and png.stat().st_size > 10_000, png
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"(figures/{stem}.png)" in report
    for text in ("Table 1", "| C_d offset |", "noise floor", "Effective drag coefficient", "Identifiability",
                 "Outliers", "2 gradient estimates averaged per iteration",
                 "diagonal curvature scaling every 4 iterations (rho = 1, scales at most 10)"):
        assert text.lower() in report.lower(), text


# --- Ctrl-C -------------------------------------------------------------------------------------


def test_ctrl_c_writes_the_run_folder_of_the_iterations_done(small, tmp_path, monkeypatch):
    """An interrupt after the first chunk: the CLI writes its folder from 2 of 4 iterations and
    exits 130; ``run_study`` raises ``Interrupted`` carrying that study (the shapes of ``small``,
    so nothing compiles again)."""
    from parasim_jax.cli import run as cli
    from parasim_jax.estimate import _study

    _, data, _ = small
    path, _ = ps.write_flight_data(data, tmp_path / "first30s.csv")
    # two studies of two chunks each: in both the first chunk finishes and the second is interrupted
    interrupt_on_calls(monkeypatch, _study, "_chunk_batch", {2, 4})
    with pytest.raises(ps.Interrupted, match="after 2 of 4 iterations") as stop:
        run_study(data, StudyConfig(n_starts=3, n_iterations=4, chunk_size=2, calibrate=True), progress=False)
    r = stop.value.result
    assert r.completed_iterations == 2 and r.interrupted
    assert r.spsa.history.cost.shape == (3, 3) and np.all(np.asarray(r.spsa.state.k) == 3)

    out = tmp_path / "run"
    code = cli.main(["--data", str(path), "--starts", "3", "--iterations", "4", "--chunk-size", "2", "--calibrate",
                     "--quiet", "--output", str(out)])
    assert code == cli.EXIT_INTERRUPTED == 130
    s = json.loads((out / "summary.json").read_text())
    assert tuple(s) == rep.SUMMARY_KEYS
    assert s["completed_iterations"] == 2 and s["config"]["n_iterations"] == 4
    assert all(st["n_evaluations"] == 1 + 2 * 10 + 3 * 2 for st in s["starts"])  # init + calibration + 2 its
    assert "**Interrupted after 2 of 4 iterations**" in (out / "report.md").read_text()
    for stem in rep.FIGURES:
        assert (out / "figures" / f"{stem}.png").is_file(), stem


@pytest.mark.slow  # the polish's own interrupt is tested on the fits (test_gradient.py); SIGTERM mid-study in test_cli_safety.py
def test_ctrl_c_during_the_polish_keeps_the_study(small, tmp_path, monkeypatch):
    """An interrupt before the polish's first chunk: ``Interrupted`` carries the study, with the
    polish's starting points (SPSA's, at most POLISH_MARGIN inside the box) as its estimates."""
    from parasim_jax.estimate import _gradient

    res, data, _ = small
    interrupt_on_calls(monkeypatch, _gradient, "_chunk_batch", {1})
    with pytest.raises(ps.Interrupted, match="after 0 of 30 iterations") as stop:
        ps.polish_study(res, 30, progress=False)
    r = stop.value.result
    assert r.interrupted and r.completed_iterations == res.config.n_iterations
    assert set(np.asarray(r.polish.stop).tolist()) == {_gradient.STOP_INTERRUPTED}
    np.testing.assert_allclose(r.final_cost, res.final_cost, rtol=1e-3)
    np.testing.assert_array_equal(r.spsa_final_cost, res.final_cost)
    out = rep.write_study_run(r, data, tmp_path / "run", truth=TRUTH)
    assert "**The polish was interrupted**" in (out / "report.md").read_text()
    assert json.loads((out / "summary.json").read_text())["polish"]["stop"][0].startswith("interrupted")
