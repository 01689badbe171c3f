"""Generate the discovery flight tests ``data/discovery/*`` and their truths.

Proving ground for the missing-physics search: each scenario is the bundled synthetic
G-12 drop (``make_synthetic_flight``: true parameters ``TRUE_PARAMS``, release at 1,200 m,
120 s at 1 Hz, ``GPSNoise()``, a smooth seeded wind) with physics hidden in the truth that
was written *independently* of the library's effect classes: the effects are defined in
``data/_independent_effects.py`` from first principles, through the public
``parasim_jax.AbstractEffect`` hooks only; nothing here imports the library's effect
library. Synthetic, not measured.

| scenario | hidden physics (``_independent_effects``) | size | seed |
|---|---|---|---|
| ``layer`` | rising air between 450 and 700 m height, raised-cosine edges 50 m wide (``RisingAirLayer``) | +1.2 m/s up (full from 500 to 650 m) | 201 |
| ``gust`` | a horizontal wind change from t = 50 s to 70 s, 5 s raised-cosine ramps (``TimedGust``) | (-1.2, +1.6) m/s north/east, 2.0 m/s | 202 |
| ``spin_glide`` | a yaw torque spinning the canopy up to a steady rate (``SpinTorque``) and a body-x force (``BodyXLift``): the glide direction turns with the heading | 2 pi / 60 rad/s (tau 5 s); C = 0.07 (~0.85 m/s through the air) | 203 |
| ``coning`` | a horizontal force at the canopy whose NED direction turns once per 14 s (``RotatingSideForce``) | 1,500 N (~1.4 m/s velocity loops) | 204 |
| ``density`` | the air is 7 % thinner than the model atmosphere at all heights (``ThinAir``); released in steady descent in that air | ratio 0.93 | 205 |
| ``control`` | none | -- | 206 |

The recorded wind (the CSV's ``wind_x, wind_y``) is the wind *before* any hidden effect
changes it, as an instrument would record it. In ``density`` the release state is the
steady descent in the thinner air (``release_state`` with C_d scaled by 0.93, which is the
same product rho C_d); everywhere else it is ``make_synthetic_flight``'s default.

Writes ``<scenario>.csv`` + ``<scenario>.json`` (``read_flight_data``) and
``<scenario>.truth.json`` (``read_truth``), kept apart. The truth adds to the usual entries:
``hidden_effect`` (plain words), ``hidden_params`` (``"label.field": value``, the effects'
own field names), ``effects`` (class, module and fields, as ``make_synthetic_flight`` writes
them; ``effect_params`` stays empty because these classes declare no estimable parameters),
``expected`` (the machine-readable expected answer of a missing-physics search: ``kind`` is
``effect`` / ``confounded`` / ``none``, with ``quantity``, ``value`` and ``where``) and
``detectability`` (the largest difference between the clean trajectories with and without
the hidden physics, in noise sigmas per channel). Re-running reproduces the files (x64 CPU).

Usage: ``python data/make_discovery_flights.py``
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

import parasim_jax as ps  # noqa: F401  (switches on x64)
from parasim_jax.data import (
    PAPER_CHANNELS,
    TRUE_PARAMS,
    GPSNoise,
    make_synthetic_flight,
    read_flight_data,
    release_state,
    synthetic_wind,
    true_params,
    true_wind,
    true_y0,
    write_flight_data,
    write_truth,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _independent_effects import (  # noqa: E402
    BodyXLift,
    RisingAirLayer,
    RotatingSideForce,
    SpinTorque,
    ThinAir,
    TimedGust,
    window,
)

HERE = Path(__file__).resolve().parent / "discovery"
SCRIPT = "data/make_discovery_flights.py"
DURATION, RATE_HZ = 120.0, 1.0
NOISE = GPSNoise()
SPIN_RATE = 2 * math.pi / 60.0  # one turn per minute
DENSITY_RATIO = 0.93
CD0_TRUE = float(TRUE_PARAMS.cd_offset) + float(TRUE_PARAMS.cd_scale) * 0.80  # 0.74

SCENARIOS = {
    "layer": dict(
        seed=201,
        effects=lambda: {"layer": RisingAirLayer(up=1.2, bottom=450.0, top=700.0, taper=50.0)},
        words=("a layer of rising air between 450 m and 700 m above the datum: +1.2 m/s upward from 500 m to "
               "650 m, faded to zero over 50 m at each edge with a raised cosine; no vertical air motion "
               "outside the layer"),
        expected={"kind": "effect", "quantity": "vertical air velocity (updraft), m/s, positive up", "value": 1.2,
                  "where": {"height_m": [700.0, 450.0]}},
    ),
    "gust": dict(
        seed=202,
        effects=lambda: {"gust": TimedGust(north=-1.2, east=1.6, t_start=50.0, t_end=70.0, ramp=5.0)},
        words=("a horizontal wind change of (-1.2, +1.6) m/s north/east (2.0 m/s) that is not in the recorded "
               "wind: it ramps in from t = 50 s to 55 s, holds to 65 s and ramps out by 70 s (raised cosines)"),
        expected={"kind": "effect", "quantity": "horizontal wind change (north, east), m/s", "value": [-1.2, 1.6],
                  "magnitude": 2.0, "where": {"time_s": [50.0, 70.0]}},
    ),
    "spin_glide": dict(
        seed=203,
        effects=lambda: {"spin": SpinTorque(rate=SPIN_RATE, gain=0.2), "lift": BodyXLift(coefficient=0.07)},
        words=("two effects at once: a yaw torque N = I_zz * 0.2/s * (2 pi/60 rad/s - r) that spins the canopy up "
               "(time constant 5 s) to a steady one turn per 60 s, and a force 0.07 * qbar * S_ref along the body "
               "x axis at the canopy centroid (a glide of about 0.85 m/s through the air); the glide direction "
               "turns with the heading, so the air-relative drift rotates once per ~60 s. Either alone: the spin "
               "is nearly invisible in X..Zdot (the canopy is axisymmetric), the glide a steady drift"),
        expected={"kind": "effect",
                  "quantity": "glide (air-relative horizontal drift along the body x axis) whose direction rotates "
                              "with a steady spin",
                  "components": [
                      {"quantity": "steady yaw (spin) rate, rad/s", "value": SPIN_RATE},
                      {"quantity": "body-x force coefficient (force / (qbar S_ref))", "value": 0.07},
                  ],
                  "where": {"period_s": 60.0}},
    ),
    "coning": dict(
        seed=204,
        effects=lambda: {"coning": RotatingSideForce(amplitude=1500.0, period=14.0, phase=0.0)},
        words=("coning: a horizontal force of 1,500 N (0.144 of the weight) at the canopy centroid whose NED "
               "direction turns steadily, from north towards east (clockwise seen from above), once every 14 s; "
               "it drives horizontal velocity loops of about 1.4 m/s"),
        expected={"kind": "effect", "quantity": "rotating horizontal force, N (periodic horizontal velocity loops)",
                  "value": 1500.0, "where": {"period_s": 14.0}},
    ),
    "density": dict(
        seed=205,
        effects=lambda: {"air": ThinAir(ratio=DENSITY_RATIO)},
        words=("a hot day: the true air density is 0.93 times the model atmosphere's (ISA) at every height, and "
               "the load is released in steady descent in that thinner air. In steady descent only the product "
               "rho * C_d matters, so this cannot be told apart from a 7 % lower drag coefficient "
               "(C_d,eff = 0.93 * 0.74 = 0.688)"),
        expected={"kind": "confounded", "quantity": "air density ratio (true / model atmosphere)",
                  "value": DENSITY_RATIO, "confounded_with": "drag coefficient (rho * C_d enters as a product)",
                  "equivalent": {"cd0_true": CD0_TRUE, "cd0_effective": DENSITY_RATIO * CD0_TRUE},
                  "where": {"height_m": "all"}},
    ),
    "control": dict(
        seed=206,
        effects=lambda: {},
        words="no hidden effect",
        expected={"kind": "none"},
    ),
}


def _wind_stream(seed: int):
    """The wind ``make_synthetic_flight(seed)`` draws (its documented SeedSequence(seed).spawn(2) streams)."""
    wind_ss, _ = np.random.SeedSequence(seed).spawn(2)
    return synthetic_wind(np.random.default_rng(wind_ss), DURATION)


def noise_record(seed: int, ts) -> dict:
    """The noise ``make_synthetic_flight(seed)`` adds (its second seed stream, ``GPSNoise.sample``)."""
    _, noise_ss = np.random.SeedSequence(seed).spawn(2)
    return NOISE.sample(np.random.default_rng(noise_ss), ts, PAPER_CHANNELS)


def release_y0(name: str):
    """The release state of a scenario (None: the generator's default)."""
    if name != "density":
        return None
    seed = SCENARIOS[name]["seed"]
    w0 = np.asarray(_wind_stream(seed)(0.0, np.array([0.0, 0.0, -1200.0])))
    thin = ps.ModelParams(**{**{n: float(getattr(TRUE_PARAMS, n)) for n in ps.ModelParams.NAMES},
                             "cd_offset": DENSITY_RATIO * float(TRUE_PARAMS.cd_offset),
                             "cd_scale": DENSITY_RATIO * float(TRUE_PARAMS.cd_scale)})
    return release_state(ps.G12(), thin, w0[:2])


def build(name: str):
    """``(data, truth)`` of one scenario, in memory (no detectability entry)."""
    sc = SCENARIOS[name]
    effects = sc["effects"]()
    data, truth = make_synthetic_flight(seed=sc["seed"], duration=DURATION, rate_hz=RATE_HZ, noise=NOISE,
                                        y0=release_y0(name), effects=effects, name=f"discovery_{name}")
    meta = dict(data.metadata)
    meta["description"] = (
        f"Synthetic G-12 drop test for the missing-physics search (not measured data), with physics hidden in the "
        f"truth written independently of the library's effect classes: {sc['words']}. The truth is in "
        f"{name}.truth.json."
    )
    meta["generator_script"] = SCRIPT
    meta["truth_file"] = f"{name}.truth.json"
    data = type(data)(t=data.t, channels=data.channels, inputs=data.inputs, units=data.units, metadata=meta)
    truth["generator_script"] = SCRIPT
    truth["effects_module"] = "data/_independent_effects.py"
    truth["hidden_effect"] = sc["words"]
    truth["hidden_params"] = {f"{label}.{k}": float(np.asarray(v)) for label, e in effects.items()
                              for k, v in vars(e).items()}
    truth["expected"] = dict(sc["expected"])
    if name == "density":
        truth["release_note"] = "released in steady descent in the thinner air (C_d scaled by 0.93 in release_state)"
    return data, truth


def clean_with_and_without(name: str, data, truth):
    """The clean trajectory with the hidden physics (measured minus the regenerated noise) and without
    it (simulated from the truth's release state and wind), ``{channel: (n,)}`` each."""
    ts = np.asarray(data.t)
    err = noise_record(truth["seed"], ts)
    with_ = {c: np.asarray(data.column(c)) - err[c] for c in PAPER_CHANNELS}
    sol = truth["solver"]
    w = truth["wind"]  # the saved true knot table (horizontal, as generated: the same compiled shape)
    wind = ps.TimeTableWind.from_table(np.asarray(w["t"]), np.stack([w["wind_x"], w["wind_y"]], axis=1))
    traj = ps.simulate(ps.G12(), true_y0(truth), ts, params=true_params(truth), wind=wind,
                       rtol=sol["rtol"], atol=sol["atol"], max_steps=sol["max_steps"])
    without = {c: np.asarray(traj.outputs[c]) for c in PAPER_CHANNELS}
    return with_, without


def detectability(data, truth, with_, without) -> dict:
    sig = truth["noise"]["sigmas"]
    out = {"max_abs_difference_in_sigmas": {c: float(np.max(np.abs(with_[c] - without[c])) / sig[c])
                                            for c in PAPER_CHANNELS},
           "note": "clean trajectory with the hidden physics minus the same release flown without it"}
    dvh = np.hypot(with_["Xdot"] - without["Xdot"], with_["Ydot"] - without["Ydot"])
    out["max_horizontal_velocity_change_m_s"] = float(dvh.max())
    out["max_vertical_velocity_change_m_s"] = float(np.max(np.abs(with_["Zdot"] - without["Zdot"])))
    return out


def main() -> None:
    HERE.mkdir(exist_ok=True)
    for name, sc in SCENARIOS.items():
        data, truth = build(name)
        if name == "density":  # the y0 above used the wind make_synthetic_flight drew
            assert np.allclose(true_wind(truth).table.y[:, :2], _wind_stream(sc["seed"]).table.y[:, :2], 0, 0)
        with_, without = clean_with_and_without(name, data, truth)
        truth["detectability"] = detectability(data, truth, with_, without)
        ts = np.asarray(data.t)
        if name == "layer":
            e = sc["effects"]()["layer"]
            inside = np.asarray(window(-with_["Z"], e.bottom, e.top, e.taper)) > 0
            truth["expected"]["also"] = {"time_s_in_layer_approx": [float(ts[inside][0]), float(ts[inside][-1])]}
        if name == "spin_glide":
            late = ts >= 20.0
            air = np.hypot(with_["Xdot"] - data.column("wind_x"), with_["Ydot"] - data.column("wind_y"))
            truth["detectability"]["mean_air_relative_horizontal_speed_m_s_after_20s"] = float(air[late].mean())
        csv_path, _ = write_flight_data(data, HERE / f"{name}.csv")
        write_truth(truth, HERE / f"{name}.truth.json")
        back = read_flight_data(csv_path)
        assert all(np.array_equal(back.column(c), data.column(c)) for c in data.columns)
        d = truth["detectability"]["max_abs_difference_in_sigmas"]
        print(f"{name}: seed {sc['seed']}, max |with - without| / sigma: "
              + ", ".join(f"{c} {v:.1f}" for c, v in d.items()))


if __name__ == "__main__":
    main()
