"""The real-log notebook executes (log -> ingest -> fit -> diagnose; its claims are asserted in it)."""

import pytest

from .test_notebooks_and_cli import NB_DIR, _execute, venv_kernel  # noqa: F401 (the fixture)


def test_real_flight_log_notebook_executes(venv_kernel):  # noqa: F811
    import nbformat
    from nbclient.exceptions import CellExecutionError

    path = NB_DIR / "real_flight_log.ipynb"
    nb = nbformat.read(path, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), f"{path.name} is saved with outputs"
    try:
        _execute(nb, NB_DIR, venv_kernel)
    except CellExecutionError as e:
        pytest.fail(f"{path.name} failed:\n{e}")
