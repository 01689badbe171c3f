"""The notebooks execute, the CLI writes a complete run folder, and wind files are validated."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.data import load_wind_csv

REPO = Path(__file__).resolve().parents[1]
NB_DIR = REPO / "notebooks"
#: executed here; the real-log notebook (a few minutes of fitting) runs in test_real_log_notebook.py so
#: that the two pytest workers share the load
OWN_FILE = ("real_flight_log.ipynb",)
ALL_NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))
NOTEBOOKS = [p for p in ALL_NOTEBOOKS if p.name not in OWN_FILE]
DEFAULT_WIND = REPO / "data" / "default_wind.csv"


# --- notebooks ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def venv_kernel(tmp_path_factory):
    """A "python3" kernel spec that runs this interpreter, first on JUPYTER_PATH.

    jupyter_client already maps a spec's bare ``python`` to ``sys.executable``, but a user-
    or system-wide python3 spec with an absolute interpreter path would win over the venv's;
    registering our own spec first rules that out.
    """
    root = tmp_path_factory.mktemp("jupyter")
    spec_dir = root / "kernels" / "python3"
    spec_dir.mkdir(parents=True)
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (test venv)",
        "language": "python",
    }
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    mp = pytest.MonkeyPatch()
    mp.setenv("JUPYTER_PATH", os.pathsep.join([str(root), os.environ.get("JUPYTER_PATH", "")]).rstrip(os.pathsep))
    mp.delenv("MPLBACKEND", raising=False)  # the kernel's own inline backend, as a user's Jupyter has
    mp.setenv("PYDEVD_DISABLE_FILE_VALIDATION", "1")
    # The kernel keeps parasim_jax's default of one host device per core, as a user's has:
    # the diagnosis's work pool then runs a thread per core, and its threads share one
    # compiled program (on a CPU they all run on the first device). Until 2026-12-25 each
    # thread compiled its own copy, and the kernels ran with one device (the wind-shear
    # notebook took 88 s with one device and 98 s with two, from an empty compilation cache);
    # since then the two diagnosis notebooks take 113 s with two devices against 121 s with
    # one (run alone, one process, empty cache). Their numbers do not depend on it (a pooled
    # fit does not depend on the number of threads; batch_vmap equals vmap).
    yield "python3"
    mp.undo()


def _execute(nb, cwd: Path, kernel_name: str):
    import nbclient

    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name=kernel_name, resources={"metadata": {"path": str(cwd)}}, allow_errors=False
    )
    return client.execute()


def test_kernel_runs_this_venv(venv_kernel):
    nbformat = pytest.importorskip("nbformat")
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("import sys; print(sys.prefix)")])
    _execute(nb, NB_DIR, venv_kernel)
    out = "".join(o.get("text", "") for o in nb.cells[0].outputs if o.output_type == "stream").strip()
    assert out == sys.prefix, f"the python3 kernel runs {out!r}, not this interpreter's prefix {sys.prefix!r}"


def test_there_are_notebooks():
    assert NOTEBOOKS, f"no notebooks in {NB_DIR}"
    assert all((NB_DIR / n).is_file() for n in OWN_FILE)


def execute_notebook(path: Path, kernel_name: str) -> None:
    """Execute a saved, output-free notebook from its folder; a failing cell fails the test."""
    import nbformat
    from nbclient.exceptions import CellExecutionError

    nb = nbformat.read(path, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), f"{path.name} is saved with outputs"
    try:
        _execute(nb, NB_DIR, kernel_name)
    except CellExecutionError as e:
        pytest.fail(f"{path.name} failed:\n{e}")
    # the figures reach the reader: no module selected a non-interactive backend behind Jupyter's back
    images = sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert images > 0, f"{path.name} displayed no figure"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, venv_kernel):
    execute_notebook(path, venv_kernel)


# --- CLI ------------------------------------------------------------------------------------


def _run_cli(*args, cwd=None):
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run(
        [sys.executable, "-m", "parasim_jax.simulate_cli", *map(str, args)],
        capture_output=True, text=True, cwd=cwd or REPO, env=env, timeout=600,
    )


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    proc = _run_cli("--output", out, "--duration", "20")
    assert proc.returncode == 0, f"CLI failed ({proc.returncode}):\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    return out, proc


def test_cli_help_documents_every_option(capsys):
    """(In this process: a fresh one is about 3 s of imports; cli_run is the CLI's own process.)"""
    from parasim_jax.cli.simulate import main

    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for opt in ("--wind", "--output", "--duration", "--rate", "--altitude"):
        assert opt in out
    assert "default_wind.csv" in out


def test_cli_prints_where_it_wrote(cli_run):
    out, proc = cli_run
    lines = proc.stdout.strip().splitlines()
    assert lines[0] == f"wrote {out.resolve()}"
    assert len(lines) == 4, proc.stdout  # the folder + a 3-line summary
    assert "success" in lines[1]


def test_cli_summary_keys(cli_run):
    from parasim_jax.cli.simulate import SUMMARY_KEYS

    out, _ = cli_run
    s = json.loads((out / "summary.json").read_text())
    assert tuple(s) == SUMMARY_KEYS
    for key in ("system", "y0", "final_state", "landing_time_s", "descent_rate_m_s", "status_message",
                "wall_time_s", "compile_time_s"):
        assert key in s
    assert s["status"] == 0 and s["status_message"] == "success"
    assert list(s["y0"]) == list(ps.STATE_NAMES) and list(s["final_state"]) == list(ps.STATE_NAMES)
    np.testing.assert_allclose([s["y0"][n] for n in ps.STATE_NAMES],
                               [0, 0, 8.4, 0, 0, 0, 0, 0.05, 0, 0, 0, -1000.0], rtol=0, atol=0)
    assert s["system"]["mass"] == pytest.approx(1060.0, rel=1e-12)
    assert s["landing_time_s"] is None  # 20 s from 1,000 m does not reach the ground
    assert set(s["descent_rate_m_s"]) >= {"mean", "min", "max", "std"}
    assert 7.0 < s["descent_rate_m_s"]["mean"] < 10.0
    assert s["compile_time_s"] >= 0 and s["wall_time_s"] > 0
    assert s["inputs"]["wind_file"] == str(DEFAULT_WIND.resolve())


def test_cli_trajectory_csv(cli_run):
    out, _ = cli_run
    with open(out / "trajectory.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["t", *ps.OUTPUT_NAMES]
    assert len(rows) - 1 == 201  # 20 s at 10 Hz, both ends included
    data = np.array(rows[1:], dtype=float)
    np.testing.assert_allclose(data[:, 0], np.linspace(0, 20, 201), rtol=0, atol=1e-12)
    assert np.all(np.isfinite(data))


def test_cli_figures_and_report(cli_run):
    from parasim_jax.cli.simulate import FIGURES

    out, _ = cli_run
    for name in FIGURES:
        png = out / "figures" / f"{name}.png"
        assert png.is_file() and png.stat().st_size > 10_000, png
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    for name in FIGURES:
        assert f"(figures/{name}.png)" in report


def test_cli_rejects_duplicate_time(tmp_path):
    bad = tmp_path / "dup.csv"
    bad.write_text("t,wind_x,wind_y\n0,1,0\n5,1,0\n5,2,0\n10,2,0\n")
    proc = _run_cli("--wind", bad, "--output", tmp_path / "out", "--duration", "5")
    assert proc.returncode != 0
    assert "row 3" in proc.stderr and "duplicate" in proc.stderr and str(bad) in proc.stderr, proc.stderr


# --- load_wind_csv --------------------------------------------------------------------------


def _write(tmp_path, text, name="wind.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_load_default_wind_matches_table():
    wind = load_wind_csv(DEFAULT_WIND)
    assert isinstance(wind, ps.TimeTableWind)
    raw = np.loadtxt(DEFAULT_WIND, delimiter=",", skiprows=1)
    assert raw.shape == (31, 3)
    np.testing.assert_allclose(raw[:, 0], np.arange(0, 151, 5.0), rtol=0, atol=0)
    for t, wx, wy in raw[::7]:
        np.testing.assert_allclose(np.asarray(wind(t, np.zeros(3))), [wx, wy, 0.0], rtol=0, atol=1e-12)
    assert 1.5 < raw[:, 1].min() and raw[:, 1].max() < 5.5
    assert -3.5 < raw[:, 2].min() and raw[:, 2].max() < -0.5
    meta = json.loads(DEFAULT_WIND.with_suffix(".json").read_text())
    assert meta["columns"]["t"]["unit"] == "s" and meta["columns"]["wind_x"]["unit"] == "m/s"
    assert meta["generator"] == "data/make_default_wind.py" and isinstance(meta["seed"], int)


def test_load_optional_wind_z_and_extra_columns(tmp_path):
    p = _write(tmp_path, "note,t,wind_y,wind_x,wind_z\na,0,2,1,0.5\nb,10,2,1,0.5\n")
    wind = load_wind_csv(p)
    np.testing.assert_allclose(np.asarray(wind(5.0, np.zeros(3))), [1.0, 2.0, 0.5], rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "text, fragments",
    [
        ("t,wind_x\n0,1\n1,1\n", ["missing column", "'wind_y'"]),
        ("time,wind_x,wind_y\n0,1,0\n1,1,0\n", ["missing column", "'t'"]),
        ("t,wind_x,wind_y\n0,1,0\n5,nan,0\n", ["column 'wind_x'", "row 2", "NaN"]),
        ("t,wind_x,wind_y\n0,1,0\n5,1,inf\n", ["column 'wind_y'", "row 2"]),
        ("t,wind_x,wind_y\n0,1,0\n5,abc,0\n", ["column 'wind_x'", "row 2", "not a number"]),
        ("t,wind_x,wind_y\n0,1,0\n5,1,0\n5,2,0\n", ["column 't'", "duplicate", "row 3", "row 2"]),
        ("t,wind_x,wind_y\n0,1,0\n5,1,0\n4,2,0\n", ["column 't'", "backwards", "row 3"]),
        ("t,wind_x,wind_y\n0,1,0\n5,1\n", ["row 2", "fields"]),
        ("t,wind_x,wind_y\n0,1,0\n", ["at least 2"]),
        ("", ["empty"]),
    ],
    ids=["no-wind_y", "no-t", "nan", "inf", "text", "duplicate-time", "decreasing-time", "short-row",
         "one-row", "empty"],
)
def test_load_wind_csv_errors(tmp_path, text, fragments):
    p = _write(tmp_path, text)
    with pytest.raises(ValueError) as e:
        load_wind_csv(p)
    msg = str(e.value)
    assert str(p) in msg, msg
    for frag in fragments:
        assert frag in msg, f"{frag!r} not in {msg!r}"


def test_load_wind_csv_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_wind_csv(tmp_path / "nope.csv")


def test_importing_the_package_selects_no_matplotlib_backend():
    """Importing parasim_jax and its report modules leaves the user's backend alone (the CLIs
    choose Agg themselves, when they draw)."""
    code = ("import matplotlib; import parasim_jax, parasim_jax.report, parasim_jax.diagnose; "
            "import parasim_jax.report._localise_figure; print(matplotlib.get_backend())")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, MPLBACKEND="svg"))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().lower() == "svg", proc.stdout
