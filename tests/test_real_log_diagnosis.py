"""The bundled real log, diagnosed with the CLI's defaults (slow: about 2 minutes).

No truth is known for a real flight, so the test pins what the numbers beside each claim say:
the recorded-wind error first, then the library's circling canopy (``Coning``) at the period the
residual spectrum gives (25.5 s), each lowering chi2 by a large share and clear of "no effect";
the verdict and the JSON agree; what remains is reported as an oscillation with its period and
handed to a user-written effect, not claimed.
"""

from __future__ import annotations

import pytest

import parasim_jax as ps
from parasim_jax import datasets

from .test_diagnose import assert_verdict_matches_json

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def diag():
    ing = ps.ingest_log(datasets.path("logs/prometheus_2022_telemetrum.csv"))
    system = ps.read_system(datasets.path("logs/prometheus_2022_system.json"))
    return ps.diagnose(ing.flight, system=system, progress=False)


def test_the_wind_then_the_circling_canopy(diag):
    assert_verdict_matches_json(diag)
    assert diag.found[:2] == ["wind_bias", "coning"], diag.verdict
    assert abs(diag.tuned_periods["coning"] - 25.5) < 2.0
    wind, coning = diag.selection[1], diag.selection[2]
    assert wind.cost_reduction > 0.5 and coning.cost_reduction > 0.25
    assert coning.wald_p < 1e-6
    assert "Also missing: coning" in diag.verdict


def test_what_is_left_is_told_as_an_oscillation_not_claimed(diag):
    best = diag.best_fit
    assert not best.residuals.passes
    assert best.chi2 < 0.1 * diag.nominal.chi2
    assert "still oscillate" in diag.verdict and "AbstractEffect" in diag.verdict
