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
