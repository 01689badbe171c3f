"""Regression tests for the classes of ``benchmarks/reliability.py`` that came out lost or silent
and were fixed (the others are covered by tests/test_cli_safety.py and tests/test_study_cli.py):

* JSON options too deeply nested, and huge requests, of descent, simulate_cli, diagnose and
  ingest: tracebacks (or a descent running on past 3 minutes) before, exit 2 naming the option
  and the file now;
* one 1e308 cell: it overflowed the spike rule (the fit then ran on inf costs); in a logger's
  file it broke the event detection with a misleading message;
* descent and diagnose interrupted: a traceback (descent) and a nominal fit thrown away
  (diagnose) before;
* a Ctrl-C that lands in a garbage-collector callback (JAX has one): Python swallowed the
  KeyboardInterrupt ("Exception ignored in _xla_gc_callback") and the run went on to the end.

All in-process, before any fit (or with the fit replaced), a few seconds in all.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import parasim_jax as ps

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "data" / "synthetic_g12.csv"
LOG = REPO / "data" / "logs" / "prometheus_2022_telemetrum.csv"
DEEP = b"[" * 200_000 + b"]" * 200_000


def _exit_2(main, argv, capsys, *words):
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert e.value.code == 2, err
    line = err.strip().splitlines()[-1]
    for w in words:
        assert str(w) in line, (w, line)
    return line


@pytest.mark.parametrize("cli, args, option", [
    ("descent", ["--data", DATA, "--quiet"], "--system"),
    ("simulate", ["--duration", "2"], "--system"),
    ("simulate", ["--duration", "2"], "--atmosphere"),
    ("diagnose", ["--data", DATA, "--quiet"], "--estimate"),
    ("ingest", [LOG], "--mapping"),
], ids=["descent-system", "simulate-system", "simulate-atmosphere", "diagnose-estimate", "ingest-mapping"])
def test_a_deeply_nested_json_option_exits_2_naming_it_and_the_file(cli, args, option, tmp_path, capsys):
    import importlib

    f = tmp_path / "deep.json"
    f.write_bytes(DEEP)
    main = importlib.import_module(f"parasim_jax.cli.{cli}").main
    _exit_2(main, [*args, option, f, "--output", tmp_path / "out"], capsys, option, f, "nested too deeply")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("cli, args, option", [
    ("descent", ["--data", DATA, "--quiet"], "--system"),
    ("simulate", ["--duration", "2"], "--atmosphere"),
    ("diagnose", ["--data", DATA, "--quiet"], "--estimate"),
    ("ingest", [LOG], "--mapping"),
], ids=["descent-system", "simulate-atmosphere", "diagnose-estimate", "ingest-mapping"])
def test_an_oversized_json_option_is_refused_unread_naming_it_and_the_file(cli, args, option, tmp_path, capsys):
    import importlib
    import time

    from parasim_jax._csv import MAX_JSON_BYTES

    f = tmp_path / "big.json"
    f.write_bytes(b"{" + b" " * MAX_JSON_BYTES + b"}")  # valid JSON, one byte over the limit
    main = importlib.import_module(f"parasim_jax.cli.{cli}").main
    t0 = time.perf_counter()
    _exit_2(main, [*args, option, f, "--output", tmp_path / "out"], capsys, option, f, "MiB")
    assert time.perf_counter() - t0 < 5.0
    assert not (tmp_path / "out").exists()


def test_an_oversized_sidecar_or_truth_file_is_refused_naming_it(tmp_path):
    import shutil

    from parasim_jax._csv import MAX_JSON_BYTES

    for suffix, read in ((".json", ps.read_flight_data), (".truth.json", None)):
        stem = tmp_path / "flight"
        shutil.copy(DATA, stem.with_suffix(".csv"))
        shutil.copy(Path(DATA).with_suffix(".json"), stem.with_suffix(".json"))
        big = Path(str(stem) + suffix)
        big.write_bytes(b"{" + b" " * MAX_JSON_BYTES + b"}")
        with pytest.raises(ValueError, match="MiB") as e:
            if read is not None:
                read(stem.with_suffix(".csv"))
            else:
                ps.read_truth(big)
        assert str(big) in str(e.value)


@pytest.mark.parametrize("cli, args, words", [
    ("diagnose", ["--seed", "1" + "0" * 19], ["--seed", "<="]),
    ("diagnose", ["--starts", "1000000000"], ["--starts/--iterations", "GiB of memory"]),
    ("descent", ["--starts", "1000000000", "--iterations", "1000000000"], ["--starts/--iterations", "GiB of memory"]),
], ids=["diagnose-seed", "diagnose-huge", "descent-huge"])
def test_huge_requests_of_diagnose_and_descent_are_refused_before_any_work(cli, args, words, tmp_path, capsys):
    import importlib

    main = importlib.import_module(f"parasim_jax.cli.{cli}").main
    _exit_2(main, ["--data", DATA, "--quiet", *args, "--output", tmp_path / "out"], capsys, *words)
    assert not (tmp_path / "out").exists()


def test_diagnose_estimate_naming_an_unknown_parameter_is_refused_with_the_option(tmp_path, capsys):
    from parasim_jax.cli import diagnose as cli

    f = tmp_path / "est.json"
    f.write_text(json.dumps({"cd_scale": 0.3, "nonsense": 1.0}))
    _exit_2(cli.main, ["--data", DATA, "--quiet", "--estimate", f, "--output", tmp_path / "out"], capsys,
            "--estimate", f, "'nonsense'", "cd_scale")


def test_a_1e308_cell_is_a_spike_and_a_1e308_pressure_is_refused_with_its_row(tmp_path):
    from parasim_jax.data import check_plausibility, mask_spikes
    from parasim_jax.logs import read_raw_log

    d = ps.read_flight_data(DATA)
    z = np.array(d.channels["Z"])
    z[50] = 1e308
    bad = ps.FlightData(t=d.t, channels={**d.channels, "Z": z}, inputs=dict(d.inputs), units=dict(d.units))
    r = check_plausibility(bad, source="f.csv")
    assert r.spikes == {"Z": (50,)}, r.summary()  # was: no spike (overflow), 'beyond_limit' and 'below_datum'
    assert "row 51" in r.summary() and [f.kind for f in r.findings] == ["spike"]
    assert np.isnan(mask_spikes(bad, r).channels["Z"][50])
    lines = LOG.read_bytes().split(b"\n")
    fields = lines[3000].split(b",")
    fields[8] = b"1e308"  # the pressure
    lines[3000] = b",".join(fields)
    (tmp_path / "log.csv").write_bytes(b"\n".join(lines))
    with pytest.raises(ValueError, match=r"log\.csv: column 'pressure', row 3000: 1e\+308 Pa is not an air pressure"):
        read_raw_log(tmp_path / "log.csv")


def test_descent_and_diagnose_interrupted_keep_what_finished(tmp_path, monkeypatch):
    import importlib

    from parasim_jax.cli import descent as descent_cli, diagnose as diagnose_cli

    def stop(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(importlib.import_module("parasim_jax.estimate._descent"), "fit_descent", stop)
    out = tmp_path / "descent"
    (tmp_path / "g12.json").write_text(json.dumps({"preset": "G12"}))
    assert descent_cli.main(["--data", str(DATA), "--system", str(tmp_path / "g12.json"), "--quiet",
                             "--output", str(out)]) == 130  # was: a KeyboardInterrupt traceback
    s = json.loads((out / "descent.json").read_text())
    assert s["status"] == "interrupted" and s["results"] is None

    names = ps.paper_parameters(ps.read_flight_data(DATA)).names

    def after_the_nominal_fit(*a, finished=None, **k):
        finished["nominal_theta"] = {n: 0.5 for n in names}
        raise KeyboardInterrupt

    monkeypatch.setattr(importlib.import_module("parasim_jax.diagnose._search"), "diagnose", after_the_nominal_fit)
    out = tmp_path / "diag"
    assert diagnose_cli.main(["--data", str(DATA), "--quiet", "--output", str(out)]) == 130
    s = json.loads((out / "diagnosis.json").read_text())
    assert s["status"] == "interrupted" and "--estimate" in s["reason"]
    assert s["extra"]["finished"]["nominal_theta"] == {n: 0.5 for n in names}  # was: results None, the fit lost
    assert json.loads((out / "nominal_estimate.json").read_text()) == {n: 0.5 for n in names}


def test_a_signal_swallowed_in_a_gc_callback_is_raised_again():
    import gc
    import os
    import signal
    import time

    from parasim_jax._interrupt import StopSignals

    fired = []

    def callback(phase, info):  # the handler runs inside the callback, where Python cannot raise
        if phase == "start" and not fired:
            fired.append(phase)
            os.kill(os.getpid(), signal.SIGINT)
            sum(i for i in range(1000))

    before = signal.getsignal(signal.SIGINT)  # default_int_handler; SIG_IGN in a shell's background job
    gc.callbacks.append(callback)
    try:
        with StopSignals() as sig, pytest.raises(KeyboardInterrupt, match="SIGINT"):
            gc.collect()
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < 5:  # the run going on: it must stop here
                sum(range(100))
    finally:
        gc.callbacks.remove(callback)
    assert fired and sig.received == ["SIGINT"]
    assert signal.getsignal(signal.SIGINT) is before  # the handler the run found is put back
