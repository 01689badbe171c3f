"""parasim_jax installed from a wheel (not the editable checkout) runs every CLI on its bundled data.

The wheel is built from a copy of the working tree (so no ``build/`` or stale files in the
repository) with this venv's setuptools and no network (``--no-build-isolation --no-index``),
installed with ``pip install --target`` into a temporary folder, and its console commands are
run from another temporary folder with only that folder on ``PYTHONPATH``: the repository is not
on the path, so the CLIs' default inputs must come from the package data
(:mod:`parasim_jax.datasets`).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from importlib import metadata
from pathlib import Path

import pytest

from parasim_jax import datasets

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
SCRIPTS = PYPROJECT["project"]["scripts"]  # console command -> "module:function"
DATA_FILES = sorted(p.relative_to(REPO / "data").as_posix() for p in (REPO / "data").rglob("*")
                    if p.is_file() and p.suffix in datasets.SUFFIXES and "__pycache__" not in p.parts)
# The setuptools that reads pyproject's `license = "MIT"` (a PEP 639 expression); older ones stop.
MIN_SETUPTOOLS = (77,)


def _setuptools_version():
    try:
        return tuple(int(v) for v in re.findall(r"\d+", metadata.version("setuptools"))[:2])
    except metadata.PackageNotFoundError:
        return None


def test_datasets_in_the_checkout():
    """In the checkout (editable install) the bundled files are the repository's data/ files."""
    assert datasets.root() == REPO / "data"
    assert datasets.files() == DATA_FILES
    assert datasets.path("synthetic_g12.csv") == REPO / "data" / "synthetic_g12.csv"
    assert datasets.path("logs/prometheus_2022_telemetrum.csv").is_file()
    with pytest.raises(FileNotFoundError, match=r"no bundled dataset 'nope\.csv'.*available: .*synthetic_g12\.csv"):
        datasets.path("nope.csv")
    with pytest.raises(FileNotFoundError):
        datasets.path("../pyproject.toml")  # only the listed files, nothing outside the folder


def test_every_cli_has_a_console_command():
    """Each module with a ``main()`` run under ``if __name__ == "__main__"`` is a console command's target
    (the ``python -m`` shims that import another module's main are covered by that module's command)."""
    targets = {t.split(":")[0] for t in SCRIPTS.values()}
    clis = set()
    for f in (REPO / "parasim_jax").rglob("*.py"):
        text = f.read_text()
        if re.search(r"^def main\(", text, re.M) and "__main__" in text:
            clis.add(".".join(f.relative_to(REPO).with_suffix("").parts))
    assert clis, "no CLI found"
    assert clis <= targets, f"CLIs without a [project.scripts] entry: {sorted(clis - targets)}"
    assert all(t.endswith(":main") for t in SCRIPTS.values())


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(site folder, console scripts folder, environment, working folder) of an installed wheel."""
    version = _setuptools_version()
    if version is None or version < MIN_SETUPTOOLS:
        pytest.skip(f"this venv's setuptools ({version}) cannot build the wheel; it needs >= "
                    f"{'.'.join(map(str, MIN_SETUPTOOLS))}: pip install 'setuptools>=77'")
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    for name in ("parasim_jax", "data"):
        shutil.copytree(REPO / name, src / name, ignore=ignore)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input", "-q"]
    subprocess.run([*pip, "wheel", str(src), "--no-deps", "--no-build-isolation", "--no-index",
                    "-w", str(tmp / "wheel")], check=True, capture_output=True, text=True, timeout=300, cwd=tmp)
    (wheel,) = (tmp / "wheel").glob("parasim_jax-*.whl")
    site = tmp / "site"
    subprocess.run([*pip, "install", "--no-deps", "--no-index", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, text=True, timeout=300, cwd=tmp)
    work = tmp / "work"  # neither the repository nor the install: where the commands run
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    env.update(PYTHONPATH=str(site), MPLBACKEND="Agg")
    return wheel, site, site / "bin", env, work


def _run(cmd, env, cwd, timeout=300):
    r = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=env, cwd=cwd, timeout=timeout)
    assert r.returncode == 0, f"{cmd} exited {r.returncode}\n--- stdout\n{r.stdout[-3000:]}\n--- stderr\n{r.stderr[-3000:]}"
    return r


def test_wheel_contents(installed):
    wheel = installed[0]
    names = set(zipfile.ZipFile(wheel).namelist())
    data = sorted(n.removeprefix("parasim_jax/_data/") for n in names
                  if n.startswith("parasim_jax/_data/") and not n.endswith(".py"))
    assert data == DATA_FILES  # every CSV/JSON/README/licence of data/, and nothing else but...
    scripts = {n for n in names if n.startswith("parasim_jax/_data/") and n.endswith(".py")}
    # ...data/'s generator scripts, which setuptools copies as modules of the listed package
    # parasim_jax._data (it cannot leave a package's .py files out); nothing imports them.
    assert scripts == {f"parasim_jax/_data/{p.name}" for p in (REPO / "data").glob("*.py")}
    code = {p.relative_to(REPO).as_posix() for p in (REPO / "parasim_jax").rglob("*.py") if "__pycache__" not in p.parts}
    missing = sorted(code - names)
    assert not missing, f"modules missing from the wheel (a package not in pyproject's [tool.setuptools] packages?): {missing}"
    assert "logs/LICENSE-RocketPy.txt" in data and "README.md" in data
    entry_points = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/entry_points.txt"))).decode()
    for command, target in SCRIPTS.items():
        assert f"{command} = {target}" in entry_points


def test_the_installed_package_is_imported(installed):
    _, site, _, env, work = installed
    code = ("import parasim_jax as ps; print(ps.__file__); print(ps.datasets.root()); "
            "print(ps.datasets.path('logs/prometheus_2022_telemetrum.csv')); print(len(ps.datasets.files()))")
    out = _run([sys.executable, "-c", code], env, work).stdout.split()
    assert Path(out[0]).is_relative_to(site), out
    assert Path(out[1]) == site / "parasim_jax" / "_data"
    assert Path(out[2]) == site / "parasim_jax" / "_data" / "logs" / "prometheus_2022_telemetrum.csv"
    assert int(out[3]) == len(DATA_FILES)


# Every console command's --help, in one process of the install: each entry point is loaded and
# called as pip's script wrapper calls it (sys.argv[0] the command's name), which saves a fresh
# process (about 3 s of imports) per command; test_a_console_script_runs runs one script itself.
_HELP_ALL = """
import contextlib, io, json, sys
from importlib.metadata import entry_points
out = {}
for ep in entry_points(group="console_scripts"):
    if ep.name in NAMES:
        buf = io.StringIO()
        sys.argv = [ep.name, "--help"]
        with contextlib.redirect_stdout(buf):
            try:
                ep.load()()
            except SystemExit as e:
                assert e.code in (0, None), (ep.name, e.code)
        out[ep.name] = {"value": ep.value, "help": buf.getvalue()}
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def helps(installed):
    _, _, _, env, work = installed
    return json.loads(_run([sys.executable, "-c", _HELP_ALL.replace("NAMES", repr(sorted(SCRIPTS)))], env, work).stdout)


