"""FlightData, its CSV + JSON-sidecar files, and the seeded synthetic flight tests."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.data import (
    PAPER_BOUNDS,
    PAPER_CHANNELS,
    FlightData,
    GPSNoise,
    gauss_markov,
    make_synthetic_flight,
    noise_floor,
    read_flight_data,
    read_truth,
    true_params,
    true_wind,
    true_y0,
    write_flight_data,
    write_truth,
)

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "data" / "synthetic_g12.csv"


def _clean(truth, ts, wind=None):
    """The noise-free trajectory, rebuilt from the truth alone (same solver settings)."""
    s = truth["solver"]
    assert s["solver"] == "Tsit5"
    traj = ps.simulate(
        ps.G12(), true_y0(truth), ts, params=true_params(truth), wind=true_wind(truth) if wind is None else wind,
        rtol=s["rtol"], atol=s["atol"], max_steps=s["max_steps"],
    )
    assert bool(traj.success), traj.message()
    return {c: np.asarray(traj[c]) for c in ps.OUTPUT_NAMES}


@pytest.fixture(scope="module")
def flight_seed1():
    return make_synthetic_flight(seed=1)


# --- FlightData ------------------------------------------------------------------------------


def _small(n=5, **kw):
    rng = np.random.default_rng(0)
    t = np.arange(n) * 0.5
    channels = {c: rng.normal(size=n) for c in ("Zdot", "X", "theta")}  # deliberately out of order
    inputs = {"wind_y": rng.normal(size=n), "wind_x": rng.normal(size=n)}
    args = dict(t=t, channels=channels, inputs=inputs, metadata={"name": "small", "rate_hz": 2.0})
    args.update(kw)
    return FlightData.from_arrays(**args)


def test_flightdata_views_and_methods():
    d = _small(n=9)
    assert d.channel_names == ("X", "Zdot", "theta") and d.input_names == ("wind_x", "wind_y")
    assert d.columns == ("t", "X", "Zdot", "theta", "wind_x", "wind_y")
    assert len(d) == 9 and d.duration == pytest.approx(4.0, abs=1e-15) and d.rate_hz == pytest.approx(2.0, rel=1e-12)
    m = d.measurements(["theta", "X"])
    assert m.shape == (9, 2)
    np.testing.assert_array_equal(m[:, 0], d.channels["theta"])
    assert d.measurements().shape == (9, 3)
    with pytest.raises(ValueError, match=r"\['Y'\] not measured"):
        d.measurements(["X", "Y"])
    w = d.wind()
    assert isinstance(w, ps.TimeTableWind)
    np.testing.assert_allclose(np.asarray(w(d.t[3], np.zeros(3))), [d.inputs["wind_x"][3], d.inputs["wind_y"][3], 0.0],
                               rtol=0, atol=1e-12)
    still = FlightData.from_arrays(d.t, {"X": d.channels["X"]}).wind()
    np.testing.assert_array_equal(np.asarray(still(1.3, np.zeros(3))), np.zeros(3))
    with pytest.raises(ValueError):  # read-only arrays
        d.channels["X"][0] = 1.0
    r = repr(d)
    assert "small" in r and "9 samples" in r and "X, Zdot, theta" in r and "wind_x" in r
    summary = d.summary()
    assert "theta" in summary and "rad" in summary and "wind_y" in summary
    sub = d.subset(t_max=3.0, every=2)
    np.testing.assert_array_equal(sub.t, [0.0, 1.0, 2.0, 3.0])
    np.testing.assert_array_equal(sub.channels["Zdot"], d.channels["Zdot"][[0, 2, 4, 6]])
    assert sub.metadata["rate_hz"] == 1.0 and sub.metadata["subset"]["every"] == 2
    with pytest.raises(ValueError, match="leaves 1 sample"):
        d.subset(t_max=0.2)


@pytest.mark.parametrize(
    "change, fragments",
    [
        (lambda a: a["channels"].update(X=np.zeros(4)), ["'X'", "4 samples", "t has 5", "mismatched"]),
        # NaN in a channel is a missing sample (multi-rate data); in an input it is an error
        (lambda a: a["inputs"]["wind_y"].__setitem__(3, np.nan), ["'wind_y'", "index 3", "non-finite"]),
        (lambda a: a["inputs"]["wind_x"].__setitem__(1, np.inf), ["'wind_x'", "index 1", "non-finite"]),
        (lambda a: a["channels"]["Zdot"].__setitem__(2, -np.inf), ["'Zdot'", "index 2", "non-finite"]),
        (lambda a: a["channels"]["X"].__setitem__(slice(1, None), np.nan), ["'X'", "1 sample(s) present", "at least 2"]),
        (lambda a: [a["channels"][c].__setitem__(4, np.nan) for c in ("Zdot", "X", "theta")],
         ["no channel is present at index 4"]),
        (lambda a: a.update(t=np.array([0.0, 1.0, np.nan, 2.0, 3.0])), ["'t'", "index 2", "non-finite"]),
        (lambda a: a.update(t=np.array([0.0, 1.0, 1.0, 2.0, 3.0])), ["duplicate time", "index 2", "index 1"]),
        (lambda a: a.update(t=np.array([0.0, 1.0, 2.0, 1.5, 3.0])), ["backwards", "index 3"]),
        (lambda a: a["channels"].update(altitude=np.zeros(5)), ["unknown channel", "'altitude'"]),
        (lambda a: a["inputs"].update(gust=np.zeros(5)), ["unknown input", "'gust'"]),
        (lambda a: a["units"].pop("theta"), ["missing unit", "'theta'"]),
        (lambda a: a["units"].update(X="ft"), ["'X'", "'ft'", "'m'"]),
        (lambda a: a["units"].update(psi="rad"), ["'psi'", "not in the data"]),
        (lambda a: a["inputs"].pop("wind_y"), ["'wind_x' and 'wind_y'"]),
        (lambda a: a["metadata"].update(bad=np.float32(1.0)), ["JSON-serialisable"]),
        (lambda a: a.update(channels={}, units={"t": "s", "wind_x": "m/s", "wind_y": "m/s"}), ["no measured channels"]),
    ],
    ids=["length", "nan-input", "inf", "inf-channel", "one-sample-channel", "empty-row", "nan-time", "duplicate-time", "decreasing-time", "unknown-channel", "unknown-input",
         "missing-unit", "non-si-unit", "extra-unit", "half-wind", "metadata", "no-channels"],
)
def test_flightdata_validation(change, fragments):
    d = _small()
    args = dict(
        t=d.t.copy(), channels={k: v.copy() for k, v in d.channels.items()},
        inputs={k: v.copy() for k, v in d.inputs.items()}, units=dict(d.units), metadata=dict(d.metadata),
    )
    change(args)
    with pytest.raises(ValueError) as e:
        FlightData(**args)
    for frag in fragments:
        assert frag in str(e.value), f"{frag!r} not in {str(e.value)!r}"


def test_flightdata_needs_two_samples():
    with pytest.raises(ValueError, match="at least 2 samples"):
        FlightData.from_arrays([0.0], {"X": [1.0]})


# --- files -----------------------------------------------------------------------------------


def test_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(7)
    n = 40
    t = np.cumsum(rng.uniform(0.01, 0.3, n)) + 1e-3
    channels = {c: rng.normal(scale=10.0 ** rng.integers(-8, 8), size=n) for c in ps.OUTPUT_NAMES}
    channels["X"][:4] = [0.1, -0.0, 1e-300, math.pi]
    inputs = {c: rng.normal(size=n) for c in ("wind_x", "wind_y", "wind_z")}
    meta = {"name": "rt", "nested": {"list": [1, 2.5, "x"], "none": None}, "rate_hz": 3.3}
    d = FlightData.from_arrays(t, channels, inputs, meta)
    csv_path, json_path = write_flight_data(d, tmp_path / "flight.csv")
    assert (csv_path.name, json_path.name) == ("flight.csv", "flight.json")
    assert csv_path.read_text().splitlines()[0] == ",".join(["t", *ps.OUTPUT_NAMES, "wind_x", "wind_y", "wind_z"])
    for p in (csv_path, json_path):  # either file names the dataset
        back = read_flight_data(p)
        assert back.columns == d.columns and back.units == d.units and back.metadata == d.metadata
        for c in d.columns:
            np.testing.assert_array_equal(back.column(c), d.column(c))  # bit for bit
    assert str(np.signbit(read_flight_data(csv_path).channels["X"][1])) == "True"
    side = json.loads(json_path.read_text())
    assert side["format"] == "parasim_jax.flightdata" and side["version"] == 1
    assert side["channels"] == list(ps.OUTPUT_NAMES) and side["inputs"] == ["wind_x", "wind_y", "wind_z"]
    assert b"pickle" not in csv_path.read_bytes()


def _multirate(n=41, seed=3):
    """Z at every sample, X/Y every 10th, Zdot every 5th (a baro + GPS log on one grid)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.1
    ch = {c: rng.normal(scale=100.0, size=n) for c in ("X", "Y", "Z", "Zdot")}
    for c, every in (("X", 10), ("Y", 10), ("Zdot", 5)):
        ch[c][np.arange(n) % every != 0] = np.nan
    inputs = {"wind_x": rng.normal(size=n), "wind_y": rng.normal(size=n)}
    return FlightData.from_arrays(t, ch, inputs, {"name": "multirate"})


