"""Never lose work, and refuse bad input before the long work starts (issue 19), for the
study (``run``), ``compare``, ``simulate`` and ``ingest`` CLIs and their writers.

* every CLI checks ``--output`` (a file, a parent that is a file, an unwritable place) and
  its other arguments before any work, exit 2 with a message naming the option;
* run folders are written numbers first, each file under a temporary name, a failing figure
  listed under ``figures_failed``, a ``status`` in every summary, stale files cleared;
* SIGTERM acts like Ctrl-C, a second signal never loses the finished chunks (a subprocess
  that gets SIGTERM then SIGINT mid-study), and compare and ingest keep their finished work;
* one minimum sample count (``MIN_SAMPLES``) for the reader, the study report and the
  ingest; UTF-16 and other non-UTF-8 files refused with the file's name.

The runs are tiny: 2 starts x a few iterations on the first 20 s of the bundled flight.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax._interrupt import StopSignals
from parasim_jax._io import atomic_path, atomic_write_text, check_output_dir, save_figures
from parasim_jax.data._flightdata import MIN_SAMPLES

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "data" / "synthetic_g12.csv"
UNWRITABLE = Path("/proc/parasim-no-such/run")  # /proc refuses new files, even for root


@pytest.fixture(scope="module")
def short_data(tmp_path_factory):
    """The first 20 s of the bundled flight (21 samples) as a dataset file."""
    data = ps.read_flight_data(DATA).subset(t_max=20.0)
    path, _ = ps.write_flight_data(data, tmp_path_factory.mktemp("short") / "first20s.csv")
    return path, data


def _bad_outputs(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    out = {"a-file": (f, "exists and is not a folder"), "parent-is-a-file": (f / "run", "is a file")}
    if Path("/proc").is_dir():
        out["unwritable"] = (UNWRITABLE, "not writable")
    return out


# --- helpers ------------------------------------------------------------------------------


def test_check_output_dir_refuses_what_cannot_be_a_folder(tmp_path):
    for name, (path, words) in _bad_outputs(tmp_path).items():
        with pytest.raises(ValueError, match=words):
            check_output_dir(path)
    assert check_output_dir(tmp_path / "new" / "run") == tmp_path / "new" / "run"
    assert not (tmp_path / "new").exists()  # checked, not created


def test_atomic_path_keeps_the_old_file_when_writing_fails(tmp_path):
    p = tmp_path / "summary.json"
    atomic_write_text(p, "old\n")
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp:
            tmp.write_text("half")
            raise RuntimeError("disk full")
    assert p.read_text() == "old\n" and sorted(x.name for x in tmp_path.iterdir()) == ["summary.json"]
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(p) as tmp:
            tmp.write_text("half")
            raise KeyboardInterrupt
    assert p.read_text() == "old\n" and sorted(x.name for x in tmp_path.iterdir()) == ["summary.json"]


def test_save_figures_lists_a_failure_and_skips_after_an_interrupt(tmp_path):
    from matplotlib.figure import Figure

    def good():
        fig = Figure()
        fig.add_subplot().plot([0, 1], [0, 1])
        return fig

    def bad():
        raise OverflowError("cannot plot 1e308")

    def stop():
        raise KeyboardInterrupt

    written, failed = save_figures(tmp_path / "figures", {"a": good, "b": bad, "c": good, "d": stop, "e": good})
    assert written == {"a": "figures/a.png", "c": "figures/c.png"}
    assert failed == {"b": "OverflowError: cannot plot 1e308", "d": "skipped: interrupted",
                      "e": "skipped: interrupted"}
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == ["a.png", "c.png"]  # no temporary left


def _no_escape(main, argv):
    """``main(argv)``; an interrupt that escapes it is a failure (not the end of the session)."""
    try:
        return main(argv)
    except KeyboardInterrupt:
        pytest.fail("the interrupt escaped the CLI: nothing kept")


def _deliver(sig):
    """Send ``sig`` to this process and give Python the moment to run its handler."""
    os.kill(os.getpid(), sig)
    for _ in range(100):
        time.sleep(0.01)


def test_stop_signals_sigterm_is_ctrl_c_once_and_handlers_come_back():
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with StopSignals() as sig:
        with pytest.raises(KeyboardInterrupt):
            _deliver(signal.SIGTERM)
        _deliver(signal.SIGINT)  # a second signal is recorded, not raised
        assert sig.received == ["SIGTERM", "SIGINT"] and sig.interrupted
    assert {s: signal.getsignal(s) for s in before} == before
    with StopSignals() as sig:
        with sig.hold():
            _deliver(signal.SIGTERM)  # held: even the first one is only recorded
        assert sig.received == ["SIGTERM"]
    assert signal.getsignal(signal.SIGTERM) == before[signal.SIGTERM]


# --- the reader: one minimum sample count, encodings -------------------------------------------


SIDECAR = {"format": "parasim_jax.flightdata", "version": 1, "channels": ["Z"], "inputs": [],
           "units": {"t": "s", "Z": "m"}, "metadata": {}}


def _csv(n):
    return "t,Z\n" + "".join(f"{k},{-100 + k}\n" for k in range(n))


def test_one_minimum_sample_count_for_reader_report_and_ingest(tmp_path):
    from parasim_jax.report import _study_report

    assert _study_report.MIN_SAMPLES is MIN_SAMPLES == 10
    (tmp_path / "f.json").write_text(json.dumps(SIDECAR))
    (tmp_path / "f.csv").write_text(_csv(MIN_SAMPLES - 1))
    with pytest.raises(ValueError, match=rf"f\.csv: .*at least {MIN_SAMPLES} data rows, found {MIN_SAMPLES - 1}"):
        ps.read_flight_data(tmp_path / "f.csv")
    (tmp_path / "f.csv").write_text(_csv(MIN_SAMPLES))
    assert len(ps.read_flight_data(tmp_path / "f.csv")) == MIN_SAMPLES


@pytest.mark.parametrize("encode, words", [
    (lambda t: t.encode("utf-16"), "UTF-16"),
    (lambda t: t.encode("utf-16-be"), "NUL byte"),  # no byte-order mark
    (lambda t: t.replace("-95", "-95\u00b0").encode("latin-1"), "not UTF-8 text (byte"),
], ids=["utf-16", "utf-16-no-bom", "latin-1"])
def test_undecodable_files_are_refused_naming_the_file(tmp_path, encode, words):
    (tmp_path / "f.json").write_text(json.dumps(SIDECAR))
    (tmp_path / "f.csv").write_bytes(encode(_csv(12)))
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "f.csv")) + ".*" + re.escape(words)):
        ps.read_flight_data(tmp_path / "f.csv")
    (tmp_path / "w.csv").write_bytes(encode("t,wind_x,wind_y\n0,1,-95\n1,2,-95\n"))
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "w.csv"))):
        ps.load_wind_csv(tmp_path / "w.csv")


def test_a_bom_csv_and_a_utf16_sidecar(tmp_path):
    (tmp_path / "f.json").write_text(json.dumps(SIDECAR))
    (tmp_path / "f.csv").write_bytes(b"\xef\xbb\xbf" + _csv(12).encode())
    assert ps.read_flight_data(tmp_path / "f.csv").channel_names == ("Z",)  # Excel's "CSV UTF-8"
    (tmp_path / "f.json").write_bytes(json.dumps(SIDECAR).encode("utf-16"))
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "f.json")) + ".*UTF-16"):
        ps.read_flight_data(tmp_path / "f.csv")
    (tmp_path / "f.json").write_text("[" * 200_000 + "]" * 200_000)
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "f.json")) + ".*nested too deeply"):
        ps.read_flight_data(tmp_path / "f.csv")


# --- every CLI: the output folder and the arguments before any work ---------------------------


def _exit_2(main, argv, capsys, *words):
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2, err
    line = err.strip().splitlines()[-1]
    for w in words:
        assert w in line, (w, line)


@pytest.mark.parametrize("cli", ["run", "compare", "simulate", "ingest"])
def test_every_cli_checks_its_output_before_any_work(cli, short_data, tmp_path, capsys):
    """Old behaviour: the work ran (a study: minutes), then a traceback and nothing saved."""
    import importlib

    main = importlib.import_module(f"parasim_jax.cli.{cli}").main
    base = {"run": ["--data", str(short_data[0]), "--starts", "1", "--iterations", "1", "--quiet"],
            "compare": ["--data", str(short_data[0]), "--methods", "lm", "--starts", "1", "--lm-iterations", "1",
                        "--quiet"],
            "simulate": ["--duration", "2"],
            "ingest": [str(REPO / "data" / "logs" / "prometheus_2022_telemetrum.csv")]}[cli]
    for name, (path, words) in _bad_outputs(tmp_path).items():
        t0 = time.perf_counter()
        _exit_2(main, [*base, "--output", str(path)], capsys, "--output", str(path), words)
        assert time.perf_counter() - t0 < 30, f"{cli} {name}: the output was checked late"


@pytest.mark.parametrize("cli, args, words", [
    ("run", ["--seed", "1" + "0" * 20], ["--seed", "<="]),
    ("compare", ["--seed", "1" + "0" * 20], ["--seed", "<="]),
    ("simulate", ["--duration", "1e9", "--rate", "1e9"], ["--duration", "--rate", "at most 1,000,000"]),
    ("run", ["--starts", "1000000000"], ["--starts/--iterations", "GiB of memory"]),
    ("compare", ["--lm-iterations", "100000000000"], ["--starts/--*-iterations", "GiB of memory"]),
], ids=["run-seed", "compare-seed", "simulate-huge", "run-huge", "compare-huge"])
def test_huge_requests_are_refused_before_any_work(cli, args, words, short_data, tmp_path, capsys):
    import importlib

    main = importlib.import_module(f"parasim_jax.cli.{cli}").main
    data = [] if cli == "simulate" else ["--data", str(short_data[0]), "--starts", "1", "--quiet"]
    _exit_2(main, [*data, *args, "--output", str(tmp_path / "out")], capsys, *words)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("option", ["--system", "--atmosphere", "--truth"])
@pytest.mark.parametrize("content, words", [
    (json.dumps({"preset": "G12"}).encode("utf-16"), "UTF-16 encoded; save it as UTF-8"),  # named as the sidecar is
    (b"[" * 200_000 + b"]" * 200_000, "nested too deeply"),
], ids=["utf-16", "deep"])
def test_bad_json_files_exit_2_naming_the_option_and_the_file(option, content, words, short_data, tmp_path, capsys):
    from parasim_jax.cli import run as cli

    f = tmp_path / "bad.json"
    f.write_bytes(content)
    _exit_2(cli.main, ["--data", str(short_data[0]), option, str(f), "--starts", "1", "--iterations", "1", "--quiet",
                       "--output", str(tmp_path / "out")], capsys, option, str(f), words)
    assert not (tmp_path / "out").exists()


# --- the study: run folder written safely ------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_study(short_data):
    from parasim_jax.estimate._study import StudyConfig, run_study

    _, data = short_data
    return run_study(data, StudyConfig(n_starts=2, n_iterations=2, chunk_size=1, calibrate=True), progress=False), data


def test_study_writes_numbers_first_lists_a_failed_figure_and_clears_stale_files(tiny_study, tmp_path, monkeypatch):
    from parasim_jax.report import _study_report as rep

    result, data = tiny_study
    out = tmp_path / "run"
    (out / "figures").mkdir(parents=True)
    stale = out / "figures" / "fig16_ground_track.png"
    stale.write_bytes(b"an earlier run's figure")
    (out / ".summary.json.tmp").write_text("left by a killed run")
    seen = {}

    def failing_plot(*a, **k):  # the numbers are on disk before any figure is drawn
        seen.update({n: (out / n).is_file() for n in ("summary.json", "starts.csv", "table1.csv")})
        raise OverflowError("a 1e308 cell")

    monkeypatch.setattr(rep, "plot_ground_track_fit", failing_plot)
    rep.write_study_run(result, data, out)
    assert seen == {"summary.json": True, "starts.csv": True, "table1.csv": True}
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "complete" and s["status_reason"] is None
    assert s["figures_failed"] == {"fig16_ground_track": "OverflowError: a 1e308 cell"}
    assert not stale.exists() and "fig16_ground_track" not in s["files"]["figures"]
    assert len(s["files"]["figures"]) == len(rep.FIGURES) - 1
    assert all((out / p).is_file() for p in s["files"]["figures"].values())
    report = (out / "report.md").read_text()
    assert "## Figures that failed" in report and "fig16_ground_track: OverflowError" in report
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]


def test_a_signal_while_the_figures_are_drawn_keeps_the_numbers(tiny_study, tmp_path, monkeypatch):
    from parasim_jax.report import _study_report as rep

    result, data = tiny_study
    real = rep.plot_fit

    def plot_then_signal(*a, **k):
        fig = real(*a, **k)
        _deliver(signal.SIGTERM)
        return fig

    monkeypatch.setattr(rep, "plot_fit", plot_then_signal)
    out = tmp_path / "run"
    with StopSignals() as sig:
        rep.write_study_run(result, data, out, signals=sig)
    assert sig.received == ["SIGTERM"]
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and "figures" in s["status_reason"]
    order = list(rep.FIGURES)
    skipped = order[order.index("fig10_15_fit"):]
    assert {k: v for k, v in s["figures_failed"].items()} == {k: "skipped: interrupted" for k in skipped}
    assert list(s["files"]["figures"]) == order[:order.index("fig10_15_fit")]
    assert len(s["starts"]) == 2 and (out / "starts.csv").is_file() and (out / "report.md").is_file()


def test_study_interrupted_before_the_first_chunk_leaves_a_summary(short_data, tmp_path, monkeypatch):
    from parasim_jax.cli import run as cli
    from parasim_jax.estimate import _study

    def stop(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(_study, "_init_batch_compiling_chunk", stop)
    out = tmp_path / "run"
    rc = _no_escape(cli.main, ["--data", str(short_data[0]), "--starts", "2", "--iterations", "2", "--quiet",
                               "--output", str(out)])
    assert rc == 130
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and s["results"] is None and "before the first chunk" in s["reason"]


def _progress(buf: bytearray, pattern: bytes, proc, timeout: float) -> None:
    t0 = time.perf_counter()
    while not re.search(pattern, bytes(buf)):
        assert proc.poll() is None, f"the run ended early ({proc.returncode}): {bytes(buf)[-2000:]!r}"
        assert time.perf_counter() - t0 < timeout, f"no progress in {timeout} s: {bytes(buf)[-2000:]!r}"
        time.sleep(0.05)


@pytest.mark.slow  # a study in a fresh process (about 15 s cold); in the default suite the signal handling is
# tested in-process (test_stop_signals_... above) and so is the run folder an interrupt writes
# (test_study_cli.py::test_ctrl_c_writes_the_run_folder_of_the_iterations_done)
def test_sigterm_then_a_second_ctrl_c_mid_study_keep_the_finished_chunks(short_data, tmp_path):
    """What a batch scheduler or ``docker stop`` does, and an impatient second Ctrl-C: the
    subprocess writes its run folder from the iterations done and exits 130."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "parasim_jax.run", "--data", str(short_data[0]), "--starts", "2",
           "--iterations", "400", "--chunk-size", "1", "--output", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO,
                            env=dict(os.environ, MPLBACKEND="Agg"))
    buf = bytearray()

    def read():
        while chunk := proc.stderr.read1(4096):
            buf.extend(chunk)

    threading.Thread(target=read, daemon=True).start()
    try:
        _progress(buf, rb"SPSA x2:[^\r\n]*\| *([3-9]|\d\d+)/400", proc, timeout=400)  # a few chunks done
        proc.send_signal(signal.SIGTERM)
        time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        stdout = proc.stdout.read().decode()
        rc = proc.wait(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = bytes(buf).decode(errors="replace")
    assert rc == 130, (rc, stdout, err[-3000:])
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and s["status_reason"].startswith("SIGTERM during SPSA")
    assert 3 <= s["completed_iterations"] < 400 and len(s["starts"]) == 2
    assert all(st["final_cost"] is not None for st in s["starts"])
    assert (out / "starts.csv").is_file() and (out / "table1.csv").is_file() and (out / "report.md").is_file()
    assert "**Interrupted after" in (out / "report.md").read_text()
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    assert "interrupted SPSA (SIGTERM)" in err and "Traceback" not in err


# --- compare: the methods that finished are kept ------------------------------------------------


def _fake_compare(calls):
    """A stand-in for compare_methods: 'lm' finishes (made-up numbers on the real cost), any
    other method is interrupted."""
    from parasim_jax.estimate import _compare

    def fake(data, config, *, equivalents=None, **kw):
        calls.append((config.methods, equivalents))
        if config.methods != ("lm",):
            raise KeyboardInterrupt
        space, cost, z0, _ = _compare.study_setup(data, config.channels, config.n_starts, config.seed)
        n = config.n_starts
        run = _compare.MethodRun(
            method="lm", label=_compare.METHOD_LABELS["lm"], cost=np.tile([3.0, 2.0, 1.0], (n, 1)),
            evaluations=np.tile([1.0, 5.0, 9.0], (n, 1)), time_s=np.array([0.0, 0.1, 0.2]), compile_s=1.0,
            wall_s=1.3, z_final=np.asarray(z0), final_cost=np.linspace(1.0, 2.0, n), stop=["done"] * n, counts={})
        eq = {"t_eval_s": 0.01, "t_grad_s": 0.03, "t_jac_s": 0.05, "grad_equivalents": 3.0, "jac_equivalents": 5.0,
              "batch": n, "how": "made up"}
        return _compare.CompareResult(config=config, space=space, cost=cost, z0=np.asarray(z0), equivalents=eq,
                                      runs={"lm": run})

    return fake


def test_compare_interrupted_keeps_the_methods_that_finished(short_data, tmp_path, monkeypatch):
    from parasim_jax.cli import compare as cli
    from parasim_jax.estimate import _compare

    calls = []
    monkeypatch.setattr(_compare, "compare_methods", _fake_compare(calls))
    out = tmp_path / "run"
    (out / "figures").mkdir(parents=True)
    (out / "figures" / "compare.png").write_bytes(b"stale")
    rc = _no_escape(cli.main, ["--data", str(short_data[0]), "--methods", "lm,adam,lbfgs", "--starts", "2",
                               "--quiet", "--output", str(out)])
    assert rc == 130
    assert [c[0] for c in calls] == [("lm",), ("adam",)]
    assert calls[0][1] is None and calls[1][1]["how"] == "made up"  # the equivalents are measured once
    for name in ("compare.json", "summary.json"):
        s = json.loads((out / name).read_text())
        assert s["status"] == "interrupted" and s["methods_not_run"] == ["adam", "lbfgs"]
        assert list(s["methods"]) == ["lm"] and s["config"]["methods"] == ["lm"]
        assert list(s)[:5] == ["schema_version", "tool", "created_utc", "parasim_jax_version", "config"]
        assert s["tool"] == "python -m parasim_jax.compare"
    assert (out / "costs.csv").read_text().count("\nlm,") == 2
    assert (out / "figures" / "compare.png").read_bytes()[:4] == b"\x89PNG"
    assert "**Interrupted:" in (out / "compare.md").read_text()


# --- simulate --------------------------------------------------------------------------------


def test_simulate_keeps_the_numbers_when_a_figure_fails(tmp_path, monkeypatch, capsys):
    import parasim_jax.report as report
    from parasim_jax.cli import simulate as cli

    def bad(*a, **k):
        raise ValueError("no room for the states")

    monkeypatch.setattr(report, "plot_states", bad)
    out = tmp_path / "sim"
    (out / "figures").mkdir(parents=True)
    (out / "figures" / "states.png").write_bytes(b"stale")
    assert cli.main(["--duration", "3", "--output", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert tuple(s) == cli.SUMMARY_KEYS and s["run_status"] == "complete" and s["status"] == 0
    assert s["figures_failed"] == {"states": "ValueError: no room for the states"}
    assert not (out / "figures" / "states.png").exists() and "states" not in s["files"]["figures"]
    assert len((out / "trajectory.csv").read_text().splitlines()) == 1 + 31
    assert "states: ValueError" in (out / "report.md").read_text()


# --- ingest --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def log_file(tmp_path_factory):
    from . import _synthetic_log as syn

    path = tmp_path_factory.mktemp("log") / "synthetic.csv"
    syn.write_log(path)
    return path


def test_ingest_refuses_a_window_the_reader_would_refuse(log_file, tmp_path, capsys):
    from parasim_jax.cli import ingest as cli

    rc = cli.main([str(log_file), "--output", str(tmp_path / "o"), "--window", "80:85"])
    err = capsys.readouterr().err
    assert rc == 2 and f"at least {MIN_SAMPLES} per channel" in err and str(log_file) in err, err
    assert not (tmp_path / "o").exists()


def test_ingest_interrupted_keeps_the_dataset_or_says_so(log_file, tmp_path, monkeypatch, capsys):
    from parasim_jax import logs
    from parasim_jax.cli import ingest as cli
    from parasim_jax.logs._ingest import Ingested

    def stop(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(Ingested, "figure", stop)  # Ctrl-C while the figure is drawn
    out = tmp_path / "o"
    assert _no_escape(cli.main, [str(log_file), "--output", str(out)]) == 130
    rep = json.loads((out / "ingest.json").read_text())
    assert rep["status"] == "interrupted" and rep["figures_failed"] == {"ingest": "skipped: interrupted"}
    assert json.loads((out / "summary.json").read_text()) == rep
    assert len(ps.read_flight_data(out / "flight.csv")) == rep["flight"]["samples"]
    assert not (out / "figures" / "ingest.png").exists()

    monkeypatch.setattr(logs, "ingest", stop)  # Ctrl-C while the log is read
    assert _no_escape(cli.main, [str(log_file), "--output", str(out)]) == 130
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and "before the ingest finished" in s["reason"]
    assert not (out / "flight.csv").exists() and not (out / "ingest.json").exists()  # never two runs mixed
