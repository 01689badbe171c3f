"""Real flight logs: readers, events, the day's atmosphere, windows, and the ingest CLI.

Checked on a synthetic AltOS log whose flight, atmosphere and quirks are known
(``tests/_synthetic_log.py``, written without parasim_jax), and on the bundled real
TeleMetrum log against the logger's own state record and the flight's published facts.
"""

import json
from pathlib import Path

import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.cli import ingest as ingest_cli
from parasim_jax.logs import IngestOptions, ingest, read_altos, read_generic, read_raw_log
from parasim_jax._signal import change_point, local_slope, spikes

from . import _synthetic_log as syn

REAL_LOG = Path(__file__).resolve().parents[1] / "data" / "logs" / "prometheus_2022_telemetrum.csv"


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    path = tmp_path_factory.mktemp("log") / "synthetic.csv"
    truth = syn.write_log(path)
    return path, truth


@pytest.fixture(scope="module")
def synthetic_ingested(synthetic):
    return ingest(synthetic[0])


@pytest.fixture(scope="module")
def real():
    return ingest(REAL_LOG)


# -- signal rules ---------------------------------------------------------------------------


def test_local_slope_is_exact_on_a_line_with_irregular_spacing():
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.05, 0.3, 200))
    x = 3.0 - 2.5 * t
    s = local_slope(t, x, 0.5)
    ok = np.isfinite(s)
    assert ok.sum() > 150
    np.testing.assert_allclose(s[ok], -2.5, rtol=0, atol=1e-9)


def test_spike_rule_flags_only_the_inserted_spikes_on_a_trend():
    rng = np.random.default_rng(2)
    t = np.arange(0, 100, 0.1)
    x = 80000 + 250 * t + rng.normal(0, 2.0, t.shape)  # a descent's pressure rise plus noise
    x[[100, 555]] += 200.0
    flagged = np.flatnonzero(spikes(t, x))
    assert flagged.tolist() == [100, 555]


def test_spike_rule_false_alarm_rate_on_white_noise_by_simulation():
    # at 6 robust sigmas a Gaussian sample is flagged with probability ~2e-9: over 200,000
    # samples of pure noise on a trend, at most a couple (from the MAD's own scatter)
    rng = np.random.default_rng(3)
    t = np.arange(0, 20000, 0.1)
    x = 5.0 * t + rng.normal(0, 1.0, t.shape)
    assert spikes(t, x).sum() <= 3


def test_change_point_finds_a_level_change():
    x = np.concatenate([np.full(300, -25.0), np.full(200, -6.0)]) + np.random.default_rng(4).normal(0, 1, 500)
    k, explained = change_point(x)
    assert abs(k - 300) <= 2 and explained > 0.95


# -- the AltOS reader ---------------------------------------------------------------------------


def test_altos_reader_handles_the_quirks(synthetic):
    path, truth = synthetic
    raw = read_altos(path)
    removed = {r["what"]: r["count"] for r in raw.removed}
    assert removed["repeated rows"] == truth["n_double"]
    assert len(raw.sensors["baro"]) == truth["t"].size
    gps = raw.sensors["gps"]
    assert len(gps) == int(truth["t"][-1]) + 1  # one fix per second, repeats removed
    np.testing.assert_allclose(np.diff(gps.t), 1.0, atol=1e-9)
    assert np.all(np.isnan(gps.values["hdop"]))  # the 2147483647 sentinel is "no value"
    assert [s for _, s in raw.logger_states] == ["pad", "boost", "drogue", "main", "landed"]


def test_real_log_is_read_with_its_quirks():
    raw = read_altos(REAL_LOG)
    removed = {r["what"]: r["count"] for r in raw.removed}
    assert removed["repeated rows"] == 1369  # counted by hand in the original export
    assert len(raw.sensors["gps"]) == 239
    assert [s for _, s in raw.logger_states] == ["boost", "coast", "drogue", "main", "landed"]
    assert raw.info["gps_date"] == "2022-06-24"


def test_not_an_altos_file_names_what_is_missing(tmp_path):
    p = tmp_path / "other.csv"
    p.write_text("t,p\n0,1\n1,2\n")
    with pytest.raises(ValueError, match=r"other.csv: not a log format.*mapping"):
        read_raw_log(p)
    with pytest.raises(ValueError, match=r"not an AltOS export.*\['version', 'serial', 'flight', 'time', 'state', 'pressure'\]"):
        read_altos(p)


def test_bad_cell_names_file_column_and_row(synthetic, tmp_path):
    lines = synthetic[0].read_text().splitlines()
    fields = lines[5].split(",")
    fields[8] = "  12x.0"
    lines[5] = ",".join(fields)
    p = tmp_path / "bad.csv"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"bad.csv: column 'pressure', row 5 \(line 6\): '12x.0' is not a number"):
        read_altos(p)
    lines[7] = lines[7].rsplit(",", 3)[0]
    p.write_text("\n".join(lines[:6] + lines[7:8]) + "\n")
    with pytest.raises(ValueError, match=r"row 5 \(line 6\)|row 6 \(line 7\) has 23 fields"):
        read_altos(p)


