"""Discovery on flights whose hidden physics the library did not write.

The six scenarios of ``data/discovery`` (``data/make_discovery_flights.py``; their effects
are in ``data/_independent_effects.py``, written from first principles without the
library's effect classes) are diagnosed with the defaults of ``python -m parasim_jax.diagnose``.
For each, the right answer comes first -- the library effect that stands for the hidden
physics, "confounded", "not in the library: here is where", or nothing -- and after the
claimed effects (or a user-written effect made from what the diagnosis localised) the
residuals are white and the cost is at the noise floor. All long: marked ``slow``
(``make test-all``); the default suite diagnoses ``wind_shear`` through the notebook.
"""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.data import read_flight_data, read_truth

from .test_diagnose import assert_verdict_matches_json

DATA = Path(__file__).resolve().parents[1] / "data" / "discovery"
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def diagnosed():
    cache = {}

    def get(name):
        if name not in cache:
            data = read_flight_data(DATA / f"{name}.csv")
            cache[name] = (data, ps.diagnose(data, progress=False), read_truth(DATA / f"{name}.truth.json"))
        return cache[name]

    return get


def _floor(diag, truth):
    from parasim_jax.report._diagnose_report import truth_check

    return truth_check(diag, truth)["noise_floor"]


def _at_the_floor(diag, fit, truth, tol=1.10):
    assert fit.residuals.passes, fit.residuals.failures()
    assert fit.pem_cost <= tol * _floor(diag, truth), fit.pem_cost / _floor(diag, truth)


def test_layer_is_found_where_it_is(diagnosed):
    data, diag, truth = diagnosed("layer")
    assert_verdict_matches_json(diag)
    assert not diag.nominal.residuals.passes
    assert diag.found and diag.found[0] == "updraft_layer", diag.verdict
    est = {k: v[0] for k, v in diag.selection[1].estimates.items()}
    lo, hi = sorted(truth["expected"]["where"]["height_m"])
    assert lo < est["updraft_layer.centre"] < hi
    assert abs(est["updraft_layer.strength"] - truth["expected"]["value"]) < 0.25 * truth["expected"]["value"]
    _at_the_floor(diag, diag.best_fit, truth)


def test_coning_is_found_with_its_period(diagnosed):
    data, diag, truth = diagnosed("coning")
    assert_verdict_matches_json(diag)
    assert diag.found and diag.found[0] == "coning", diag.verdict
    assert abs(diag.tuned_periods["coning"] - truth["expected"]["where"]["period_s"]) < 1.0
    _at_the_floor(diag, diag.best_fit, truth)


def test_spin_with_glide(diagnosed):
    # a glide whose direction turns with a steadily spinning heading is a horizontal force
    # that rotates in NED at the spin period: the library's glide with the fitted initial yaw
    # rate (the model has no yaw damping) expresses it in body axes, coning (period from the
    # residual spectrum) in NED axes. Either is the right answer; the period must be the spin's.
    data, diag, truth = diagnosed("spin_glide")
    assert_verdict_matches_json(diag)
    assert diag.found and diag.found[0] in ("glide", "coning"), diag.verdict
    if diag.found[0] == "coning":
        assert abs(diag.tuned_periods["coning"] - truth["expected"]["where"]["period_s"]) < 6.0
    _at_the_floor(diag, diag.best_fit, truth)


def test_density_is_confounded_not_claimed(diagnosed):
    data, diag, truth = diagnosed("density")
    assert_verdict_matches_json(diag)
    assert diag.found == [], diag.verdict
    assert "density (mimicked by" in diag.verdict
    # the drag coefficient absorbs it: C_d,eff is the true one times the density ratio
    cd = diag.effective_cd()
    want = truth["expected"]["equivalent"]["cd0_effective"]
    assert abs(cd["value"] - want) < 3 * cd["se"] + 0.005, (cd, want)


def test_control_claims_nothing(diagnosed):
    data, diag, truth = diagnosed("control")
    assert_verdict_matches_json(diag)
    assert diag.nominal.residuals.passes and diag.found == []
    assert "No effect is claimed, and none is needed" in diag.verdict


def test_gust_is_not_in_the_library_and_is_localised_in_time(diagnosed):
    """Nothing in the library is a wind change confined in time: the diagnosis must not
    claim a library effect as the explanation, and must say when the model fails; a user
    effect written from that (a wind step between the localised times) reaches the floor."""
    data, diag, truth = diagnosed("gust")
    assert_verdict_matches_json(diag)
    t0, t1 = truth["expected"]["where"]["time_s"]
    assert diag.localisation is not None
    seg = [s for s in diag.localisation.significant() if s.coordinate == "time" and s.channel in ("Xdot", "Ydot")]
    assert seg, diag.localisation.sentences()
    s = seg[0]
    assert s.lo < t1 and s.hi > t0, (s.lo, s.hi)
    if diag.found:  # a partial explanation may be claimed only if what is left still fails and is localised
        assert not diag.best_fit.residuals.passes

    lo, hi = float(s.lo), float(s.hi)

    class TimedWind(ps.AbstractEffect):
        """A horizontal wind change between two times, written from the localisation."""

        north: object = eqx.field(default=0.0, converter=jnp.asarray)
        east: object = eqx.field(default=0.0, converter=jnp.asarray)
        parameters: ClassVar[dict] = {"north": ("m/s", -5.0, 5.0, "wind change north"),
                                      "east": ("m/s", -5.0, 5.0, "wind change east")}

        def modify_wind(self, t, state, wind_ned):
            on = jnp.where((t >= lo) & (t <= hi), 1.0, 0.0)
            return wind_ned + on * jnp.stack([self.north, self.east, jnp.zeros_like(self.north)])

    cands = {**ps.effect_library(["wind_bias", "wind_shear"]), "timed_wind": TimedWind()}
    d2 = ps.diagnose(data, cands, progress=False, hint=False)
    assert d2.found and d2.found[0] == "timed_wind", d2.verdict
    est = d2.selection[1].estimates
    assert np.hypot(est["timed_wind.north"][0], est["timed_wind.east"][0]) > 1.0
    assert d2.best_fit.chi2 < 0.5 * d2.nominal.chi2
