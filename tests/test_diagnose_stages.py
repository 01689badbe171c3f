"""diagnose() as a sequence of stage functions, and its ``profiles=`` option (the library-free
air / force profiles run after the search, attached to the Diagnosis and told in its verdict).

The run here is kept short: the hidden wind-shear flight's first 40 s, the current estimate
given (the truth, so no nominal fit), one candidate, a few LM steps, no selection, no hint.
Bit-identity of the stage split with the former one-function diagnose() was checked outside
the suite (a whole diagnosis compared field by field before and after the split).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.data import read_flight_data, read_truth
from parasim_jax.diagnose import _search
from parasim_jax.diagnose._models import CandidateModels
from parasim_jax.model._library import effect_library

DATA = Path(__file__).resolve().parents[1] / "data" / "hidden_effects"

#: diagnose's timings keys, in the order its stages run (``profiles`` only with profiles=)
STAGE_KEYS = ["setup", "nominal_fit", "score_tests_and_identifiability", "refits", "selection", "hint", "ladder",
              "periodicity_and_localisation"]


@pytest.fixture(scope="module")
def short():
    data = read_flight_data(DATA / "wind_shear.csv").subset(t_max=40.0)
    truth = read_truth(DATA / "wind_shear.truth.json")
    return data, {**truth["params"], **truth["y0"]}


def _quick(data, theta, one_thread=False, **kw):
    # one_thread: a search whose work pool has one thread (the suite's two test processes
    # already fill the cores, and a thread per device would compile the fits' programs once
    # per device; a pooled fit's result does not depend on the number of threads:
    # tests/test_diagnose.py)
    candidates = effect_library(["wind_bias"])
    search = CandidateModels(data, candidates, iterations=3, workers=1) if one_thread else None
    return ps.diagnose(data, candidates, search=search, theta=theta, iterations=3, top=1,
                       refit_all_significant=False, max_effects=0, hint=False, progress=False, warm_up=False, **kw)


def test_the_stages_are_functions():
    for name in ("_nominal_stage", "_score_stage", "_refit_stage", "_selection_stage", "_ladder_stage", "_finish",
                 "_profile_stage"):
        fn = getattr(_search, name)
        assert callable(fn) and fn.__doc__, name


def test_unknown_profiles_are_refused_before_any_work(short):
    data, theta = short
    t0 = time.perf_counter()
    for bad in (("bogus",), ("air", "wind")):
        with pytest.raises(ValueError, match="allowed values are \\['air', 'force'\\]"):
            _quick(data, theta, profiles=bad)
    no_z = dataclasses.replace(data, channels={k: v for k, v in data.channels.items() if k != "Z"},
                               units={k: v for k, v in data.units.items() if k != "Z"})
    with pytest.raises(ValueError, match="Z channel"):
        ps.diagnose(no_z, profiles=("air",), progress=False)
    with pytest.raises(ValueError, match="iterations >= 2"):
        ps.diagnose(data, profiles=("force",), iterations=1, progress=False)
    assert time.perf_counter() - t0 < 5.0  # refused before the search is built


class _FakeProfile:
    """Stands in for an AirProfile / ForceProfile where only the stage's wiring is tested (the
    profiles themselves are tested in test_nonparametric.py and, through diagnose, in the slow
    test below)."""

    def __init__(self, kind, kwargs):
        self.kind, self.kwargs = kind, kwargs

    def sentences(self):
        return [f"the {self.kind} profile's sentence."]

    def to_dict(self):
        return {"kind": self.kind}


@pytest.mark.slow  # 43-61 s of a whole short diagnosis; out of make test's 10 minutes
def test_profiles_run_after_the_search_are_timed_attached_and_told(short, monkeypatch):
    from parasim_jax.diagnose import _nonparametric

    seen = {}

    def fake(kind):
        def run(data, **kw):
            seen[kind] = (data, kw)
            return _FakeProfile(kind, kw)
        return run

    monkeypatch.setattr(_nonparametric, "air_profile", fake("air"))
    monkeypatch.setattr(_nonparametric, "force_profile", fake("force"))
    data, theta = short
    diag = _quick(data, theta, one_thread=True, profiles=("force", "air", "force"))
    assert list(diag.timings) == STAGE_KEYS + ["profiles", "total"]
    assert diag.timings["total"] == pytest.approx(sum(v for k, v in diag.timings.items() if k != "total"))
    assert sorted(seen) == ["air", "force"]
    for kind, (d, kw) in seen.items():  # the diagnosis's own data, base space, channels, model and iterations
        assert d is data
        assert kw["space"] is diag.search.base and tuple(kw["channels"]) == diag.channels
        assert kw["system"] is diag.search.cost.system and kw["atmosphere"] is diag.search.cost.atmosphere
        assert kw["iterations"] == 3
        nb = diag.search.n_base  # the start: the nominal estimate's base parameters, in base-space order
        assert diag.search.names[:nb] == diag.search.base.names
        np.testing.assert_array_equal(kw["theta"], np.asarray(diag.nominal.theta)[:nb])
    assert diag.air_profile.kind == "air" and diag.force_profile.kind == "force"
    for kind in ("air", "force"):
        assert f"the {kind} profile's sentence." in diag.verdict
    assert "Library-free next steps: ps.air_profile" not in diag.verdict
    d = json.loads(json.dumps(diag.to_dict()))
    assert d["air_profile"] == {"kind": "air"} and d["force_profile"] == {"kind": "force"}
    assert "profiles" in d["timings_s"]


@pytest.mark.slow  # the real air profile's fit: about a minute on a fresh clone (its programs compile)
def test_air_profile_is_attached_timed_and_told(short):
    data, theta = short
    diag = _quick(data, theta, profiles=("air",))
    assert list(diag.timings) == STAGE_KEYS + ["profiles", "total"]
    assert diag.timings["profiles"] > 0
    assert diag.timings["total"] == pytest.approx(sum(v for k, v in diag.timings.items() if k != "total"))
    prof = diag.air_profile
    assert isinstance(prof, ps.AirProfile) and diag.force_profile is None
    assert prof.components == ("north", "east", "up")
    assert tuple(prof.sigma) == diag.channels  # the diagnosis's channels
    sent = prof.sentences()
    assert sent and " ".join(sent) in diag.verdict
    assert "Library-free air-velocity profile" in diag.verdict
    d = json.loads(json.dumps(diag.to_dict()))
    assert d["air_profile"] == json.loads(json.dumps(prof.to_dict()))
    assert d["force_profile"] is None
    assert d["verdict"] == diag.verdict
    assert "profiles" in d["timings_s"]


def test_the_cli_passes_library_free_to_diagnose(tmp_path, monkeypatch):
    import importlib

    from parasim_jax.cli import diagnose as cli

    seen = {}

    def stop(*a, **k):  # the options reach diagnose; stop there (the interrupted path writes a summary)
        seen.update(k)
        raise KeyboardInterrupt

    monkeypatch.setattr(importlib.import_module("parasim_jax.diagnose._search"), "diagnose", stop)
    data = ps.datasets.path("hidden_effects/wind_shear.csv")
    rc = cli.main(["--data", str(data), "--quiet", "--library-free", "force", "--library-free", "air",
                   "--output", str(tmp_path / "d")])
    assert rc == 130 and seen["profiles"] == ("force", "air")
    with pytest.raises(SystemExit) as e:
        cli.build_parser().parse_args(["--library-free", "wind"])
    assert e.value.code == 2
