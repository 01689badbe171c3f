"""The study's two presets: the default (recommended) and the paper's literal settings (``--paper``).

The options are resolved into a :class:`StudyConfig` without running anything
(``run.study_config``), so most of this file is fast. The one slow test runs the default
study from the command line, as ``make run`` does, and checks issue 21's targets on the
bundled flight (known truth): the median inlier within 10 % of the realised noise floor and
the effective C_d within 2 %.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import numpy as np
import pytest

import parasim_jax as ps  # noqa: F401  (x64)
from parasim_jax.cli import run
from parasim_jax.estimate._study import RECOMMENDED, StudyConfig

REPO = Path(__file__).resolve().parents[1]


def _config(*argv):
    parser = run.build_parser()
    return run.study_config(parser, parser.parse_args(list(argv)))


def test_presets_are_what_they_say():
    paper = StudyConfig.paper()
    assert paper == StudyConfig()
    assert (paper.a, paper.c, paper.A, paper.alpha, paper.gamma) == (1.0, 0.01, 10.0, 0.602, 0.101)
    assert (paper.n_starts, paper.n_iterations, paper.calibrate, paper.polish_iterations) == (40, 100, False, 0)
    rec = StudyConfig.recommended()
    assert (rec.n_starts, rec.n_iterations) == (40, 100)  # the paper's study size
    for k, v in RECOMMENDED.items():
        assert getattr(rec, k) == v
    assert rec.calibrate and rec.polish_iterations > 0
    assert paper.preset() == "paper" and rec.preset() == "recommended"
    # the study's size, seed and channels do not change the preset; a gain does
    assert StudyConfig.recommended(n_starts=3, n_iterations=4, seed=7).preset() == "recommended"
    assert StudyConfig.paper(n_starts=3).preset() == "paper"
    assert StudyConfig.recommended(polish_iterations=9).preset() == "custom"
    assert StudyConfig.paper(a=0.5).preset() == "custom"


def test_cli_default_is_recommended_and_paper_is_literal():
    assert _config() == StudyConfig.recommended()
    assert _config("--paper") == StudyConfig.paper()
    # the study's size and seed pass through either preset
    c = _config("--paper", "--starts", "3", "--iterations", "4", "--seed", "2")
    assert c == StudyConfig.paper(n_starts=3, n_iterations=4, seed=2) and c.preset() == "paper"
    # single settings override the preset
    assert _config("--polish", "0") == StudyConfig.recommended(polish_iterations=0)
    assert _config("--paper", "--polish", "7").polish_iterations == 7
    assert _config("--paper", "--calibrate") == StudyConfig.paper(calibrate=True)
    c = _config("--no-calibrate", "--a", "0.2")
    assert (c.calibrate, c.a, c.A, c.polish_iterations) == (False, 0.2, RECOMMENDED["A"], RECOMMENDED["polish_iterations"])
    assert _config("--target-step", "0.05").target_step == 0.05


@pytest.mark.parametrize("argv, words", [
    (("--a", "0.5"), "--a is replaced by the calibration"),  # calibration on by default: --a would be ignored
    (("--paper", "--target-step", "0.1"), "--target-step only acts with calibration"),
    (("--no-calibrate", "--target-step", "0.1"), "--target-step only acts with calibration"),
])
def test_options_that_would_be_ignored_are_refused(argv, words, capsys):
    with pytest.raises(SystemExit) as e:
        _config(*argv)
    assert e.value.code == 2
    assert words in capsys.readouterr().err


@pytest.mark.slow  # the whole default study, as `make run` runs it (about a minute on 2 idle cores)
def test_default_study_meets_its_targets(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "parasim_jax.run", "--quiet", "--output", str(out)], cwd=REPO,
                          env=dict(os.environ, MPLBACKEND="Agg"), capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["preset"] == "recommended"
    real = s["noise_floor"]["realised"]["value"]
    fc = np.array([st["final_cost"] for st in s["starts"] if not st["outlier"]])
    assert np.median(fc) / real < 1.10
    assert abs(s["truth"]["effective_cd"]["error_percent"]) < 2.0
    # the paper's finding: the effective C_d's spread collapses, C_m's does not
    eff = s["effective_cd"]
    assert eff["estimate"]["std"] < 0.2 * eff["initial"]["std"]
    cm = s["table1"]["cm_scale"]
    assert cm["estimate"]["std"] > 0.5 * cm["initial"]["std"]
    assert "--paper" in (out / "report.md").read_text()


def test_the_cli_table_maps_every_study_option_onto_a_field():
    parser = run.build_parser()
    dests = {a.dest for a in parser._actions}
    fields = {f.name for f in dataclasses.fields(StudyConfig)}
    for dest, field, _ in run.STUDY_OPTIONS:
        assert dest in dests and field in fields
    # every StudyConfig field but the outlier rule has its option
    assert fields - {field for _, field, _ in run.STUDY_OPTIONS} == {"outlier_factor"}
    args = parser.parse_args(["--no-blocking", "--averaging", "tail", "--gradient-averages", "2", "--paper"])
    assert eqx.tree_equal(run.study_config(parser, args).spsa(),
                          ps.SPSA(blocking=None, averaging=ps.TailAveraging(), gradient_averages=2))
    args = parser.parse_args(["--rescale-every", "50", "--rescale-max", "4", "--block-tolerance", "0.01"])
    spsa = run.study_config(parser, args).spsa()
    assert spsa.scaling == ps.CurvatureScaling(50, max=4.0) and float(spsa.blocking.tolerance) == 0.01
