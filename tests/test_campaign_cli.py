"""``python -m parasim_jax.campaign``: a run folder from drop files, and bad input refused,
naming the file, before any fitting."""

from __future__ import annotations

import json

import pytest

import parasim_jax as ps
from parasim_jax.cli.campaign import main
from parasim_jax.estimate import MODEL_PARAMETER_NAMES


@pytest.fixture(scope="module")
def drops(tmp_path_factory):
    d = tmp_path_factory.mktemp("drops")
    paths = []
    for i, (data, _) in enumerate(ps.make_synthetic_campaign(2, duration=10.0)):
        paths.append(ps.write_flight_data(data, d / f"drop{i}.csv")[0])
    long, _ = ps.make_synthetic_flight(seed=5, duration=14.0, name="long drop")
    paths.append(ps.write_flight_data(long, d / "long.csv")[0])
    return paths


def test_two_drops_give_a_run_folder(drops, tmp_path, capsys):
    out = tmp_path / "run"
    assert main([str(drops[0]), str(drops[1]), "--output", str(out), "--iterations", "3", "--quiet"]) == 0
    s = json.loads((out / "campaign.json").read_text())
    assert s["format"] == "parasim_jax.campaign" and s["status"] == "complete"
    assert s["tool"] == "python -m parasim_jax.campaign" and s["flights"] == ["drop 0", "drop 1"]
    assert set(s["shared"]) == set(MODEL_PARAMETER_NAMES)
    assert all(v["se"] > 0 for v in s["shared"].values())
    assert s["iterations"] == 3 and len(s["local"]) == 2
    assert (out / "figures" / "campaign.png").stat().st_size > 1000
    assert "2 drops" in (out / "report.md").read_text()
    assert "reduced chi-squared" in capsys.readouterr().out


def test_drops_of_different_lengths_are_refused_unless_trimmed(drops, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main([str(drops[0]), str(drops[2]), "--output", str(tmp_path / "a"), "--quiet"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert str(drops[0]) in err and "--trim" in err and "same number" in err
    assert not (tmp_path / "a").exists()  # refused before any work
    out = tmp_path / "b"
    assert main([str(drops[0]), str(drops[2]), "--trim", "--output", str(out), "--iterations", "1", "--quiet"]) == 0
    assert json.loads((out / "campaign.json").read_text())["flights"] == ["drop 0", "long drop"]


@pytest.mark.parametrize("start, words", [
    ({"cd_offest": 0.5}, "unknown parameter 'cd_offest'"),
    ({"cd_offset": 7.0}, "outside its box"),
    ({"cd_offset": "high"}, "must be a finite number"),
    ([0.5], "expected a JSON object"),
])
def test_a_bad_start_file_is_refused_naming_it(drops, tmp_path, capsys, start, words):
    f = tmp_path / "start.json"
    f.write_text(json.dumps(start))
    with pytest.raises(SystemExit) as e:
        main([str(drops[0]), str(drops[1]), "--start", str(f), "--output", str(tmp_path / "o"), "--quiet"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--start" in err and str(f) in err and words in err


def test_a_missing_drop_file_is_named(drops, tmp_path, capsys):
    missing = tmp_path / "nope.csv"
    with pytest.raises(SystemExit) as e:
        main([str(drops[0]), str(missing), "--output", str(tmp_path / "o"), "--quiet"])
    assert e.value.code == 2
    assert str(missing) in capsys.readouterr().err


def test_a_figure_that_fails_keeps_the_numbers(drops, tmp_path, monkeypatch):
    from parasim_jax.report import _campaign_report

    def broken(*args, **kwargs):
        raise RuntimeError("no canvas")

    monkeypatch.setattr(_campaign_report, "campaign_figure", broken)
    out = tmp_path / "run"
    assert main([str(drops[0]), str(drops[1]), "--output", str(out), "--iterations", "1", "--quiet"]) == 0
    s = json.loads((out / "campaign.json").read_text())
    assert s["figures_failed"] == {"campaign": "RuntimeError: no canvas"} and s["shared"]
    assert "no canvas" in (out / "report.md").read_text()
    assert not (out / "figures" / "campaign.png").exists()
