"""``theta=`` of air_profile / force_profile (the start of their nominal fit) and diagnose's
profile stage passing its nominal estimate there.

The fits run on the hidden wind-shear flight's first 40 s with 4 knots and two components.
That ``theta=None`` leaves a profile bit-identical was checked outside the suite (an air and a
force profile's ``to_dict`` compared before and after the change).
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.data import read_flight_data, read_truth
from parasim_jax.diagnose._nonparametric import _check_theta
from parasim_jax.estimate._parameters import paper_parameters
from parasim_jax.estimate._study import first_samples
from parasim_jax.model._library import effect_library

DATA = Path(__file__).resolve().parents[1] / "data" / "hidden_effects"
FIT = dict(knots=4, components=("north", "east"), iterations=30, start="nominal")
_STOP = re.compile(r"; (\d+) steps, objective ([-+.\deE]+) -> ([-+.\deE]+)")


@pytest.fixture(scope="module")
def short():
    data = read_flight_data(DATA / "wind_shear.csv").subset(t_max=40.0)
    truth = read_truth(DATA / "wind_shear.truth.json")
    return data, {**truth["params"], **truth["y0"]}


@pytest.fixture(scope="module")
def from_nominal(short):
    return ps.air_profile(short[0], **FIT)


def _steps(stop: str) -> tuple[int, float, float]:
    """(steps, objective at the start, objective at the end) from a fit's stop message."""
    m = _STOP.search(stop)
    assert m, stop
    return int(m.group(1)), float(m.group(2)), float(m.group(3))


def test_bad_theta_is_refused_before_anything_compiles(short):
    data, truth = short
    names = paper_parameters(first_samples(data)).names
    t0 = time.perf_counter()
    cases = [
        (np.zeros(len(names) - 1), "must hold the 19 base parameters"),
        (np.zeros((1, len(names))), r"got shape \(1, 19\)"),
        ({**truth, "cd_ofset": 0.5}, r"unknown parameter name\(s\) \['cd_ofset'\]"),
        ({**truth, "cm_scale": float("nan")}, r"non-finite value\(s\) for \['cm_scale'\]"),
        (np.r_[np.full(len(names) - 1, 0.5), np.inf], rf"non-finite value\(s\) for \['{names[-1]}'\]"),
        ({"cd_scale": "big"}, "every value must be a number"),
        (["a"] * len(names), "vector of numbers"),
    ]
    for fn in (ps.air_profile, ps.force_profile):
        for bad, match in cases:
            with pytest.raises(ValueError, match=match):
                fn(data, theta=bad, iterations=2)
    assert time.perf_counter() - t0 < 10.0  # refused before any simulation


def test_a_mapping_and_a_vector_give_the_same_start(short):
    data, truth = short
    space = paper_parameters(first_samples(data))
    vec = _check_theta(truth, space)
    assert vec.shape == (len(space),)
    assert vec.tolist() == [float(truth[n]) for n in space.names]
    np.testing.assert_array_equal(_check_theta(list(vec), space), vec)
    partial = _check_theta({"cd_offset": 0.5}, space)  # missing names: the nominal values
    assert partial[space.index("cd_offset")] == 0.5
    others = [i for i, n in enumerate(space.names) if n != "cd_offset"]
    np.testing.assert_array_equal(partial[others], space.nominal[others])
    assert _check_theta(None, space) is None


@pytest.mark.slow  # two profile fits (about 21 s cold); the start's checks and its two forms run by default above
def test_a_previous_estimate_as_start_is_no_worse_and_shorter(short, from_nominal):
    data, _ = short
    a = from_nominal
    assert a.stops[0].startswith("nominal fit: ")
    b = ps.air_profile(data, theta=a.theta_nominal, **FIT)
    assert b.stops[0].startswith("nominal fit from the given theta: ")
    n_a, f0_a, f_a = _steps(a.stops[0])
    n_b, f0_b, f_b = _steps(b.stops[0])
    # the nominal fit starts where the previous one ended (the same objective: the same weights)
    assert f0_b == pytest.approx(f_a, rel=1e-5)
    assert f0_b < f0_a
    # ... so it can only go down, and it stops sooner than from the space's nominal values
    assert f_b <= f_a * (1 + 1e-5)
    assert n_b <= n_a
    assert b.cost_weights == a.cost_weights  # the PEM weights (Eqn 22) do not depend on theta
    # the profile ends no worse than without theta (a small tolerance: lambda and sigma differ)
    _, _, p_a = _steps(a.stops[1])
    _, _, p_b = _steps(b.stops[1])
    assert p_b <= p_a * 1.01
    assert b.cost_after <= a.cost_after * 1.01
    assert b.cost_before <= a.cost_before * (1 + 1e-6)


@pytest.mark.slow  # a second profile fit (14 s cold); the air profile's start is tested above, the same _fit_profile
def test_force_profile_starts_its_nominal_fit_at_theta(short, from_nominal):
    # the same nominal objective as the air profile's (data weights; a zero profile is no
    # effect), so it starts at the value the air profile's nominal fit ended on
    a = from_nominal
    _, _, f_a = _steps(a.stops[0])
    f = ps.force_profile(short[0], knots=4, components=("north", "east"), iterations=3, start="nominal",
                         theta=a.theta_nominal)
    assert f.stops[0].startswith("nominal fit from the given theta: ")
    n_f, f0_f, f_f = _steps(f.stops[0])
    assert f0_f == pytest.approx(f_a, rel=1e-5) and f_f <= f0_f and n_f <= 3


# diagnose(profiles=) passing its nominal estimate as theta: tests/test_diagnose_stages.py


@pytest.mark.slow  # the real air profile after a diagnosis (about a minute on a cold cache)
def test_diagnose_air_profile_starts_at_the_diagnosis_estimate(short, from_nominal):
    data, truth = short
    diag = ps.diagnose(data, effect_library(["wind_bias"]), theta=truth, iterations=3, top=1,
                       refit_all_significant=False, max_effects=0, hint=False, progress=False, warm_up=False,
                       profiles=("air",))
    prof = diag.air_profile
    assert prof.stops[0].startswith("nominal fit from the given theta: ")
    # the diagnosis's estimate fits the data far better than the space's nominal values
    assert _steps(prof.stops[0])[1] < 0.8 * _steps(from_nominal.stops[0])[1]