def test_multirate_views():
    d = _multirate()
    assert d.is_multirate and not _small().is_multirate
    assert d.n_samples("X") == 5 and d.n_samples("Zdot") == 9 and d.n_samples("Z") == 41
    np.testing.assert_array_equal(d.sample_times("X"), d.t[::10])
    np.testing.assert_array_equal(d.mask("Zdot"), np.arange(41) % 5 == 0)
    m = d.masks(("Zdot", "X"))
    assert m.shape == (41, 2) and m.dtype == bool
    np.testing.assert_array_equal(m[:, 1], d.mask("X"))
    y = d.measurements(("X", "Z"))
    np.testing.assert_array_equal(np.isnan(y), ~d.masks(("X", "Z")))
    np.testing.assert_allclose(d.rate_hz, 10.0, rtol=1e-12)
    np.testing.assert_allclose(d.channel_rate_hz("X"), 1.0, rtol=1e-12)
    np.testing.assert_allclose(d.channel_rate_hz("Zdot"), 2.0, rtol=1e-12)
    assert d.first_sample(("X", "Z")) == {"X": float(d.channels["X"][0]), "Z": float(d.channels["Z"][0])}
    shifted = d.subset(every=1, t_max=3.95)  # rows 0..39
    assert shifted.n_samples("X") == 4 and shifted.is_multirate
    assert "X (5)" in repr(d) and "Zdot (9)" in repr(d) and "multi-rate" in repr(d)
    assert "5 samples at 1 Hz" in d.summary() and "41 samples at 10 Hz" in d.summary()
    assert "samples at" not in _small().summary()
    with pytest.raises(ValueError, match="'psi' not measured"):
        d.mask("psi")
    with pytest.raises(ValueError, match="'X'.*at least 2"):
        d.subset(t_max=0.95)  # X left with one sample


