"""Property-based tests (hypothesis) of the flight-data reader and writer, the run-folder JSON
writer and the cost (issue 19.7).

* any valid dataset (random times, channels, missing samples, wind) written and read back is
  the same dataset, to the bit;
* any one cell of a valid file replaced by arbitrary text, or any line cut short: the reader
  returns a dataset or raises a ``ValueError`` that names the file, and the row for a cell --
  never another exception;
* any nested result with NaN, inf or numpy scalars becomes strict JSON;
* the PEM cost at any point of the box is finite, non-negative and the sum of the squares of
  its residuals.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import parasim_jax as ps
from parasim_jax._io import clean_json
from parasim_jax.data._flightdata import MIN_SAMPLES, OUTPUT_NAMES, STANDARD_UNITS

CHANNELS = ("X", "Y", "Z", "Xdot", "Ydot", "Zdot")
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture], derandomize=True)
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False, width=64)


@st.composite
def datasets(draw):
    n = draw(st.integers(MIN_SAMPLES, 40))
    steps = draw(st.lists(st.floats(1e-3, 10.0, allow_nan=False), min_size=n - 1, max_size=n - 1))
    t = np.concatenate([[draw(st.floats(-100.0, 100.0))], np.zeros(n - 1)])
    t[1:] = t[0] + np.cumsum(steps)
    if not np.all(np.diff(t) > 0):  # a step lost to rounding far from 0
        t = np.arange(n, dtype=float)
    names = draw(st.lists(st.sampled_from(CHANNELS), min_size=1, max_size=6, unique=True))
    ch = {}
    for k in names:
        v = np.array(draw(st.lists(finite, min_size=n, max_size=n)))
        holes = draw(st.lists(st.integers(0, n - 1), max_size=max(0, n - MIN_SAMPLES), unique=True))
        v[holes] = np.nan
        ch[k] = v
    # every time row needs one channel present: fill the first channel there
    empty = np.all(np.isnan(np.stack(list(ch.values()), axis=1)), axis=1)
    first = names[0]
    ch[first][empty] = 0.0
    inputs = {}
    if draw(st.booleans()):
        inputs = {"wind_x": np.array(draw(st.lists(finite, min_size=n, max_size=n))),
                  "wind_y": np.array(draw(st.lists(finite, min_size=n, max_size=n)))}
    meta = {"name": draw(st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=20))}
    return ps.FlightData(t=t, channels=ch, inputs=inputs,
                         units={c: STANDARD_UNITS[c] for c in ("t", *ch, *inputs)}, metadata=meta)


@settings(max_examples=60, **SETTINGS)
@given(data=datasets())
def test_any_valid_dataset_round_trips_bit_for_bit(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("rt") / "flight.csv"
    ps.write_flight_data(data, path)
    back = ps.read_flight_data(path)
    np.testing.assert_array_equal(back.t, data.t)
    assert back.channel_names == data.channel_names and back.input_names == data.input_names
    for k in data.channels:
        np.testing.assert_array_equal(back.channels[k], data.channels[k])  # NaN where NaN
    for k in data.inputs:
        np.testing.assert_array_equal(back.inputs[k], data.inputs[k])
    assert back.metadata["name"] == data.metadata["name"]


GOOD = ps.read_flight_data(__import__("pathlib").Path(__file__).resolve().parents[1] / "data" / "synthetic_g12.csv")


@settings(max_examples=150, **SETTINGS)
@given(row=st.integers(0, 20), col=st.integers(0, 8), text=st.text(max_size=12))
def test_any_corrupted_cell_gives_a_clear_error_or_a_valid_read(tmp_path_factory, row, col, text):
    d = tmp_path_factory.mktemp("bad")
    csv_path, _ = ps.write_flight_data(GOOD, d / "flight.csv")
    lines = csv_path.read_text().split("\n")
    header = lines[0].split(",")
    cells = lines[1 + row].split(",")
    col = col % len(header)
    cells[col] = text
    lines[1 + row] = ",".join(cells)
    csv_path.write_text("\n".join(lines))
    try:
        back = ps.read_flight_data(csv_path)
    except ValueError as e:
        msg = str(e)
        assert str(csv_path) in msg, msg
        if text.strip() and "," not in text and "\n" not in text and "\r" not in text and '"' not in text:
            assert f"row {row + 1}" in msg or "time" in msg or "header" in msg, msg
    else:  # the text read as a number (or an empty channel cell as a missing sample)
        value = back.columns and (back.t[row] if header[col] == "t" else
                                  (back.channels.get(header[col], back.inputs.get(header[col])))[row])
        if text.strip():
            assert float(text) == value or (math.isnan(value) and not text.strip())
        else:
            assert header[col] in OUTPUT_NAMES and math.isnan(value)


@settings(max_examples=40, **SETTINGS)
@given(cut=st.integers(1, 200))
def test_a_file_cut_short_gives_a_clear_error_or_a_valid_read(tmp_path_factory, cut):
    d = tmp_path_factory.mktemp("cut")
    csv_path, _ = ps.write_flight_data(GOOD, d / "flight.csv")
    text = csv_path.read_text()
    csv_path.write_text(text[: len(text) * cut // 201])
    try:
        ps.read_flight_data(csv_path)
    except ValueError as e:
        assert str(csv_path) in str(e)


json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-2**62, 2**62), st.floats(width=64),
                      st.floats(width=32).map(np.float32), st.integers(-100, 100).map(np.int64), st.text(max_size=5))
json_tree = st.recursive(json_leaf, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                           st.dictionaries(st.text(max_size=4), kids, max_size=4),
                                                           st.tuples(kids, kids)), max_leaves=20)


@settings(max_examples=200, **SETTINGS)
@given(tree=json_tree)
def test_any_result_tree_becomes_strict_json(tree):
    text = json.dumps(clean_json(tree), allow_nan=False)  # raises on NaN/inf or a numpy scalar
    json.loads(text)


@pytest.fixture(scope="module")
def study_cost():
    from parasim_jax.estimate._study import study_setup

    import equinox as eqx

    space, cost, _, _ = study_setup(GOOD, CHANNELS, 1, 0)
    return space, eqx.filter_jit(cost.normalised), eqx.filter_jit(cost.normalised_residuals)


@settings(max_examples=8, **SETTINGS)
@given(z=st.lists(st.floats(0.0, 1.0), min_size=19, max_size=19))
def test_cost_is_finite_non_negative_and_the_sum_of_squares(study_cost, z):
    space, H, r = study_cost
    z = np.asarray(z)
    h, res = float(H(z)), np.asarray(r(z))
    assert math.isfinite(h) and h >= 0.0
    assert h == pytest.approx(float(np.sum(res * res)), rel=1e-12, abs=1e-300)
