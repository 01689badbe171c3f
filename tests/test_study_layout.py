"""Where the study's report lives (issue 21.3): numbers in the estimate layer, figures and the
run folder in report/, each rule once, and every old name still importable."""

import ast
from pathlib import Path

import numpy as np
import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "parasim_jax"

#: The public names of ``report/_study_report.py`` before the split, and where each lives now.
HOMES = {
    "parasim_jax.estimate._study": ("outlier_threshold",),
    "parasim_jax.estimate._xcorr": ("CrossCorrelation", "cross_correlation"),
    "parasim_jax.estimate._study_summary": (
        "model_theta", "median_model", "alpha_t_series", "effective_cd", "cost_history", "study_summary",
        "wind_error_xcorr"),
    "parasim_jax.report._study_plots": (
        "PARACHUTE_LENGTH_M", "plot_cost_histogram", "plot_fit", "plot_ground_track_fit", "plot_trajectory_3d_fit",
        "plot_errors", "plot_wind_error_xcorr", "plot_convergence"),
    "parasim_jax.report._study_report": (
        "SCHEMA_VERSION", "FIGURES", "SUMMARY_KEYS", "STARTS_CSV_FIXED", "TABLE1_CSV_COLUMNS",
        "IDENTIFIED_STD_RATIO", "RUN_FILES", "write_study_run"),
}


@pytest.mark.parametrize("home", sorted(HOMES))
def test_every_old_name_is_importable_from_report_study_report(home):
    import importlib

    from parasim_jax.report import _study_report as rep

    mod = importlib.import_module(home)
    for name in HOMES[home]:
        assert getattr(rep, name) is getattr(mod, name), name
        if callable(getattr(mod, name)) and not isinstance(getattr(mod, name), tuple):
            assert getattr(mod, name).__module__ == home, name  # defined there, not re-exported


def _imported(path: Path) -> set[str]:
    """The parasim_jax modules ``path`` imports (lazy imports included), as dotted names."""
    package = "parasim_jax." + ".".join(path.relative_to(PACKAGE).with_suffix("").parts[:-1])
    out = set()
    for n in ast.walk(ast.parse(path.read_text())):
        if isinstance(n, ast.ImportFrom) and n.level:
            base = package.rstrip(".").split(".")[: len(package.rstrip(".").split(".")) - n.level + 1]
            out.add(".".join(base + ([n.module] if n.module else [])))
        elif isinstance(n, ast.ImportFrom) and (n.module or "").startswith("parasim_jax"):
            out.add(n.module)
    return out


@pytest.mark.parametrize("module", ["_study.py", "_study_summary.py", "_xcorr.py"])
def test_the_study_numbers_import_neither_report_nor_diagnose(module):
    bad = {m for m in _imported(PACKAGE / "estimate" / module)
           if m.startswith(("parasim_jax.report", "parasim_jax.diagnose"))}
    assert not bad


def test_one_cross_correlation_for_the_study_and_the_diagnosis():
    from parasim_jax.diagnose import _stats
    from parasim_jax.estimate import _xcorr

    assert _stats.ccf is _xcorr.ccf
    rng = np.random.default_rng(5)
    u = np.cumsum(rng.standard_normal(300))
    e = rng.standard_normal(300) + 0.2 * u
    xc = _xcorr.cross_correlation(u, e, dt=0.5, max_lag=40)
    assert np.array_equal(xc.r, _xcorr.ccf(e, u, 40))  # the same numbers, bit for bit
    np.testing.assert_array_equal(xc.lags_s, 0.5 * np.arange(-40, 41))