def test_multirate_round_trip_with_empty_cells(tmp_path):
    d = _multirate(n=101)  # X and Y every 10th sample: 11 of them, at least MIN_SAMPLES
    csv_path, _ = write_flight_data(d, tmp_path / "mr.csv")
    lines = csv_path.read_text().splitlines()
    assert lines[0] == "t,X,Y,Z,Zdot,wind_x,wind_y"
    assert lines[2].split(",")[1:3] == ["", ""] and lines[2].split(",")[4] == ""  # row 2: X, Y, Zdot missing
    assert "nan" not in csv_path.read_text().lower()
    back = read_flight_data(csv_path)
    for c in d.columns:
        np.testing.assert_array_equal(back.column(c), d.column(c))  # NaN positions included
    np.testing.assert_array_equal(back.masks(), d.masks())


def test_reader_accepts_a_byte_order_mark(tmp_path):
    (tmp_path / CSV_NAME).write_bytes(b"\xef\xbb\xbf" + GOOD_CSV.replace("1,2,-91", "1,,-91").encode())
    (tmp_path / JSON_NAME).write_text(json.dumps(GOOD_SIDECAR))
    d = read_flight_data(tmp_path / CSV_NAME)
    assert d.columns == ("t", "X", "Z", "wind_x", "wind_y")
    np.testing.assert_array_equal(d.channels["X"][:3], [1.0, np.nan, 3.0])
    assert d.n_samples("X") == N_GOOD - 1 and d.n_samples("Z") == N_GOOD


