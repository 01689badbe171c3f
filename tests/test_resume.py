"""Checkpoint and resume of the study (issue 19.4): a run killed with SIGKILL mid-run and
continued by ``python -m parasim_jax.run --resume RUN_DIR`` ends with the same numbers, bit
for bit, as a run that was never stopped; a checkpoint of another study is refused."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.estimate._study import StudyConfig, load_checkpoint, run_study

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "data" / "synthetic_g12.csv"
ARGS = ("--starts", "3", "--iterations", "40", "--chunk-size", "2", "--polish", "0", "--quiet")


def _cmd(*args):
    return [sys.executable, "-m", "parasim_jax.run", *map(str, args)]


def _env():
    return dict(os.environ, MPLBACKEND="Agg")


def _completed(path: Path) -> int:
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["meta"]))["completed"]
    except (OSError, ValueError, KeyError, EOFError):
        return 0


def _numbers(run: Path):
    s = json.loads((run / "summary.json").read_text())
    return [(st["final_theta"], st["final_cost"], st["n_evaluations"], st["n_blocked"]) for st in s["starts"]], s


@pytest.mark.slow  # three CLI processes (about 2 minutes on 2 busy cores); the in-process test below is the fast check
def test_sigkill_then_resume_is_bit_identical(tmp_path):
    ref_dir, run_dir = tmp_path / "ref", tmp_path / "killed"
    ref = subprocess.Popen(_cmd(*ARGS, "--output", ref_dir), cwd=REPO, env=_env(), stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    victim = subprocess.Popen(_cmd(*ARGS, "--output", run_dir), cwd=REPO, env=_env(), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    t_end = time.monotonic() + 600
    while _completed(run_dir / "checkpoint.npz") < 6 and victim.poll() is None and time.monotonic() < t_end:
        time.sleep(0.02)
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait()
    done = _completed(run_dir / "checkpoint.npz")
    assert 6 <= done < 40, f"the run was not killed mid-run (checkpoint at {done} of 40 iterations)"
    assert not (run_dir / "summary.json").exists()  # SIGKILL: nothing was written but the checkpoint

    out, err = ref.communicate(timeout=600)
    assert ref.returncode == 0, err
    resumed = subprocess.run(_cmd("--resume", run_dir), cwd=REPO, env=_env(), capture_output=True, text=True,
                             timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    a, sa = _numbers(ref_dir)
    b, sb = _numbers(run_dir)
    assert a == b  # every start's estimate, cost and counts, to the last bit of their JSON repr
    assert sb["status"] == "complete" and sb["extra"]["resumed"] is True and sa["extra"]["resumed"] is False
    assert not (run_dir / "checkpoint.npz").exists() and not (ref_dir / "checkpoint.npz").exists()

    again = subprocess.run(_cmd("--resume", run_dir), cwd=REPO, env=_env(), capture_output=True, text=True)
    assert again.returncode == 2 and "holds no checkpoint of an unfinished run" in again.stderr
    other = subprocess.run(_cmd("--resume", run_dir, "--starts", "5"), cwd=REPO, env=_env(), capture_output=True,
                           text=True)
    assert other.returncode == 2 and "only --quiet may be added" in other.stderr


def test_resume_from_a_mid_run_checkpoint_in_process(tmp_path, monkeypatch):
    """The library's path: the checkpoint after 2 of 6 iterations, resumed, gives the
    uninterrupted run's estimates, costs and whole history bit for bit."""
    import shutil

    import jax

    import parasim_jax.estimate._study as study

    data = ps.read_flight_data(DATA)
    cfg = StudyConfig(n_starts=2, n_iterations=6, chunk_size=2, calibrate=True)
    ck, early = tmp_path / "ck.npz", tmp_path / "after2.npz"
    save = study.save_checkpoint

    def keep_the_second(path, states, history, completed, fingerprint):
        save(path, states, history, completed, fingerprint)
        if completed == 2:
            shutil.copy(path, early)

    monkeypatch.setattr(study, "save_checkpoint", keep_the_second)
    full = run_study(data, cfg, progress=False, checkpoint=ck)
    monkeypatch.setattr(study, "save_checkpoint", save)
    assert _completed(ck) == 6 and _completed(early) == 2
    resumed = run_study(data, cfg, progress=False, checkpoint=early, resume=True)
    np.testing.assert_array_equal(resumed.theta, full.theta)
    np.testing.assert_array_equal(resumed.final_cost, full.final_cost)
    for a, b in zip(jax.tree.leaves(full.spsa.history), jax.tree.leaves(resumed.spsa.history)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # NaN where both are NaN
    assert resumed.completed_iterations == 6


def test_a_checkpoint_of_another_study_is_refused(tmp_path):
    data = ps.read_flight_data(DATA)
    ck = tmp_path / "ck.npz"
    run_study(data, StudyConfig(n_starts=2, n_iterations=2, chunk_size=1), progress=False, checkpoint=ck)
    with np.load(ck) as z:
        assert "meta" in z.files and all(z[k].dtype != object for k in z.files)  # arrays only: no pickle
    with pytest.raises(ValueError, match="another study.*settings chunk_size, n_iterations"):
        run_study(data, StudyConfig(n_starts=2, n_iterations=4, chunk_size=2), progress=False, checkpoint=ck,
                  resume=True)
    with pytest.raises(ValueError, match="needs the checkpoint file"):
        run_study(data, StudyConfig(n_starts=2, n_iterations=2), progress=False, resume=True)
    ck.write_bytes(b"not an npz")
    with pytest.raises(ValueError, match="not a readable study checkpoint"):
        load_checkpoint(ck, {}, None, None)