def test_utf16_and_bom(synthetic, tmp_path):
    text = synthetic[0].read_text()
    p = tmp_path / "u16.csv"
    p.write_bytes(text.encode("utf-16"))
    with pytest.raises(ValueError, match="u16.csv: the file is UTF-16"):
        read_altos(p)
    p = tmp_path / "bom.csv"
    p.write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert len(read_altos(p).sensors["baro"]) == len(read_altos(synthetic[0]).sensors["baro"])


# -- ingest on the synthetic log: known truth ---------------------------------------------------


def test_ingest_recovers_the_known_atmosphere_events_and_spikes(synthetic, synthetic_ingested):
    path, truth = synthetic
    ing = synthetic_ingested
    atm = ing.report["atmosphere"]
    assert abs(atm["temperature_C"] - syn.T0_C) < 3 * atm["temperature_se_C"] + 0.3
    assert abs(atm["pressure_Pa"] - syn.P0) < 2.0
    spikes_removed = next(r for r in ing.report["removed"] if r["what"] == "baro spikes")
    assert spikes_removed["count"] == len(truth["spike_rows"])
    ev = ing.report["events"]["detected"]
    assert abs(ev["launch"] - syn.EVENTS["launch"]) < 0.6
    assert abs(ev["apogee"] - syn.EVENTS["apogee"]) < 0.6
    assert abs(ev["main_deployment"] - syn.EVENTS["main"]) < 0.6
    assert abs(ev["landing"] - syn.EVENTS["landing"]) < 1.0
    # the window: the main descent after the settle time, down to 20 m
    w = ing.report["window"]
    assert abs(w["t0"] - (syn.EVENTS["main"] + 5.0)) < 0.7
    assert abs(w["t1"] - (syn.EVENTS["landing"] - 20.0 / 6.0)) < 0.3
    # heights against the truth: the noise of 2 Pa is ~0.2 m
    d = ing.flight
    zm = d.mask("Z")
    h_true = syn.height(d.t[zm])
    assert np.max(np.abs(-d.channels["Z"][zm] - h_true)) < 1.0
    # the descent rate under the main
    vz = d.channels["Zdot"][d.mask("Zdot")]
    assert abs(np.median(vz) - 6.0) < 0.05
    # north/east from the geodetic fixes (the truth used a sphere: 0.5 % scale difference allowed)
    xm = d.mask("X")
    n_true, e_true = syn.drift(d.t[xm])
    np.testing.assert_allclose(d.channels["X"][xm], n_true, rtol=5e-3, atol=0.5)
    np.testing.assert_allclose(d.channels["Y"][xm], e_true, rtol=5e-3, atol=0.5)
    np.testing.assert_allclose(np.median(d.channels["Xdot"][d.mask("Xdot")]), 3.0, rtol=5e-3)
    # each sensor keeps its own times
    assert d.n_samples("Z") > 9 * d.n_samples("X")
    assert d.metadata["datum_altitude_m"] == pytest.approx(ing.report["site"]["elevation_m"])


def test_given_temperature_and_drogue_window(synthetic):
    ing = ingest(synthetic[0], window="drogue", temperature_c=30.0, elevation_m=1400.0)
    assert ing.report["atmosphere"]["temperature_from"] == "given"
    w = ing.report["window"]
    assert abs(w["t0"] - (syn.EVENTS["apogee"] + 5.0)) < 0.7 and abs(w["t1"] - (syn.EVENTS["main"] - 1.0)) < 0.7
    vz = ing.flight.channels["Zdot"][ing.flight.mask("Zdot")]
    assert abs(np.median(vz) - 25.0) < 0.1


def test_the_generic_reader_gives_the_same_flight(synthetic, synthetic_ingested, tmp_path):
    raw = read_altos(synthetic[0])
    b, g = raw.sensors["baro"], raw.sensors["gps"]
    # the same flight in another logger's units, GPS only on the rows of its fixes
    rows = ["time_ms;press_hPa;lat;lon;alt_ft"]
    gi = {round(float(x), 2): i for i, x in enumerate(g.t)}
    for ti, pi in zip(b.t, b.values["pressure"]):
        j = gi.get(round(float(ti), 2))
        gps = ("", "", "") if j is None else (f"{g.values['latitude'][j]:.7f}", f"{g.values['longitude'][j]:.7f}",
                                             f"{g.values['gps_altitude'][j] / 0.3048:.4f}")
        rows.append(";".join([f"{ti * 1000:.0f}", f"{pi / 100:.4f}", *gps]))
    log = tmp_path / "other.csv"
    log.write_text("\n".join(rows) + "\n")
    mapping = {"format": "parasim_jax.logmap", "delimiter": ";", "time": {"column": "time_ms", "unit": "ms"},
               "pressure": {"column": "press_hPa", "unit": "hPa"}, "latitude": {"column": "lat", "unit": "deg"},
               "longitude": {"column": "lon", "unit": "deg"}, "gps_altitude": {"column": "alt_ft", "unit": "ft"}}
    mp = tmp_path / "map.json"
    mp.write_text(json.dumps(mapping))
    other = ingest(log, mapping=mp)
    a, o = synthetic_ingested.flight, other.flight
    # the AltOS log's spikes were part of its pressure; the generic one reads the spike-free
    # baro of the AltOS reader, so compare where both have Z
    assert o.report if hasattr(o, "report") else True
    common = np.intersect1d(a.t[a.mask("Z")], o.t[o.mask("Z")])
    za = a.channels["Z"][np.searchsorted(a.t, common)]
    zo = o.channels["Z"][np.searchsorted(o.t, common)]
    assert np.max(np.abs(za - zo)) < 0.05
    assert other.report["atmosphere"]["temperature_C"] == pytest.approx(
        synthetic_ingested.report["atmosphere"]["temperature_C"], abs=0.05)
    np.testing.assert_allclose(o.channels["X"][o.mask("X")], a.channels["X"][a.mask("X")], atol=1e-3)