GOOD_SIDECAR = {
    "format": "parasim_jax.flightdata", "version": 1, "channels": ["X", "Z"], "inputs": ["wind_x", "wind_y"],
    "units": {"t": "s", "X": "m", "Z": "m", "wind_x": "m/s", "wind_y": "m/s"}, "metadata": {"name": "bad"},
}
# MIN_SAMPLES (10) rows and one more: rows 1..11 are "k,k+1,-100+9k,2,-1" for k = 0..10
GOOD_CSV = "t,X,Z,wind_x,wind_y\n" + "".join(f"{k},{k + 1},{-100 + 9 * k},2,-1\n" for k in range(11))
N_GOOD = 11


def _sidecar(**changes):
    s = json.loads(json.dumps(GOOD_SIDECAR))
    for k, v in changes.items():
        if v is None:
            s.pop(k)
        else:
            s[k] = v
    return s


def _units(**changes):
    u = dict(GOOD_SIDECAR["units"])
    for k, v in changes.items():
        if v is None:
            u.pop(k)
        else:
            u[k] = v
    return u


CSV_NAME, JSON_NAME = "flight.csv", "flight.json"
BAD_FILES = {
    # id: (csv text, sidecar, which file the message names, fragments)
    "nan": (GOOD_CSV.replace("2,-91", "2,nan"), GOOD_SIDECAR, CSV_NAME, ["column 'Z'", "row 2 (line 3)", "NaN"]),
    "inf": (GOOD_CSV.replace("3,-82,2", "3,-82,inf"), GOOD_SIDECAR, CSV_NAME, ["column 'wind_x'", "row 3 (line 4)"]),
    "unparseable": (GOOD_CSV.replace("0,1,-100", "0,1m,-100"), GOOD_SIDECAR, CSV_NAME,
                    ["column 'X'", "row 1 (line 2)", "'1m' is not a number"]),
    # an empty cell is a missing sample in a channel column only
    "empty-input": (GOOD_CSV.replace("1,2,-91,2,-1", "1,2,-91,,-1"), GOOD_SIDECAR, CSV_NAME,
                    ["column 'wind_x'", "row 2 (line 3)", "not a number", "only a channel column"]),
    "empty-time": (GOOD_CSV.replace("1,2,-91,2,-1", ",2,-91,2,-1"), GOOD_SIDECAR, CSV_NAME,
                   ["column 't'", "row 2 (line 3)", "not a number"]),
    "empty-channel-row": (GOOD_CSV.replace("1,2,-91,2,-1", "1,,,2,-1"), GOOD_SIDECAR, CSV_NAME,
                          ["row 2 (line 3)", "no channel value"]),
    "few-sample-channel": (GOOD_CSV.replace("1,2,-91", "1,,-91").replace("2,3,-82", "2,,-82"), GOOD_SIDECAR,
                           CSV_NAME, ["column 'X'", "9 sample(s)", "at least 10"]),
    "duplicate-time": (GOOD_CSV.replace("2,3,-82", "1,3,-82"), GOOD_SIDECAR, CSV_NAME,
                       ["column 't'", "duplicate time", "row 3 (line 4)", "row 2"]),
    "decreasing-time": (GOOD_CSV.replace("2,3,-82", "0.5,3,-82"), GOOD_SIDECAR, CSV_NAME,
                        ["column 't'", "backwards", "row 3 (line 4)"]),
    "short-row": (GOOD_CSV.replace("1,2,-91,2,-1", "1,2,-91,2"), GOOD_SIDECAR, CSV_NAME,
                  ["row 2 (line 3)", "4 fields", "header has 5", "ragged"]),
    "long-row": (GOOD_CSV.replace("2,3,-82,2,-1", "2,3,-82,2,-1,7"), GOOD_SIDECAR, CSV_NAME,
                 ["row 3 (line 4)", "6 fields", "ragged"]),
    "blank-row": (GOOD_CSV.replace("1,2,-91,2,-1\n", "\n"), GOOD_SIDECAR, CSV_NAME, ["row 2 (line 3)", "empty"]),
    "missing-column": (GOOD_CSV.replace("t,X,Z", "t,X,Q"), GOOD_SIDECAR, CSV_NAME,
                       ["missing column 'Z'", "header (line 1)", JSON_NAME]),
    "unknown-column": ("t,X,Z,wind_x,wind_y,altitude\n0,1,-100,2,-1,5\n1,2,-91,2,-1,5\n", GOOD_SIDECAR, CSV_NAME,
                       ["column 'altitude'", "header (line 1)", "not declared", "unknown column name"]),
    "undeclared-column": ("t,X,Y,Z,wind_x,wind_y\n0,1,0,-100,2,-1\n1,2,0,-91,2,-1\n", GOOD_SIDECAR, CSV_NAME,
                          ["column 'Y'", "header (line 1)", "not declared", JSON_NAME]),
    "duplicate-column": ("t,X,Z,X,wind_x,wind_y\n0,1,-100,1,2,-1\n1,2,-91,2,2,-1\n", GOOD_SIDECAR, CSV_NAME,
                         ["['X']", "more than once", "header (line 1)"]),
    "declared-not-in-csv": (GOOD_CSV, _sidecar(channels=["X", "Z", "Zdot"], units=_units(Zdot="m/s")), CSV_NAME,
                            ["missing column 'Zdot'", "header (line 1)"]),
    "unknown-declared": (GOOD_CSV, _sidecar(channels=["X", "Z", "alt"], units=_units(alt="m")), JSON_NAME,
                         ["unknown channel column 'alt'"]),
    "missing-unit": (GOOD_CSV, _sidecar(units=_units(Z=None)), JSON_NAME, ["missing unit for column 'Z'", "'m'"]),
    "missing-t-unit": (GOOD_CSV, _sidecar(units=_units(t=None)), JSON_NAME, ["missing unit for column 't'"]),
    "wrong-unit": (GOOD_CSV, _sidecar(units=_units(wind_x="knots")), JSON_NAME, ["column 'wind_x'", "'knots'", "'m/s'"]),
    "extra-unit": (GOOD_CSV, _sidecar(units=_units(Y="m")), JSON_NAME, ["column 'Y'", "not declared"]),
    "no-units": (GOOD_CSV, _sidecar(units=None), JSON_NAME, ["no 'units' entry"]),
    "wrong-format": (GOOD_CSV, _sidecar(format="something.else"), JSON_NAME, ["'format'", "something.else"]),
    "wrong-version": (GOOD_CSV, _sidecar(version=2), JSON_NAME, ["version 2", "newer"]),
    "version-text": (GOOD_CSV, _sidecar(version="1"), JSON_NAME, ["'version' must be an integer"]),
    "metadata-list": (GOOD_CSV, _sidecar(metadata=[1]), JSON_NAME, ["'metadata' must be a JSON object"]),
    "one-row": ("t,X,Z,wind_x,wind_y\n0,1,-100,2,-1\n", GOOD_SIDECAR, CSV_NAME, ["at least 10 data rows", "found 1"]),
    "nine-rows": ("".join(GOOD_CSV.splitlines(keepends=True)[:10]), GOOD_SIDECAR, CSV_NAME,
                  ["at least 10 data rows", "found 9"]),
    "empty-csv": ("", GOOD_SIDECAR, CSV_NAME, ["empty"]),
    "bad-json": (GOOD_CSV, "{not json", JSON_NAME, ["not valid JSON", "line 1"]),
}


