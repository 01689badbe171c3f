"""The dataset checks before fitting (``ps.check_plausibility``, ``ps.mask_spikes``).

Each usual mistake is made on the bundled synthetic flight and must be named with its column
(and row, for a spike); the clean flights must pass, which is checked on fresh noise draws
(the false-alarm rate by simulation; ``benchmarks/plausibility.py`` runs a larger one).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.data import check_plausibility, mask_spikes
from parasim_jax.data._plausibility import SPIKE_THRESHOLD

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "data" / "synthetic_g12.csv"
SIGMA = {"X": 1.5, "Y": 1.5, "Z": 3.0, "Xdot": 0.1, "Ydot": 0.1, "Zdot": 0.2}


@pytest.fixture(scope="module")
def base():
    return ps.read_flight_data(DATA)


def _changed(base, t=None, **changes):
    ch = {k: np.array(v) for k, v in base.channels.items()}
    inputs = {k: np.array(v) for k, v in base.inputs.items()}
    for k, f in changes.items():
        (ch if k in ch else inputs)[k] = f((ch if k in ch else inputs)[k])
    return ps.FlightData(t=base.t if t is None else t, channels=ch, inputs=inputs, units=dict(base.units))


def test_bundled_flights_are_clean(base):
    r = check_plausibility(base, source="synthetic_g12.csv")
    assert r.ok and r.n_spikes == 0 and "no implausible" in r.summary()
    for path in sorted((REPO / "data" / "discovery").glob("*.csv")):
        assert check_plausibility(ps.read_flight_data(path)).ok, path.name


def test_a_spike_is_named_with_column_and_row_and_masked(base):
    d = _changed(base, Z=lambda z: z + 500.0 * (np.arange(z.size) == 56))  # CSV row 57
    r = check_plausibility(d, source="flight.csv")
    assert r.spikes == {"Z": (56,)}
    (f,) = [f for f in r.findings if f.kind == "spike"]
    assert f.channel == "Z" and "flight.csv" in f.message and "'Z'" in f.message and "row 57" in f.message
    assert f.to_dict()["csv_rows"] == [57]
    m = mask_spikes(d, r)
    assert np.isnan(m.channels["Z"][56]) and np.isfinite(np.delete(m.channels["Z"], 56)).all()
    assert m.metadata["masked_spikes"] == {"Z": [56]}
    np.testing.assert_array_equal(m.channels["X"], d.channels["X"])
    assert check_plausibility(m).ok  # nothing left to flag
    assert mask_spikes(base, check_plausibility(base)) is base  # nothing to mask: the same object


@pytest.mark.parametrize("case, changes, kind, column", [
    ("feet", dict(X=lambda x: x / 0.3048, Y=lambda x: x / 0.3048, Z=lambda x: x / 0.3048), "units", "Z"),
    ("Z altitude", dict(Z=lambda z: -z), "sign", "Z"),
    ("Zdot up", dict(Zdot=lambda v: -v), "sign", "Z"),
    ("X sign", dict(X=lambda x: -x), "sign", "X"),
    ("wind from", dict(wind_x=lambda w: -w, wind_y=lambda w: -w), "wind_from", None),
    ("dead", dict(Zdot=lambda v: np.full_like(v, v[0])), "dead_channel", "Zdot"),
    ("below datum", dict(Z=lambda z: z + 1300.0), "below_datum", "Z"),
    ("too fast", dict(Xdot=lambda v: v * 100.0), "beyond_limit", "Xdot"),
])
def test_usual_mistakes_are_named(base, case, changes, kind, column):
    r = check_plausibility(_changed(base, **changes), source="f.csv")
    hits = [f for f in r.findings if f.kind == kind and f.channel == column]
    assert hits, (case, [f.message for f in r.findings])
    assert all(f.message.startswith("f.csv: ") for f in r.findings)
    assert not r.spikes  # a systematic mistake is not a spike


def test_time_in_milliseconds(base):
    r = check_plausibility(_changed(base, t=np.asarray(base.t) * 1000.0))
    assert {f.kind for f in r.findings} == {"time_units"}
    assert "milliseconds" in r.findings[0].message


def test_report_is_json_ready(base):
    import json

    d = _changed(base, Z=lambda z: z + 500.0 * (np.arange(z.size) == 10), Zdot=lambda v: -v)
    s = json.dumps(check_plausibility(d).to_dict(), allow_nan=False)
    assert '"spike"' in s and '"sign"' in s and "Theil" not in s and "quadratic" in s


def test_bad_arguments(base):
    with pytest.raises(ValueError, match="spike_threshold"):
        check_plausibility(base, spike_threshold=0.0)
    with pytest.raises(ValueError, match="spike_window"):
        check_plausibility(base, spike_window=0)


@pytest.fixture(scope="module")
def clean_flights():
    zero = ps.GPSNoise(sigma_pos_h=0.0, sigma_pos_v=0.0, sigma_vel_h=0.0, sigma_vel_v=0.0)
    return [ps.make_synthetic_flight(seed=s, noise=zero)[0] for s in (1, 2)]


def _noisy(clean, rng):
    ch = {c: np.asarray(v) + rng.normal(0.0, SIGMA[c], clean.t.size) for c, v in clean.channels.items()}
    return ps.FlightData(t=clean.t, channels=ch, inputs=dict(clean.inputs), units=dict(clean.units))


@pytest.mark.parametrize("row, glitch", [(0, 60.0), (0, -60.0), (-1, 60.0), (1, 60.0)])  # 20 sigma of Z
def test_a_glitch_on_the_first_or_last_row_is_named_there(base, row, glitch):
    """The local quadratic follows an end sample (neighbours on one side only), so a glitch on
    row 1 used to pass and flag row 2 instead; the end rule names the row itself, and a glitch
    on row 2 is still named on row 2, not row 1."""
    i = row % base.t.size
    d = _changed(base, Z=lambda z: z + glitch * (np.arange(z.size) == i))
    rep = check_plausibility(d, source="f.csv")
    assert rep.spikes == {"Z": (i,)}, rep.summary()
    msg = next(f.message for f in rep.findings if f.kind == "spike")
    assert f"column 'Z': a spike at row {i + 1} (" in msg
    masked = mask_spikes(d, rep)
    assert np.isnan(masked.channels["Z"][i]) and masked.first_sample(["Z"])["Z"] == pytest.approx(
        float(base.channels["Z"][1 if i == 0 else 0]))


def test_false_alarms_and_power_by_simulation(clean_flights):
    """200 clean flights (2 descents x 100 noise draws): no finding at all in nearly every one
    (at the threshold of 3 robust SD instead of 8 most would have a spike, so this can fail);
    a 20-sigma spike in Z is found at its row in nearly every one of 60."""
    rng = np.random.default_rng(7)
    flights = [_noisy(c, rng) for c in clean_flights for _ in range(100)]
    alarms = sum(not check_plausibility(d).ok for d in flights)
    assert alarms / len(flights) <= 0.01, alarms
    loose = sum(bool(check_plausibility(d, spike_threshold=3.0).spikes) for d in flights[:20])
    assert loose >= 10  # the same rule at a low threshold does fire: the test has teeth
    found = 0
    for d in flights[:60]:
        i = int(rng.integers(0, d.t.size))
        z = np.array(d.channels["Z"])
        z[i] += 20 * SIGMA["Z"] * rng.choice([-1, 1])
        spiked = ps.FlightData(t=d.t, channels={**d.channels, "Z": z}, inputs=dict(d.inputs), units=dict(d.units))
        found += i in check_plausibility(spiked).spikes.get("Z", ())
    assert found >= 54, found
    assert SPIKE_THRESHOLD == 8.0  # the threshold these rates are stated for (docs, benchmark)


# a whole study in a fresh process for each action (about 23 s cold): `slow`. In the default suite the
# checks themselves are tested in-process above, and test_cli_model.py has a CLI refuse bad input
# before fitting
@pytest.mark.slow
@pytest.mark.parametrize("action", ["mask", "keep"])
def test_the_clis_check_the_data_before_fitting(base, tmp_path, action):
    """A spike in a file given to the study CLI is named (file, column, row) before the work,
    masked, and recorded in summary.json; --spikes keep keeps it."""
    import json
    import os
    import subprocess
    import sys

    d = _changed(base, Z=lambda z: z + 500.0 * (np.arange(z.size) == 56))
    csv, _ = ps.write_flight_data(d, tmp_path / "spiked.csv")
    env = dict(os.environ, MPLBACKEND="Agg")
    for action in (action,):
        out = tmp_path / action
        proc = subprocess.run([sys.executable, "-m", "parasim_jax.run", "--data", str(csv), "--starts", "2",
                               "--iterations", "2", "--chunk-size", "2", "--polish", "0", "--spikes", action,
                               "--quiet", "--output", str(out)], cwd=REPO, env=env, capture_output=True, text=True,
                              timeout=600)
        assert proc.returncode == 0, proc.stderr
        assert f"{csv}: column 'Z': a spike at row 57" in proc.stderr
        assert ("masked 1 spike" if action == "mask" else "kept 1 spike") in proc.stderr
        s = json.loads((out / "summary.json").read_text())
        dc = s["extra"]["data_check"]
        assert dc["spikes"] == {"Z": [56]} and dc["spikes_action"] == ("masked" if action == "mask" else "kept")
        assert s["data"]["n_samples"] == d.t.size


def test_diagnose_cli_interrupted_keeps_a_summary(tmp_path, monkeypatch):
    """Ctrl-C or SIGTERM during a diagnosis: exit 130 and a summary.json that says so."""
    import importlib
    import json

    from parasim_jax.cli import diagnose as cli

    search = importlib.import_module("parasim_jax.diagnose._search")

    def stop(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(search, "diagnose", stop)
    out = tmp_path / "diag"
    assert cli.main(["--data", str(DATA), "--quiet", "--output", str(out)]) == 130
    for name in ("summary.json", "diagnosis.json"):
        s = json.loads((out / name).read_text())
        assert s["status"] == "interrupted" and s["results"] is None
        assert s["extra"]["data_check"]["ok"] is True
