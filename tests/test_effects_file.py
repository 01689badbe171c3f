"""``--effects FILE.py``: user-written effects reach the diagnose CLI, with clear errors."""

from __future__ import annotations


import pytest

from parasim_jax.cli._common import load_effects_file

EFFECT_SRC = '''
from typing import ClassVar
import equinox as eqx
import jax.numpy as jnp
import parasim_jax as ps


class MyGust(ps.AbstractEffect):
    """A gust toward north between two times."""

    strength: object = eqx.field(default=0.0, converter=jnp.asarray)
    parameters: ClassVar[dict] = {"strength": ("m/s", -3.0, 3.0, "gust speed")}

    def modify_wind(self, t, state, wind_ned):
        on = (t > 40.0) & (t < 60.0)
        return wind_ned + jnp.where(on, self.strength, 0.0) * jnp.array([1.0, 0.0, 0.0])


class Helper(ps.AbstractEffect):
    """Not estimable: no parameters table, so not a candidate."""
'''


def test_classes_become_candidates_in_snake_case(tmp_path):
    f = tmp_path / "mine.py"
    f.write_text(EFFECT_SRC)
    eff = load_effects_file(f)
    assert list(eff) == ["my_gust"]
    assert float(eff["my_gust"].strength) == 0.0


def test_an_effects_dict_sets_the_labels(tmp_path):
    f = tmp_path / "mine.py"
    f.write_text(EFFECT_SRC + "\nEFFECTS = {'gust': MyGust()}\n")
    assert list(load_effects_file(f)) == ["gust"]


@pytest.mark.parametrize("body, message", [
    ("x = 1\n", "defines no AbstractEffect subclass"),
    ("def f(:\n", "SyntaxError"),
    ("import os\nraise RuntimeError('boom')\n", "line 2"),
    ("EFFECTS = {'a': 3}\n", "EFFECTS must be a dict"),
])
def test_bad_files_are_named(tmp_path, body, message):
    f = tmp_path / "bad.py"
    f.write_text(body)
    with pytest.raises(ValueError, match=message) as e:
        load_effects_file(f)
    assert "bad.py" in str(e.value)


def test_missing_and_non_python_files(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        load_effects_file(tmp_path / "nope.py")
    (tmp_path / "e.txt").write_text("x")
    with pytest.raises(ValueError, match="expected a Python file"):
        load_effects_file(tmp_path / "e.txt")


def test_the_cli_refuses_bad_effect_files_before_any_work(tmp_path, capsys):
    from parasim_jax.cli.diagnose import main

    f = tmp_path / "bad.py"
    f.write_text("raise ValueError('no')\n")
    with pytest.raises(SystemExit) as e:
        main(["--effects", str(f), "--output", str(tmp_path / "out"), "--quiet"])
    assert e.value.code == 2
    assert "bad.py (line 1)" in capsys.readouterr().err
    good = tmp_path / "good.py"
    good.write_text(EFFECT_SRC)
    with pytest.raises(SystemExit) as e:  # --add of a label that is nowhere
        main(["--effects", str(good), "--add", "nope", "--output", str(tmp_path / "out"), "--quiet"])
    assert e.value.code == 2 and "my_gust" in capsys.readouterr().err
    out_file = tmp_path / "file"
    out_file.write_text("x")
    with pytest.raises(SystemExit) as e:  # the output folder is checked first
        main(["--output", str(out_file), "--quiet"])
    assert e.value.code == 2 and "not a folder" in capsys.readouterr().err