@pytest.mark.parametrize("case", list(BAD_FILES), ids=list(BAD_FILES))
def test_reader_errors_name_file_column_and_row(tmp_path, case):
    text, sidecar, named, fragments = BAD_FILES[case]
    (tmp_path / CSV_NAME).write_text(text)
    (tmp_path / JSON_NAME).write_text(sidecar if isinstance(sidecar, str) else json.dumps(sidecar))
    with pytest.raises(ValueError) as e:
        read_flight_data(tmp_path / CSV_NAME)
    msg = str(e.value)
    assert msg.startswith(str(tmp_path / named)), msg
    for frag in fragments:
        assert frag in msg, f"{frag!r} not in {msg!r}"


def test_reader_good_file_and_missing_partners(tmp_path):
    (tmp_path / CSV_NAME).write_text(GOOD_CSV)
    with pytest.raises(ValueError, match=r"flight\.csv: the JSON sidecar .*flight\.json is missing"):
        read_flight_data(tmp_path / CSV_NAME)
    (tmp_path / JSON_NAME).write_text(json.dumps(GOOD_SIDECAR))
    d = read_flight_data(tmp_path / JSON_NAME)
    assert d.channel_names == ("X", "Z") and len(d) == N_GOOD
    np.testing.assert_array_equal(d.channels["Z"][:3], [-100.0, -91.0, -82.0])
    (tmp_path / CSV_NAME).unlink()
    with pytest.raises(ValueError, match=r"flight\.json: the measurement file .*flight\.csv is missing"):
        read_flight_data(tmp_path / JSON_NAME)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_flight_data(tmp_path / CSV_NAME)
    with pytest.raises(ValueError, match=r"must end in \.csv or \.json"):
        read_flight_data(tmp_path / "flight.txt")


