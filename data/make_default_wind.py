"""Generate the bundled default wind input, ``data/default_wind.csv`` (+ JSON sidecar).

A smooth, slowly varying horizontal wind in the spirit of the paper's Figs 7-8 (Junge's
drop-test wind, which we do not have): wind_x (north) drifts from about 2 to 5 m/s and
wind_y (east) from about -1 to -3 m/s over 150 s. Each component is a deterministic trend
plus a small seeded sum of low-frequency sinusoids (periods >= 60 s), so the table is
smooth at its 5 s spacing. Re-running the script reproduces the files bit for bit.

Usage: ``python data/make_default_wind.py``
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

SEED = 20050905
T_END, DT = 150.0, 5.0
HERE = Path(__file__).resolve().parent


def make_wind(seed: int = SEED) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``(t, wind_x, wind_y)`` [s, m/s, m/s] sampled every ``DT`` s from 0 to ``T_END``."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, T_END + DT / 2, DT)
    s = t / T_END  # 0..1
    # smooth trends (cosine ramp: zero slope at both ends)
    ramp = 0.5 - 0.5 * np.cos(np.pi * s)
    trend_x = 2.0 + 3.0 * ramp  # 2 -> 5 m/s
    trend_y = -1.0 - 2.0 * ramp  # -1 -> -3 m/s

    def gusts(amplitude: float) -> np.ndarray:
        periods = rng.uniform(60.0, 160.0, size=3)
        phases = rng.uniform(0.0, 2 * np.pi, size=3)
        amps = amplitude * rng.uniform(0.5, 1.0, size=3) / 3
        # taper to zero at the ends so the end values stay near the trend's 2/5 and -1/-3
        taper = np.sin(np.pi * s)
        return taper * sum(a * np.sin(2 * np.pi * t / p + ph) for a, p, ph in zip(amps, periods, phases))

    wind_x = trend_x + gusts(0.6)
    wind_y = trend_y + gusts(0.4)
    return t, np.round(wind_x, 4), np.round(wind_y, 4)


def main() -> None:
    t, wx, wy = make_wind()
    csv_path = HERE / "default_wind.csv"
    with open(csv_path, "w", newline="") as f:
        f.write("t,wind_x,wind_y\n")
        for row in zip(t, wx, wy):
            f.write(f"{row[0]:.1f},{row[1]:.4f},{row[2]:.4f}\n")
    meta = {
        "description": (
            "Synthetic horizontal wind for the default G-12 drop, smooth and slowly varying like the "
            "paper's Figs 7-8 (not the paper's data). NED components: velocity of the air mass toward "
            "north (wind_x) and east (wind_y); no vertical wind."
        ),
        "columns": {
            "t": {"unit": "s", "description": "time since release"},
            "wind_x": {"unit": "m/s", "description": "wind toward north (NED X)"},
            "wind_y": {"unit": "m/s", "description": "wind toward east (NED Y)"},
        },
        "frame": "NED",
        "n_rows": int(t.size),
        "generator": "data/make_default_wind.py",
        "seed": SEED,
        "interpolation": "parasim_jax.TimeTableWind (clamped cubic spline, held constant outside the table)",
    }
    (HERE / "default_wind.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"wrote {csv_path} ({t.size} rows) and {HERE / 'default_wind.json'}")
    print(f"wind_x {wx.min():.2f}..{wx.max():.2f} m/s, wind_y {wy.min():.2f}..{wy.max():.2f} m/s")


if __name__ == "__main__":
    main()
