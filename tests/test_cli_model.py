"""--system and --atmosphere reach every fitting CLI, are checked before any work, and the
dataset's own atmosphere (recorded by the ingest) is the default."""

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.cli import descent as descent_cli
from parasim_jax.cli._common import add_model_options, load_model

from . import _synthetic_log as syn

REPO = Path(__file__).resolve().parents[1]
SYSTEM = REPO / "data" / "logs" / "prometheus_2022_system.json"


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    d = tmp_path_factory.mktemp("ing")
    syn.write_log(d / "log.csv")
    ing = ps.ingest_log(d / "log.csv")
    ps.write_ingest(ing, d / "run")
    return ps.read_flight_data(d / "run" / "flight.csv"), ing


def _parser():
    p = argparse.ArgumentParser(prog="test")
    add_model_options(p)
    return p


def test_the_datasets_own_atmosphere_is_the_default(flight):
    data, ing = flight
    atm = ps.data_atmosphere(data)
    assert isinstance(atm, ps.SiteAtmosphere)
    h = ing.report["site"]["elevation_m"] + 300.0
    assert float(atm.density(h)) == pytest.approx(float(ing.atmosphere.density(h)), rel=1e-12)
    # without a recorded atmosphere: the ISA at the dataset's datum, never silently sea level
    bundled = ps.read_flight_data(REPO / "data" / "synthetic_g12.csv")
    assert isinstance(ps.data_atmosphere(bundled), ps.ISA)
    d2 = ps.FlightData.from_arrays(data.t, {"Z": np.nan_to_num(data.channels["Z"], nan=-100.0)},
                                   metadata={"datum_altitude_m": 1401.0})
    assert float(ps.data_atmosphere(d2).datum_altitude) == 1401.0


def test_load_model_reads_files_and_warns_about_the_wrong_system(flight, capsys, tmp_path):
    data, _ = flight
    p = _parser()
    system, atm, chk = load_model(p, p.parse_args([]), data)  # default: the G-12, which this is not
    assert float(system.mass) == pytest.approx(1060.0) and not chk["plausible"]
    assert "WARNING" in capsys.readouterr().err
    # the synthetic log's main descends at 6 m/s: a 16.9 kg, 1.83 m canopy with C_d 3.5 is that
    mine = tmp_path / "mine.json"
    mine.write_text(json.dumps({"mass_kg": 16.9, "nominal_diameter_m": 1.8288, "cd": 3.5, "description": "test"}))
    system, atm, chk = load_model(p, p.parse_args(["--system", str(mine)]), data)
    assert float(system.mass) == pytest.approx(16.9) and chk["plausible"], chk
    assert capsys.readouterr().err == ""
    bad = tmp_path / "sys.json"
    bad.write_text(json.dumps({"mass_kg": 16.9, "nominal_diameter_m": 1.8}))
    with pytest.raises(SystemExit) as e:
        load_model(p, p.parse_args(["--system", str(bad)]), data)
    assert e.value.code == 2 and "sys.json: missing key(s) ['cd']" in capsys.readouterr().err
    atm_file = tmp_path / "atm.json"
    atm_file.write_text(json.dumps({"model": "site", "elevation_m": 1400, "temperature_C": 35}))
    _, atm, _ = load_model(p, p.parse_args(["--system", str(SYSTEM), "--atmosphere", str(atm_file)]), data)
    assert float(atm.temperature) == pytest.approx(308.15)
    atm_file.write_text(json.dumps({"model": "site", "elevation": 1400}))
    with pytest.raises(SystemExit):
        load_model(p, p.parse_args(["--atmosphere", str(atm_file)]), data)


@pytest.mark.parametrize("module", ["run", "compare", "diagnose"])
def test_fitting_clis_take_system_and_atmosphere(module):
    import importlib

    mod = importlib.import_module(f"parasim_jax.cli.{module}")
    text = mod.build_parser().format_help()
    assert "--system JSON" in text and "--atmosphere JSON" in text


def test_descent_cli_refuses_bad_input_before_fitting(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    for argv, msg in ((["--output", str(f)], "exists and is not a folder"),
                      (["--output", str(tmp_path / "o"), "--system", str(tmp_path / "none.json")], "--system"),
                      (["--output", str(tmp_path / "o"), "--data", str(tmp_path / "none.csv")], "does not exist")):
        with pytest.raises(SystemExit) as e:
            descent_cli.main(argv)
        assert e.value.code == 2 and msg in capsys.readouterr().err


def test_simulate_cli_takes_a_system_and_the_days_atmosphere(tmp_path, capsys):
    import os
    import subprocess
    import sys

    atm = tmp_path / "atm.json"
    atm.write_text(json.dumps({"model": "site", "elevation_m": 1401, "temperature_C": 27}))
    out = tmp_path / "sim"
    proc = subprocess.run([sys.executable, "-m", "parasim_jax.simulate_cli", "--system", str(SYSTEM), "--atmosphere",
                           str(atm), "--altitude", "400", "--duration", "20", "--output", str(out)],
                          capture_output=True, text=True, env=dict(os.environ, MPLBACKEND="Agg"), timeout=600)
    assert proc.returncode == 0, proc.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["system"]["mass"] == pytest.approx(16.911)
    assert "datum 1401 m MSL" in s["inputs"]["atmosphere"]
    # the steady descent of this canopy in this air at ~1,700 m MSL (independent: sqrt(2 m g / (rho S C_d)))
    system = ps.read_system(SYSTEM)
    site = ps.SiteAtmosphere.from_surface(1401.0, 27.0)
    rho = float(site.density(1401.0 + 300.0))
    v = math.sqrt(2 * 16.911 * 9.80665 / (rho * float(system.S_ref) * 2.2))
    assert abs(s["descent_rate_m_s"]["mean"] - v) < 0.02 * v
    # a missing system file: exit 2 naming the option (in this process: the run above was the CLI's own)
    from parasim_jax.cli.simulate import main

    with pytest.raises(SystemExit) as e:
        main(["--system", str(tmp_path / "no.json"), "--output", str(tmp_path / "x")])
    assert e.value.code == 2 and "--system" in capsys.readouterr().err