# --- synthetic flights -------------------------------------------------------------------------


def test_truth_defaults_are_paper_like(flight_seed1):
    data, truth = flight_seed1
    p = truth["params"]
    assert truth["inside_paper_bounds"] and all(lo <= p[k] <= hi for k, (lo, hi) in PAPER_BOUNDS.items())
    nominal = dict(zip(ps.ModelParams.NAMES, (0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)))
    assert sum(p[k] != nominal[k] for k in nominal) >= 5
    assert p["cd_offset"] + p["cd_scale"] * 0.8 == pytest.approx(0.74, abs=1e-12)
    y0 = truth["y0"]
    assert 1000.0 <= -y0["Z0"] <= 1200.0 and math.degrees(y0["theta0"]) == pytest.approx(3.0, abs=1e-12)
    v_ned = np.asarray(ps.body_to_ned(y0["phi0"], y0["theta0"], y0["psi0"])) @ [y0["u0"], y0["v0"], y0["w0"]]
    np.testing.assert_allclose(v_ned[:2], [data.inputs["wind_x"][0], data.inputs["wind_y"][0]], rtol=0, atol=1e-12)
    assert 8.5 < v_ned[2] < 10.0
    assert len(data) == 121 and data.channel_names == PAPER_CHANNELS and data.input_names == ("wind_x", "wind_y")
    wx, wy = data.inputs["wind_x"], data.inputs["wind_y"]
    assert 0.5 < np.abs(np.stack([wx, wy])).max() < 7.0 and np.ptp(wx) > 0.3 and np.ptp(wy) > 0.3
    assert np.abs(np.diff(wx)).max() < 0.2  # smooth: a few m/s over the descent, not gusty at 1 Hz
    assert truth["noise"]["sigmas"] == {"X": 1.5, "Y": 1.5, "Z": 3.0, "Xdot": 0.1, "Ydot": 0.1, "Zdot": 0.2}
    assert truth["noise_floor"]["unit_weights"] == pytest.approx(121 * (2 * 1.5**2 + 9 + 2 * 0.01 + 0.04), rel=1e-12)
    # the truth holds no trajectory: nothing of the sample length
    flat = json.dumps(truth)
    assert "Xdot\": [" not in flat and len(truth["wind"]["t"]) == 25