@pytest.mark.parametrize("command", sorted(SCRIPTS))
def test_console_command_help(installed, helps, command):
    _, site, bin_dir, env, work = installed
    assert (bin_dir / command).is_file(), f"pip installed no {command} script"
    assert helps[command]["value"] == SCRIPTS[command]  # the entry point the script calls
    out = helps[command]["help"]
    assert out.startswith(f"usage: {command} "), out[:200]  # the usage line names the command run
    if command in ("parasim-run", "parasim-compare", "parasim-descent", "parasim-diagnose", "parasim-simulate"):
        assert str(site / "parasim_jax" / "_data") in out.replace("\n", "").replace(" ", ""), out  # default inputs


def test_a_console_script_runs(installed):
    """pip's script wrapper itself, for one command."""
    _, site, bin_dir, env, work = installed
    out = _run([bin_dir / "parasim-run", "--help"], env, work).stdout
    assert out.startswith("usage: parasim-run "), out[:200]


def test_python_m_runs_installed(installed):
    """``python -m parasim_jax.diagnose`` (a package's __main__) still runs from the install."""
    _, site, _, env, work = installed
    out = _run([sys.executable, "-m", "parasim_jax.diagnose", "--help"], env, work).stdout
    assert out.startswith("usage: python -m parasim_jax.diagnose "), out[:200]


def test_simulate_on_the_bundled_wind(installed):
    """The simulate CLI with its default wind (package data), a short flight."""
    _, site, bin_dir, env, work = installed
    _run([bin_dir / "parasim-simulate", "--duration", "4", "--rate", "2", "--output", "sim"], env, work)
    summary = json.loads((work / "sim" / "summary.json").read_text())
    assert summary["inputs"]["wind_file"] == str(site / "parasim_jax" / "_data" / "default_wind.csv")
    rows = (work / "sim" / "trajectory.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 4 * 2 + 1  # header + duration * rate + 1 samples


def test_ingest_the_bundled_log(installed):
    """The ingest CLI on the installed copy of the bundled real-log excerpt."""
    _, site, bin_dir, env, work = installed
    log = site / "parasim_jax" / "_data" / "logs" / "prometheus_2022_telemetrum.csv"  # datasets.path(...)
    _run([bin_dir / "parasim-ingest", log, "--output", "ingest"], env, work)
    assert json.loads((work / "ingest" / "ingest.json").read_text())["status"] == "complete"
    for name in ("flight.csv", "flight.json", "ingest.json"):
        assert (work / "ingest" / name).is_file()


@pytest.mark.slow
def test_descent_on_the_bundled_log(installed):
    """The descent CLI with no data options: the bundled log and system description (about 45 s)."""
    _, site, bin_dir, env, work = installed
    _run([bin_dir / "parasim-descent", "--starts", "1", "--iterations", "2", "--quiet", "--output", "descent"],
         env, work, timeout=600)
    assert (work / "descent" / "descent.json").is_file()
