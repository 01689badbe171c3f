"""Generate the bundled synthetic flight test ``data/synthetic_g12.{csv,json}`` and its truth.

A paper-like test case for the SPSA study (Kothandaraman & Rotea 2005): the G-12 model with
"true" parameters inside the paper's bounds but away from the nominal model
(``parasim_jax.data.TRUE_PARAMS``), released at 1,200 m with a 3 deg swing, flown through a
smooth seeded wind (knots every 5 s, like the paper's Figs 7-8), sampled at 1 Hz for 120 s
(121 samples) with GPS-like white noise (``GPSNoise()``: 1.5 m horizontal / 3 m vertical
position, 0.1 / 0.2 m/s velocity, 1 sigma).

Writes

* ``synthetic_g12.csv`` + ``synthetic_g12.json`` -- the measurements (``read_flight_data``);
* ``synthetic_g12.truth.json`` -- the truth (``read_truth``), kept apart from the measurements.

Re-running the script reproduces the files (same seed, same parasim_jax version, x64 CPU).

Usage: ``python data/make_synthetic_flights.py``
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import parasim_jax as ps  # noqa: F401  (switches on x64)
from parasim_jax.data import GPSNoise, make_synthetic_flight, noise_floor, read_flight_data, write_flight_data, write_truth

SEED = 20050901
NAME = "synthetic_g12"
DURATION, RATE_HZ = 120.0, 1.0
HERE = Path(__file__).resolve().parent


def main() -> None:
    data, truth = make_synthetic_flight(seed=SEED, duration=DURATION, rate_hz=RATE_HZ, noise=GPSNoise(), name=NAME)
    meta = dict(data.metadata)
    meta["description"] = (
        "Bundled synthetic G-12 drop test for the SPSA study (not measured data): the parasim_jax 6-DOF model "
        "with 'true' parameters away from the nominal model, released at 1,200 m, flown through a smooth seeded "
        "wind and sampled at 1 Hz for 120 s like a GPS receiver, with white noise. The truth is in "
        f"{NAME}.truth.json, kept apart from the measurements."
    )
    meta["generator_script"] = "data/make_synthetic_flights.py"
    meta["truth_file"] = f"{NAME}.truth.json"
    data = type(data)(t=data.t, channels=data.channels, inputs=data.inputs, units=data.units, metadata=meta)
    csv_path, json_path = write_flight_data(data, HERE / f"{NAME}.csv")
    truth["generator_script"] = "data/make_synthetic_flights.py"
    truth_path = write_truth(truth, HERE / f"{NAME}.truth.json")
    back = read_flight_data(csv_path)
    assert all(np.array_equal(back.column(c), data.column(c)) for c in data.columns)

    print(f"wrote {csv_path.name}, {json_path.name} ({len(data)} rows) and {truth_path.name} in {HERE}")
    print(data.summary())
    print("true parameters:", ", ".join(f"{k}={v:g}" for k, v in truth["params"].items()))
    print("true y0:", ", ".join(f"{k}={v:.4g}" for k, v in truth["y0"].items()))
    print(f"noise floor E[sum_k e_k^T e_k] (P = I) = {noise_floor(truth, np.ones(6)):.1f}")


if __name__ == "__main__":
    main()
