"""The discovery flights (``data/discovery/``): physics hidden by a generator written without
the library's effect classes, each at a size the data can show, and reproducible."""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.data import PAPER_CHANNELS, read_flight_data, read_truth

DATA = Path(__file__).resolve().parents[1] / "data"
DISC = DATA / "discovery"
GENERATOR = DATA / "make_discovery_flights.py"
EFFECTS_FILE = DATA / "_independent_effects.py"
SCENARIOS = ("layer", "gust", "spin_glide", "coning", "density", "control")
KINDS = {"effect", "confounded", "not_in_library", "none"}


@pytest.fixture(scope="module")
def gen():
    spec = importlib.util.spec_from_file_location("make_discovery_flights", GENERATOR)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # puts data/ on sys.path for _independent_effects
    return mod


@pytest.fixture(scope="module")
def bundled():
    return {n: (read_flight_data(DISC / f"{n}.csv"), read_truth(DISC / f"{n}.truth.json")) for n in SCENARIOS}


def test_bundled_files_load_and_say_what_is_hidden(bundled, gen):
    assert sorted(gen.SCENARIOS) == sorted(SCENARIOS)
    seeds = [truth["seed"] for _, truth in bundled.values()]
    assert len(set(seeds)) == len(seeds) and not set(seeds) & set(range(101, 106))
    for name, (data, truth) in bundled.items():
        assert len(data.t) == 121 and data.t[-1] == 120.0
        assert list(data.channels) == list(PAPER_CHANNELS) and list(data.inputs) == ["wind_x", "wind_y"]
        assert data.metadata["truth_file"] == f"{name}.truth.json"
        assert truth["hidden_effect"] and truth["expected"]["kind"] in KINDS
        assert (truth["expected"]["kind"] == "none") == (name == "control") == (not truth["effects"])
        for entry in truth["effects"].values():
            assert entry["module"] == "_independent_effects"
    assert bundled["density"][1]["expected"]["kind"] == "confounded"
    assert bundled["layer"][1]["expected"]["where"] == {"height_m": [700.0, 450.0]}
    assert bundled["gust"][1]["expected"]["where"] == {"time_s": [50.0, 70.0]}
    assert bundled["coning"][1]["expected"]["where"] == {"period_s": 14.0}


def test_each_hidden_effect_moves_the_trajectory_by_several_sigmas(bundled, gen):
    # with: the measurements minus the generator's noise (its documented seed stream); without: the
    # truth's release flown through the truth's wind with no hidden physics. For the control the two
    # agree to rounding, which also proves the noise and the simulation are reproduced exactly.
    for name, (data, truth) in bundled.items():
        with_, without = gen.clean_with_and_without(name, data, truth)
        sig = truth["noise"]["sigmas"]
        dev = {c: float(np.max(np.abs(with_[c] - without[c]))) / sig[c] for c in PAPER_CHANNELS}
        if name == "control":
            assert max(dev.values()) < 1e-6, dev
            continue
        assert max(dev.values()) > 5.0, (name, dev)
        saved = truth["detectability"]["max_abs_difference_in_sigmas"]
        assert all(abs(dev[c] - saved[c]) < 1e-6 for c in PAPER_CHANNELS), (name, dev, saved)
    # where each effect should show
    d = {n: t["detectability"]["max_abs_difference_in_sigmas"] for n, (_, t) in bundled.items()}
    assert d["layer"]["Z"] > 5 and d["layer"]["Zdot"] > 5 and max(d["layer"]["X"], d["layer"]["Y"]) < 1
    assert min(d["gust"]["Xdot"], d["gust"]["Ydot"]) > 5 and d["gust"]["Z"] < 1
    assert min(d["spin_glide"]["Xdot"], d["spin_glide"]["Ydot"]) > 5
    assert min(d["coning"]["Xdot"], d["coning"]["Ydot"]) > 5
    assert d["density"]["Z"] > 5 and max(d["density"]["X"], d["density"]["Y"]) < 1
    # the layer stays a layer: nothing above 700 m nor below 450 m
    data, truth = bundled["layer"]
    with_, without = gen.clean_with_and_without("layer", data, truth)
    above = -without["Z"] > 700.0
    assert np.max(np.abs(with_["Zdot"] - without["Zdot"])[above]) < 1e-6
    below = -with_["Z"] < 450.0
    dzdot = with_["Zdot"] - without["Zdot"]
    assert np.ptp(dzdot[below][3:]) < 0.05  # back to the same descent rate once out of the layer


def test_the_generator_reproduces_a_file(bundled, gen):
    # the control reuses the compiled no-effect simulation (a scenario with an effect would add a
    # ~15 s compile); the parts the control does not exercise are checked without simulating
    data, truth = gen.build("control")
    file_data, file_truth = bundled["control"]
    for c in file_data.columns:
        np.testing.assert_allclose(data.column(c), file_data.column(c), rtol=0, atol=1e-9)
    assert truth["y0"] == pytest.approx(file_truth["y0"], abs=1e-12)
    for name, (_, file_truth) in bundled.items():
        sc = gen.SCENARIOS[name]
        assert file_truth["seed"] == sc["seed"]
        assert file_truth["hidden_params"] == {f"{label}.{k}": float(np.asarray(v))
                                               for label, e in sc["effects"]().items() for k, v in vars(e).items()}
        y0 = gen.release_y0(name)
        if y0 is not None:  # density: released in steady descent in the thinner air
            assert dict(zip(file_truth["y0"], y0.tolist())) == pytest.approx(file_truth["y0"], abs=1e-12)
    assert bundled["density"][1]["hidden_params"] == {"air.ratio": 0.93}


def _imports_and_names(path: Path):
    tree = ast.parse(path.read_text())
    modules, names = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            modules |= {a.name for a in node.names}
            names |= {a.name.split(".")[-1] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            modules.add(node.module or "")
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.Name):
            names.add(node.id)
        elif isinstance(node, ast.Attribute):
            names.add(node.attr)
    return modules, names


def test_the_generator_uses_no_library_effect_class():
    library_classes = {type(e).__name__ if not isinstance(e, type) else e.__name__ for e in ps.EFFECT_LIBRARY.values()}
    assert library_classes  # the check means something
    for path in (GENERATOR, EFFECTS_FILE):
        modules, names = _imports_and_names(path)
        assert not any(m.startswith(("parasim_jax.model._library", "parasim_jax.diagnose")) for m in modules), modules
        assert not any("_library" in m for m in modules), modules
        assert not names & (library_classes | {"EFFECT_LIBRARY", "effect_library", "true_effects"}), names & library_classes