def test_mapping_errors_name_the_key(tmp_path):
    mp = tmp_path / "m.json"
    mp.write_text(json.dumps({"format": "parasim_jax.logmap", "time": {"column": "t", "unit": "hours"},
                              "pressure": {"column": "p", "unit": "Pa"}}))
    with pytest.raises(ValueError, match=r"m.json: 'time': unit 'hours' is not one of"):
        read_generic(tmp_path / "m.json", mp)


def test_bad_windows_and_sites_fail_clearly_before_work(synthetic):
    with pytest.raises(ValueError, match=r"window 500..600 s has no data"):
        ingest(synthetic[0], window=(500.0, 600.0))
    with pytest.raises(ValueError, match=r"row 1: the GPS fix .* km from the site"):
        ingest(synthetic[0], site=(40.0, -100.0))
    with pytest.raises(ValueError, match="window must be"):
        IngestOptions(window="parachute")


# -- the real log -------------------------------------------------------------------------------


def test_real_log_events_agree_with_the_logger_and_the_flight_facts(real):
    ev = real.report["events"]
    vs = ev["vs_logger"]
    assert abs(vs["launch"]["difference_s"]) < 1.0
    assert abs(vs["drogue_deployment"]["difference_s"]) < 1.5  # the logger fires at apogee detection
    # the canopy opens after the charge fires: our change in descent rate follows the logger's
    # 'main' state by a second or two
    assert 0.0 <= vs["main_deployment"]["difference_s"] < 3.0
    # the published facts: main deployed at 457 m above ground (1,500 ft); apogee ~3,900 m AGL
    t, h = real.height
    h_main = float(np.interp(ev["logger_states"][3]["t"], t, h))
    assert abs(h_main - 457.2) < 0.06 * 457.2
    w = real.report["window"]
    assert 160 < w["t0"] < 167 and 217 < w["t1"] < 224


def test_real_log_atmosphere_is_the_hot_high_site(real):
    atm = real.report["atmosphere"]
    # the site is at 1,401 m; the pad's GPS altitude is within the GPS's vertical error of it
    assert abs(atm["elevation_m"] - 1401.0) < 20.0
    # a June afternoon in the New Mexico desert: 20-35 deg C, far from ISA's 6 deg C there
    assert 20.0 < atm["temperature_C"] < 35.0
    assert atm["density_at_site_kg_m3"] < 0.96 * atm["isa_density_at_site_kg_m3"]
    # the logger's standard atmosphere under-reads the apogee height on a hot day
    t, h = real.height
    assert atm["logger_standard_atmosphere"]["apogee_height_m"] < 0.97 * float(np.max(h))


def test_real_log_window_has_multirate_channels(real):
    d = real.flight
    assert d.is_multirate
    assert 500 < d.n_samples("Z") < 700 + 100
    assert 50 <= d.n_samples("X") <= 60
    # the descent under the main: about 6-7 m/s at this site
    assert 6.0 < np.median(d.channels["Zdot"][d.mask("Zdot")]) < 7.5


# -- the CLI ------------------------------------------------------------------------------------


def test_ingest_cli_writes_a_complete_folder(synthetic, tmp_path, capsys):
    out = tmp_path / "run"
    rc = ingest_cli.main([str(synthetic[0]), "--output", str(out)])
    assert rc == 0
    rep = json.loads((out / "ingest.json").read_text())
    assert rep["status"] == "complete" and rep["window"]["name"] == "main"
    d = ps.read_flight_data(out / "flight.csv")
    assert d.is_multirate and d.metadata["atmosphere"]["model"] == "site"
    assert (out / "figures" / "ingest.png").stat().st_size > 10_000
    assert "window:" in capsys.readouterr().out


def test_ingest_cli_refuses_bad_options_before_reading(synthetic, tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    with pytest.raises(SystemExit) as e:
        ingest_cli.main([str(synthetic[0]), "--output", str(f)])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        ingest_cli.main([str(synthetic[0]), "--output", str(tmp_path / "o"), "--window", "5:1"])
    assert e.value.code == 2
    rc = ingest_cli.main([str(synthetic[0]), "--output", str(tmp_path / "o"), "--window", "900:1000"])
    assert rc == 2 and "has no data" in capsys.readouterr().err
