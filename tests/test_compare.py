"""``python -m parasim_jax.compare``: options, bad input, and one tiny run of every method.

The tiny run is a subprocess started first (it compiles while the other tests run) and
checked by several tests.
"""

from __future__ import annotations

import csv
import json
import re
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import parasim_jax as ps  # noqa: F401
from parasim_jax.estimate._compare import METHODS, CompareConfig, _steady_times

REPO = Path(__file__).resolve().parents[1]
OPTIONS = ("--data", "--truth", "--output", "--methods", "--starts", "--seed", "--spsa-iterations",
           "--adam-iterations", "--lbfgs-iterations", "--lm-iterations", "--channels", "--chunk-size", "--quiet")
# Two methods keep the compiles down (each method is a separate program of ~25 s); the
# estimators themselves are tested in test_spsa.py and test_gradient.py.
RUN_METHODS = ("spsa-paper", "lm")
TINY = ("--methods", ",".join(RUN_METHODS), "--starts", "3", "--spsa-iterations", "4", "--adam-iterations", "4", "--lbfgs-iterations", "4",
        "--lm-iterations", "4", "--chunk-size", "2", "--quiet")


def _cmd(*args):
    return [sys.executable, "-m", "parasim_jax.compare", *map(str, args)]


def _env():
    return dict(os.environ, MPLBACKEND="Agg")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare_cli") / "run"
    proc = subprocess.Popen(_cmd(*TINY, "--output", out), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=REPO, env=_env())
    try:
        stdout, stderr = proc.communicate(timeout=900)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, f"compare CLI failed ({proc.returncode}):\n{stdout}\n{stderr}"
    return out, stdout


# The help and the refusals run in this process (a fresh one costs about 3 s of imports each; the
# CLI's own process, exit status included, is tiny_run's)
def test_help_lists_every_option(capsys):
    from parasim_jax.cli.compare import main

    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for opt in OPTIONS:
        assert opt in out, opt
    text = re.sub(r"-\s+", "-", out)  # argparse may wrap a line after a hyphen
    for m in METHODS:
        assert m in text, m


@pytest.mark.parametrize("args, fragments", [
    (("--methods", "spsa,newton"), ["--methods", "unknown method", "newton"]),
    (("--data", "/no/such.csv"), ["--data", "does not exist"]),
    (("--starts", "0"), ["--starts", ">= 1"]),
], ids=["unknown-method", "missing-data", "zero-starts"])
def test_bad_options_exit_2(args, fragments, tmp_path, capsys):
    from parasim_jax.cli.compare import main

    with pytest.raises(SystemExit) as e:
        main([*args, "--output", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert e.value.code == 2, err
    msg = err.strip().splitlines()[-1]
    for f in fragments:
        assert f in msg, (f, msg)
    assert not (tmp_path / "o").exists()


def test_config_rejects_unknown_methods():
    with pytest.raises(ValueError, match="unknown method"):
        CompareConfig(methods=("spsa-paper", "bfgs"))


def test_steady_time_axis_separates_compile():
    # init 10 s (compile), chunk 1: 2 its in 21 s (20 s compile), then 2 its per 1 s
    t, compile_s = _steady_times([(0, 10.0), (2, 21.0), (2, 1.0), (2, 1.0)], 6)
    assert compile_s == pytest.approx(9.5 + 20.0)
    np.testing.assert_allclose(t, 0.5 * np.arange(1, 8))


@pytest.mark.slow  # a compare run of every method
def test_run_folder_and_summary(tiny_run):
    out, stdout = tiny_run
    assert "wrote" in stdout and "| method |" in stdout
    s = json.loads((out / "compare.json").read_text())
    assert set(s["methods"]) == set(RUN_METHODS)
    eq = s["simulation_equivalents"]
    assert eq["grad_equivalents"] > 1 and eq["jac_equivalents"] > 1
    for m, e in s["methods"].items():
        assert 0.0 <= e["success_rate"] <= 1.0
        assert e["n_failed"] == 0
        assert e["final_cost"]["q25"] <= e["final_cost"]["median"] <= e["final_cost"]["q75"]
        assert e["wall_s"] > 0 and e["evaluations_median"] > 0
        assert "effective_cd_rel" in e["median_abs_error_vs_truth"]  # the bundled data has a truth file
    # the best method reaches the best cost: at least one start of some method succeeds
    assert max(e["success_rate"] for e in s["methods"].values()) > 0
    assert s["best_cost"] <= min(e["final_cost"]["min"] for e in s["methods"].values()) + 1e-12
    assert (out / "figures" / "compare.png").stat().st_size > 10_000
    md = (out / "compare.md").read_text()
    assert "| method |" in md and "figures/compare.png" in md
    rows = (out / "costs.csv").read_text().strip().splitlines()
    assert rows[0] == "method,start,final_cost,evaluations,stop" and len(rows) == 1 + 3 * len(RUN_METHODS)


@pytest.mark.slow  # a compare run of every method
def test_lm_is_ahead_of_spsa_after_four_iterations(tiny_run):
    out, _ = tiny_run
    costs = {}
    with open(out / "costs.csv", newline="") as f:
        for row in csv.DictReader(f):
            costs.setdefault(row["method"], []).append(float(row["final_cost"]))
    # both start from the same three guesses; after 4 iterations LM is far below SPSA
    # (an order of magnitude when measured)
    assert np.median(costs["lm"]) < np.median(costs["spsa-paper"]), costs
