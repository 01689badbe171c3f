"""The real-log notebook executes (log -> ingest -> fit -> diagnose; its claims are asserted in it)."""

from .test_notebooks_and_cli import NB_DIR, execute_notebook, venv_kernel  # noqa: F401 (the fixture)


def test_real_flight_log_notebook_executes(venv_kernel):  # noqa: F811
    execute_notebook(NB_DIR / "real_flight_log.ipynb", venv_kernel)
