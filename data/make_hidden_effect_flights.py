"""Generate the hidden-effect flight tests ``data/hidden_effects/*`` and their truths.

Each scenario is the bundled synthetic G-12 drop (``make_synthetic_flights.py``: true
parameters ``TRUE_PARAMS``, release at 1,200 m, 120 s at 1 Hz, GPS-like white noise,
a smooth seeded wind) with one physical effect hidden in the truth that the nominal model
lacks, at a realistic size. The recorded wind (the CSV's inputs) is what an instrument
would record -- the wind *before* the hidden effect changes it. The control hides nothing.

| scenario | hidden effect | size |
|---|---|---|
| ``wind_bias`` | recorded wind off by a constant | (-0.5, +0.5) m/s north/east |
| ``wind_scale`` | recorded wind too weak (surface anemometer) | true = 1.2 x recorded |
| ``wind_shear`` | wind grows with height above the ground station | (+1.0, -0.8) m/s per km |
| ``glide`` | an asymmetric canopy glides along its body x axis | C_x = 0.04 (~0.5 m/s) |
| ``control`` | none | -- |

Writes ``<scenario>.csv`` + ``<scenario>.json`` (measurements, ``read_flight_data``) and
``<scenario>.truth.json`` (``read_truth``; the hidden effect under ``effects`` and
``effect_params``), kept apart. Re-running reproduces the files (x64 CPU).

Usage: ``python data/make_hidden_effect_flights.py``
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import parasim_jax as ps  # noqa: F401  (switches on x64)
from parasim_jax.data import GPSNoise, make_synthetic_flight, read_flight_data, write_flight_data, write_truth
from parasim_jax.model._library import Glide, WindBias, WindScale, WindShear

HERE = Path(__file__).resolve().parent / "hidden_effects"
DURATION, RATE_HZ = 120.0, 1.0
SCENARIOS = {
    # name: (seed, {label: effect}, plain words)
    "wind_bias": (101, {"wind_bias": WindBias(north=-0.5, east=0.5)}, "the recorded wind is off by (-0.5, +0.5) m/s"),
    "wind_scale": (102, {"wind_scale": WindScale(factor=1.2)}, "the true wind is 1.2 x the recorded wind"),
    "wind_shear": (103, {"wind_shear": WindShear(north=1.0, east=-0.8)},
                   "the wind grows by (+1.0, -0.8) m/s per km of height above the recording station"),
    "glide": (104, {"glide": Glide(x=0.04)}, "the canopy glides along its body x axis with C_x = 0.04"),
    "control": (105, {}, "no hidden effect"),
}


def main() -> None:
    HERE.mkdir(exist_ok=True)
    for name, (seed, effects, words) in SCENARIOS.items():
        data, truth = make_synthetic_flight(seed=seed, duration=DURATION, rate_hz=RATE_HZ, noise=GPSNoise(),
                                            effects=effects, name=f"hidden_{name}")
        meta = dict(data.metadata)
        meta["description"] = (
            f"Synthetic G-12 drop test with a hidden effect for the missing-physics search (not measured data): "
            f"{words}. The nominal parasim_jax model lacks it; the truth is in {name}.truth.json."
        )
        meta["generator_script"] = "data/make_hidden_effect_flights.py"
        meta["truth_file"] = f"{name}.truth.json"
        data = type(data)(t=data.t, channels=data.channels, inputs=data.inputs, units=data.units, metadata=meta)
        csv_path, _ = write_flight_data(data, HERE / f"{name}.csv")
        truth["generator_script"] = "data/make_hidden_effect_flights.py"
        truth["hidden_effect"] = words
        write_truth(truth, HERE / f"{name}.truth.json")
        back = read_flight_data(csv_path)
        assert all(np.array_equal(back.column(c), data.column(c)) for c in data.columns)
        print(f"{name}: {len(data)} rows, seed {seed}, {words}")


if __name__ == "__main__":
    main()
