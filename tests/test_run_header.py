"""The run folders' header is made in one place (``_io.run_header``)."""

import re
from pathlib import Path

from parasim_jax._io import run_header, write_stopped_run
from parasim_jax._version import __version__

PACKAGE = Path(__file__).resolve().parents[1] / "parasim_jax"


def test_run_header_keys_and_values():
    h = run_header("python -m parasim_jax.run", 3)
    assert list(h) == ["schema_version", "tool", "created_utc", "parasim_jax_version"]
    assert h["schema_version"] == 3 and h["tool"] == "python -m parasim_jax.run"
    assert h["parasim_jax_version"] == __version__
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00", h["created_utc"])


def test_stopped_run_starts_with_the_header(tmp_path):
    s = write_stopped_run(tmp_path, "interrupted", "Ctrl-C", tool="t")
    assert list(s)[:4] == list(run_header("t"))


def test_no_writer_builds_the_header_by_hand():
    # the study (report/_study_report.py), the simulation (cli/simulate.py) and a stopped run
    # (_io.py) each wrote these keys themselves before; now only run_header does
    hits = [str(p.relative_to(PACKAGE)) for p in PACKAGE.rglob("*.py")
            if re.search(r'"created_utc":\s', p.read_text(encoding="utf-8"))]
    assert hits == ["_io.py"], hits


HEADER = ["schema_version", "tool", "created_utc", "parasim_jax_version"]


def test_every_writer_starts_with_the_header_then_its_own_keys(tmp_path, monkeypatch):
    # the descent, ingest and diagnosis writers on the least objects they take (no fit: the
    # figures fail, which each writer records and survives); the study's and the
    # simulation's summaries are checked against SUMMARY_KEYS where their runs are tested
    import json
    from types import SimpleNamespace

    import numpy as np

    from parasim_jax.data import FlightData
    from parasim_jax.logs._write import write_ingest
    from parasim_jax.report import _diagnose_report
    from parasim_jax.report._descent_report import write_descent_run

    fit = SimpleNamespace(data=SimpleNamespace(name="d"), summary=lambda: "fit", check={"message": "ok"},
                          cost_ratio=1.0, to_dict=lambda: {"weights": {"rule": "r", "sigma": {"Z": 1.0}}})
    s = write_descent_run(fit, tmp_path / "descent", tool="python -m parasim_jax.descent")
    on_disk = json.loads((tmp_path / "descent" / "descent.json").read_text())
    assert list(s) == list(on_disk) and list(s)[:7] == [*HEADER, "format", "version", "status"]
    assert (s["tool"], s["format"], s["version"]) == ("python -m parasim_jax.descent", "parasim_jax.descent", 1)

    def no_figure():
        raise RuntimeError("no figure")

    t = np.linspace(0.0, 1.1, 12)
    flight = FlightData(t=t, channels={"Z": -100.0 + t}, units={"t": "s", "Z": "m"})
    ing = SimpleNamespace(flight=flight, report={"window": {"name": "main"}}, figure=no_figure)
    r = write_ingest(ing, tmp_path / "ingest", tool="python -m parasim_jax.ingest")
    for name in ("ingest.json", "summary.json"):
        on_disk = json.loads((tmp_path / "ingest" / name).read_text())
        assert list(on_disk) == list(r) and list(r)[:7] == [*HEADER, "format", "version", "status"]
    assert (r["format"], r["version"], r["tool"]) == ("parasim_jax.ingest", 1, "python -m parasim_jax.ingest")

    monkeypatch.setattr(_diagnose_report, "diagnosis_markdown", lambda diag, truth=None: "")
    diag = SimpleNamespace(to_dict=lambda: {"dataset": "d"}, ranking=[], candidates={}, ladder=[], hint=None)
    d = _diagnose_report.write_diagnosis_run(diag, tmp_path / "diag", tool="python -m parasim_jax.diagnose")
    for name in ("diagnosis.json", "summary.json"):
        on_disk = json.loads((tmp_path / "diag" / name).read_text())
        assert list(on_disk) == list(d) and list(d)[:6] == [*HEADER, "dataset", "status"]
    assert d["tool"] == "python -m parasim_jax.diagnose"
    # called from Python, each names its function
    assert write_descent_run(fit, tmp_path / "d2")["tool"] == "parasim_jax.report.write_descent_run"
