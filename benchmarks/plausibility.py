"""The dataset checks of ``ps.check_plausibility``: false alarms by simulation, and what they catch.

1. **False alarms.** Clean flights: five noise-free synthetic G-12 descents (seeds 1-5, each with
   its own seeded wind; ``ps.make_synthetic_flight`` with zero noise), each with many draws of
   the bundled flight's white noise added (X, Y 1.5 m; Z 3 m; Xdot, Ydot 0.1 m/s; Zdot
   0.2 m/s; 121 samples at 1 Hz) and, separately, with a correlated GPS error added
   (Gauss-Markov, 2 m horizontal and 4 m vertical, 30 s). Reported: the fraction of flights with
   any spike, and with any finding at all.
2. **Detection.** One spike of k sigma added to Z (or Xdot) at a random row of a clean flight:
   the fraction found, at the row it was put.
3. **The usual mistakes** on the bundled flight: positions in feet, time in milliseconds, Z as
   altitude, Zdot positive up, the wind as the direction it blows from, a dead channel, a
   flight below the datum, one 500 m spike in Z.

Usage: ``python benchmarks/plausibility.py [--quick]`` -> ``results/plausibility.{json,md}``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, machine_info, write_results  # noqa: E402

import parasim_jax as ps  # noqa: E402
from parasim_jax.data._plausibility import SPIKE_THRESHOLD, check_plausibility  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / "data" / "synthetic_g12.csv"
SIGMA = {"X": 1.5, "Y": 1.5, "Z": 3.0, "Xdot": 0.1, "Ydot": 0.1, "Zdot": 0.2}


def clean_flights(seeds=(1, 2, 3, 4, 5)):
    zero = ps.GPSNoise(sigma_pos_h=0.0, sigma_pos_v=0.0, sigma_vel_h=0.0, sigma_vel_v=0.0)
    return [ps.make_synthetic_flight(seed=s, noise=zero)[0] for s in seeds]


def with_noise(clean, rng, gm=False):
    ch = {}
    n = clean.t.size
    for c, v in clean.channels.items():
        e = rng.normal(0.0, SIGMA[c], n)
        if gm and c in ("X", "Y", "Z"):
            s, a = (4.0 if c == "Z" else 2.0), np.exp(-1.0 / 30.0)
            g = np.empty(n)
            g[0] = rng.normal(0.0, s)
            for k in range(1, n):
                g[k] = a * g[k - 1] + s * np.sqrt(1 - a * a) * rng.normal()
            e = e + g
        ch[c] = np.asarray(v) + e
    return ps.FlightData(t=clean.t, channels=ch, inputs=dict(clean.inputs), units=dict(clean.units),
                         metadata=dict(clean.metadata))


def false_alarms(cleans, n_per, rng, gm):
    any_spike = any_finding = 0
    kinds: dict = {}
    total = 0
    for c in cleans:
        for _ in range(n_per):
            r = check_plausibility(with_noise(c, rng, gm))
            total += 1
            any_spike += bool(r.spikes)
            any_finding += not r.ok
            for f in r.findings:
                kinds[f.kind] = kinds.get(f.kind, 0) + 1
    return {"n_flights": total, "any_spike": any_spike / total, "any_finding": any_finding / total, "kinds": kinds}


def detection(cleans, ks, n_per, rng, channel):
    out = {}
    for k in ks:
        hit = 0
        total = 0
        for c in cleans:
            for _ in range(n_per):
                d = with_noise(c, rng)
                i = int(rng.integers(0, d.t.size))
                ch = {kk: np.array(v) for kk, v in d.channels.items()}
                ch[channel][i] += rng.choice([-1, 1]) * k * SIGMA[channel]
                r = check_plausibility(ps.FlightData(t=d.t, channels=ch, inputs=dict(d.inputs), units=dict(d.units)))
                hit += i in r.spikes.get(channel, ())
                total += 1
        out[str(k)] = hit / total
    return out


def mistakes():
    base = ps.read_flight_data(DATA)

    def make(t=None, **changes):
        ch = {k: np.array(v) for k, v in base.channels.items()}
        inputs = {k: np.array(v) for k, v in base.inputs.items()}
        for k, f in changes.items():
            if k in ch:
                ch[k] = f(ch[k])
            else:
                inputs[k] = f(inputs[k])
        return ps.FlightData(t=base.t if t is None else t, channels=ch, inputs=inputs, units=dict(base.units))

    cases = {
        "clean (the bundled flight)": base,
        "positions in feet": make(X=lambda x: x / 0.3048, Y=lambda x: x / 0.3048, Z=lambda x: x / 0.3048),
        "time in milliseconds": make(t=np.asarray(base.t) * 1000.0),
        "Z as altitude (positive up)": make(Z=lambda z: -z),
        "Zdot positive up": make(Zdot=lambda v: -v),
        "wind as the direction it blows from": make(wind_x=lambda w: -w, wind_y=lambda w: -w),
        "dead Zdot channel": make(Zdot=lambda v: np.full_like(v, v[0])),
        "below the datum (datum 1,300 m too high)": make(Z=lambda z: z + 1300.0),
        "one 500 m spike in Z at row 57": make(Z=lambda z: z + 500.0 * (np.arange(z.size) == 56)),
    }
    out = {}
    for name, d in cases.items():
        r = check_plausibility(d)
        out[name] = {"kinds": sorted({f.kind for f in r.findings}), "messages": [f.message for f in r.findings]}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    rng = np.random.default_rng(20261220)
    cleans = clean_flights()
    n_per = 40 if args.quick else 400
    fa_white = false_alarms(cleans, n_per, rng, gm=False)
    fa_gm = false_alarms(cleans, n_per // 2, rng, gm=True)
    ks = (6, 8, 10, 12, 15, 20, 50)
    det_z = detection(cleans, ks, n_per // 10, rng, "Z")
    det_v = detection(cleans, ks, n_per // 10, rng, "Xdot")
    mis = mistakes()
    res = {"machine": machine_info(), "spike_threshold": SPIKE_THRESHOLD, "false_alarms_white": fa_white,
           "false_alarms_gauss_markov": fa_gm, "detection_Z": det_z, "detection_Xdot": det_v, "mistakes": mis}
    md = ["# Dataset plausibility checks", "",
          f"`python benchmarks/plausibility.py{' --quick' if args.quick else ''}`, {res['machine']['date']}, commit "
          f"{res['machine'].get('git_commit', '?')[:10]}. Spike threshold {SPIKE_THRESHOLD:g} robust SD.", "",
          "## False alarms on clean flights (121 samples, 6 channels)", "",
          "| noise | flights | with a spike flagged | with any finding |", "|---|---|---|---|",
          f"| white (the bundled flight's sigmas) | {fa_white['n_flights']} | {fa_white['any_spike']:.2%} | "
          f"{fa_white['any_finding']:.2%} |",
          f"| white + Gauss-Markov GPS error (2 m / 4 m, 30 s) | {fa_gm['n_flights']} | {fa_gm['any_spike']:.2%} | "
          f"{fa_gm['any_finding']:.2%} |", "",
          "## One spike of k sigma: fraction found at its row", "",
          "| k | " + " | ".join(str(k) for k in ks) + " |", "|---|" + "---|" * len(ks),
          "| Z (sigma 3 m) | " + " | ".join(f"{det_z[str(k)]:.0%}" for k in ks) + " |",
          "| Xdot (sigma 0.1 m/s) | " + " | ".join(f"{det_v[str(k)]:.0%}" for k in ks) + " |", "",
          "## The usual mistakes, made on the bundled flight", "", "| case | findings |", "|---|---|"]
    for name, r in mis.items():
        md.append(f"| {name} | {', '.join(r['kinds']) or 'none'} |")
    md += ["", "The messages, in full:", ""]
    for name, r in mis.items():
        for m in r["messages"]:
            md.append(f"- *{name}*: {m}")
    write_results(RESULTS_DIR, "plausibility", res, "\n".join(md) + "\n", quick=args.quick)


if __name__ == "__main__":
    main()
