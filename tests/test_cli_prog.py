"""Each CLI's usage line names it as the user started it: ``parasim-run`` as the console
command, ``python -m parasim_jax.run`` (or ``.cli.run``) with ``-m``, and the ``python -m``
name when ``main()`` is called from Python (argparse's own default would be the basename of
``sys.argv[0]``: ``run.py``, ``__main__.py``, or the name of whatever called ``main()``)."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from parasim_jax.cli._common import prog

PACKAGE = Path(__file__).resolve().parents[1] / "parasim_jax"

#: console command -> (its module in parasim_jax/cli, its python -m name)
CLIS = {
    "parasim-run": ("run", "parasim_jax.run"),
    "parasim-compare": ("compare", "parasim_jax.compare"),
    "parasim-simulate": ("simulate", "parasim_jax.simulate_cli"),
    "parasim-ingest": ("ingest", "parasim_jax.ingest"),
    "parasim-descent": ("descent", "parasim_jax.descent"),
    "parasim-diagnose": ("diagnose", "parasim_jax.diagnose"),
    "parasim-campaign": ("campaign", "parasim_jax.campaign"),
}


@pytest.mark.parametrize("argv0, expected", [
    ("/home/me/.venv/bin/parasim-run", "parasim-run"),  # the console command (what pip's script sets)
    ("parasim-run", "parasim-run"),
    ("/venv/Scripts/parasim-run.exe", "parasim-run"),  # Windows
    (str(PACKAGE / "run.py"), "python -m parasim_jax.run"),  # python -m parasim_jax.run
    (str(PACKAGE / "cli" / "run.py"), "python -m parasim_jax.cli.run"),  # python -m parasim_jax.cli.run
    ("/usr/lib/python3/site-packages/pytest/__main__.py", "python -m parasim_jax.run"),  # main() from elsewhere
    ("/home/me/.venv/bin/pytest", "python -m parasim_jax.run"),
    ("-c", "python -m parasim_jax.run"),
    ("", "python -m parasim_jax.run"),
])
def test_prog_of_the_study_cli(argv0, expected, monkeypatch):
    monkeypatch.setattr(sys, "argv", [argv0, "--help"])
    assert prog("parasim-run", "parasim_jax.run") == expected


def test_prog_of_a_package_main(monkeypatch):
    monkeypatch.setattr(sys, "argv", [str(PACKAGE / "diagnose" / "__main__.py")])
    assert prog("parasim-diagnose", "parasim_jax.diagnose") == "python -m parasim_jax.diagnose"


def test_prog_of_another_command_is_not_taken(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["/venv/bin/parasim-compare"])
    assert prog("parasim-run", "parasim_jax.run") == "python -m parasim_jax.run"


@pytest.mark.parametrize("command", sorted(CLIS))
def test_every_cli_names_itself(command, monkeypatch):
    module, dash_m = CLIS[command]
    build_parser = importlib.import_module(f"parasim_jax.cli.{module}").build_parser
    monkeypatch.setattr(sys, "argv", [f"/venv/bin/{command}"])
    assert build_parser().format_usage().startswith(f"usage: {command} ")
    monkeypatch.setattr(sys, "argv", ["/venv/bin/python"])
    assert build_parser().format_usage().startswith(f"usage: python -m {dash_m} ")


@pytest.mark.parametrize("module", ["parasim_jax.run", "parasim_jax.cli.simulate", "parasim_jax.diagnose"])
def test_python_m_usage_line(module):
    proc = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"usage: python -m {module} "), proc.stdout[:200]