def test_generator_is_deterministic_and_seeded(flight_seed1, tmp_path):
    d1, t1 = flight_seed1
    d1b, t1b = make_synthetic_flight(seed=1)
    d2, t2 = make_synthetic_flight(seed=2)
    assert t1 == t1b
    for c in d1.columns:
        np.testing.assert_array_equal(d1.column(c), d1b.column(c))
    assert t2["seed"] == 2 and t2["params"] == t1["params"]
    assert not np.allclose(d1.inputs["wind_x"], d2.inputs["wind_x"], rtol=0, atol=1e-3)  # another wind
    assert not np.allclose(d1.channels["X"], d2.channels["X"], rtol=0, atol=1e-3)
    # truth files round trip exactly
    p = write_truth(t1, tmp_path / "f.truth.json")
    assert read_truth(p) == t1
    (tmp_path / "bad.json").write_text(json.dumps({**t1, "format": "x"}))
    with pytest.raises(ValueError, match="'format'"):
        read_truth(tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text(json.dumps({k: v for k, v in t1.items() if k != "y0"}))
    with pytest.raises(ValueError, match="y0"):
        read_truth(tmp_path / "bad.json")


def test_generator_refuses_a_landing():
    y0 = dict(zip([f"{s}0" for s in ps.STATE_NAMES], [0, 0, 9, 0, 0, 0, 0, 0.05, 0, 0, 0, -300.0]))
    with pytest.raises(ValueError, match="reaches the datum"):
        make_synthetic_flight(seed=1, y0=y0)
    with pytest.raises(ValueError, match="seed"):
        make_synthetic_flight(seed=-1)


def test_noise_has_the_stated_sigmas():
    data, truth = make_synthetic_flight(seed=3, duration=120.0, rate_hz=10.0)
    n = len(data)
    assert n == 1201
    clean = _clean(truth, data.t)
    e = {c: data.channels[c] - clean[c] for c in data.channel_names}
    sig = truth["noise"]["sigmas"]
    for c, r in e.items():
        # sample std of 1201 normal draws: relative standard error 1/sqrt(2n) = 2 %; allow 5 sigma
        assert np.std(r, ddof=1) == pytest.approx(sig[c], rel=0.10), c
        assert abs(np.mean(r)) < 5 * sig[c] / math.sqrt(n), c
        lag1 = np.corrcoef(r[:-1], r[1:])[0, 1]
        assert abs(lag1) < 5 / math.sqrt(n), c  # white
    cost = sum(np.sum(r**2) for r in e.values())
    expected = noise_floor(truth, np.ones(6))
    assert expected == pytest.approx(n * sum(s**2 for s in sig.values()), rel=1e-12)
    assert cost == pytest.approx(expected, rel=0.10)  # dominated by the 3 m vertical channel


def test_gauss_markov_statistics_and_noise_floor():
    rng = np.random.default_rng(11)
    ts = np.arange(0.0, 30.0, 0.5)
    x = gauss_markov(rng, ts, sigma=2.0, tau=10.0, size=4000)
    assert x.shape == (4000, ts.size)
    np.testing.assert_allclose(x.std(axis=0)[[0, 30, -1]], 2.0, rtol=0.06)  # stationary from the start
    rho = np.mean(x[:, 20] * x[:, 40]) / 4.0
    assert rho == pytest.approx(math.exp(-10.0 / 10.0), abs=0.06)
    noise = GPSNoise(gm_sigma_pos_h=2.0, gm_sigma_pos_v=4.0, gm_tau=30.0)
    s = noise.sigmas()
    assert s["X"] == pytest.approx(2.5, rel=1e-12) and s["Z"] == pytest.approx(5.0, rel=1e-12) and s["Xdot"] == 0.1
    assert "Gauss-Markov" in noise.describe() and "no correlated" in GPSNoise().describe()
    e = noise.sample(np.random.default_rng(1), ts)
    assert set(e) == set(PAPER_CHANNELS) and e["X"].shape == ts.shape
    with pytest.raises(ValueError, match="sigma_pos_h"):
        GPSNoise(sigma_pos_h=-1.0)
    with pytest.raises(ValueError, match="gm_tau"):
        GPSNoise(gm_tau=0.0)
    # noise floor: N sum P_ii sigma_i^2, any form of the weights
    w = {"X": 2.0, "Zdot": 10.0}
    assert noise_floor(noise, w, 100) == pytest.approx(100 * (2.0 * 6.25 + 10.0 * 0.04), rel=1e-12)
    P = np.diag([2.0, 0, 0, 0, 0, 10.0]) + 0.3 * (1 - np.eye(6))  # off-diagonals do not count
    assert noise_floor(noise, P, 100) == pytest.approx(noise_floor(noise, w, 100), rel=1e-12)
    assert noise_floor({"X": 1.0}, {"X": 3.0}, 7) == pytest.approx(21.0, rel=1e-12)
    with pytest.raises(ValueError, match="no noise sigma"):
        noise_floor({"X": 1.0}, {"Y": 1.0}, 7)
    with pytest.raises(ValueError, match="n_samples"):
        noise_floor(noise, w)


def test_bundled_dataset_and_its_truth():
    data = read_flight_data(BUNDLED)
    truth = read_truth(BUNDLED.with_name("synthetic_g12.truth.json"))
    assert len(data) == 121 and data.duration == 120.0 and data.metadata["rate_hz"] == 1.0
    assert data.channel_names == PAPER_CHANNELS and data.input_names == ("wind_x", "wind_y")
    assert data.metadata["seed"] == truth["seed"] and data.metadata["truth_file"] == "synthetic_g12.truth.json"
    side = json.loads(BUNDLED.with_suffix(".json").read_text())
    assert not {"params", "y0", "cd_offset"} & set(json.dumps(side["metadata"]).split('"'))  # truth kept apart
    assert truth["sampling"]["n_samples"] == 121 and truth["noise_floor"]["n_samples"] == 121
    # the dataset's recorded wind is the true wind (the 1 Hz grid contains the 5 s knots), so the
    # truth rebuilt from the files alone reproduces the clean trajectory
    clean = _clean(truth, data.t, wind=data.wind())
    clean_true_wind = _clean(truth, data.t)
    for c in data.channel_names:
        np.testing.assert_allclose(clean[c], clean_true_wind[c], rtol=0, atol=1e-6)
        rms = np.sqrt(np.mean((data.channels[c] - clean[c]) ** 2))
        assert rms == pytest.approx(truth["noise"]["sigmas"][c], rel=0.20), c
    nominal = ps.simulate(ps.G12(), true_y0(truth), data.t, wind=data.wind(), rtol=1e-9, atol=1e-9, max_steps=100_000)
    # the nominal model is clearly distinguishable from the truth: it falls slower (C_d 0.80 vs 0.74)
    assert float(np.asarray(nominal["Z"])[-1] - clean["Z"][-1]) < -30.0


# --- seeded random corruptions (a stand-in for property-based tests) --------------------------


JUNK = ("abc", "nan", "inf", "-inf", "1e999", "--1", "1,5", '"', "0x10", "1 2", "\u00b0", "NaN", "1e", ".")


@pytest.mark.parametrize("seed", range(4))
def test_random_cell_corruptions_give_a_clear_error_or_a_valid_read(tmp_path, seed):
    """Any one cell of a valid file replaced by junk, or emptied: the reader either returns a
    dataset (an empty channel cell is a missing sample) or raises a ValueError that names the
    file, the column and the row -- never another exception."""
    rng = np.random.default_rng(seed)
    (tmp_path / JSON_NAME).write_text(json.dumps(GOOD_SIDECAR))
    header, *rows = GOOD_CSV.strip().split("\n")
    cols = header.split(",")
    for _ in range(60):
        cells = [r.split(",") for r in rows]
        i, j = int(rng.integers(len(cells))), int(rng.integers(len(cols)))
        cells[i][j] = "" if rng.random() < 0.2 else str(rng.choice(JUNK))
        (tmp_path / CSV_NAME).write_text(header + "\n" + "\n".join(",".join(c) for c in cells) + "\n")
        try:
            d = read_flight_data(tmp_path / CSV_NAME)
        except ValueError as e:
            msg = str(e)
            assert msg.startswith(str(tmp_path / CSV_NAME)), msg
            assert f"row {i + 1} (line {i + 2})" in msg or "ragged" in msg or "not a readable CSV" in msg, msg
            if "ragged" not in msg and "readable" not in msg:
                assert f"column {cols[j]!r}" in msg or "no channel value" in msg or "time" in msg, msg
        else:  # only an emptied channel cell reads: as a missing sample
            assert cells[i][j] == "" and cols[j] in GOOD_SIDECAR["channels"], (i, j, cells[i][j])
            assert np.isnan(d.channels[cols[j]][i])
