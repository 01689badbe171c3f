"""A synthetic AltOS-style log of a known flight, written without any parasim_jax code.

The truth: a pad phase, a boost to apogee, a drogue descent at 25 m/s, a main descent at
6 m/s and a landing; the day's atmosphere is a troposphere with ground temperature T0 and
pressure p0 (the barometric formula written out here, independently of the library); GPS
fixes at 1 Hz, positions from a spherical Earth (radius 6,371 km) and altitude with 2 m
noise; a barometer at 10 Hz with 2 Pa noise, every 7th row written twice (a logger's double
write), sentinels for the GPS dops, and ejection-charge spikes at known rows.
"""

from __future__ import annotations

import math

import numpy as np

G0, R_AIR = 9.80665, 287.05287
HEADER = ("version,serial,flight,call,time,state,state_name,acceleration,pressure,altitude,height,speed,temperature,"
          "nsat,latitude,longitude,altitude,year,month,day,hour,minute,second,pdop,hdop,vdop")
SITE = dict(lat=32.94, lon=-106.91, elevation=1400.0)
T0_C, P0, LAPSE = 30.0, 87000.0, -0.0065
EVENTS = dict(launch=2.0, apogee=22.0, main=62.0)  # the landing is where the height reaches 0 (below)


_BURNOUT = 1.3  # s after launch: 100 m/s^2 of thrust up to 130 m/s, then a steady deceleration to apogee


def vertical_speed(t):
    """The true climb rate [m/s], with finite accelerations: 100 m/s^2 of boost to burnout,
    a linear deceleration to apogee, a drogue descent approaching 25 m/s at g, a main
    opening that decelerates to 6 m/s (4 g at first, time constant 0.5 s), and a stop at
    touchdown."""
    t = np.asarray(t, dtype=float)
    la, ap, ma = EVENTS["launch"], EVENTS["apogee"], EVENTS["main"]
    tb = la + _BURNOUT
    v_b = 100.0 * _BURNOUT
    boost = np.where(t < tb, 100.0 * (t - la), v_b * (ap - t) / (ap - tb))
    drogue = -25.0 * np.tanh(G0 * (t - ap) / 25.0)
    v_ma = -25.0 * np.tanh(G0 * (ma - ap) / 25.0)
    main = -6.0 + (v_ma + 6.0) * np.exp(-(t - ma) / 0.5)
    return np.select([t < la, t < ap, t < ma], [0.0 * t, boost, drogue], main)


_FINE = np.arange(0.0, 400.0, 0.001)
_H_FINE = np.concatenate([[0.0], np.cumsum(0.5 * (vertical_speed(_FINE[1:]) + vertical_speed(_FINE[:-1])) * 0.001)])
_TOUCH = int(np.flatnonzero((_FINE > EVENTS["main"]) & (_H_FINE <= 0.0))[0])
_H_FINE[_TOUCH:] = 0.0  # on the ground
EVENTS["landing"] = float(_FINE[_TOUCH])


def height(t):
    """The true height above the pad [m] at log times ``t`` (the integral of the climb rate)."""
    return np.interp(np.asarray(t, dtype=float), _FINE, _H_FINE)


def pressure(h):
    T0 = T0_C + 273.15
    return P0 * (1 + LAPSE * h / T0) ** (-G0 / (LAPSE * R_AIR))


def drift(t):
    """North/east position of the true flight [m]: a steady drift plus a circle."""
    t = np.asarray(t, dtype=float)
    s = np.clip(t - EVENTS["launch"], 0, None) * (t < EVENTS["landing"]) + (t >= EVENTS["landing"]) * (
        EVENTS["landing"] - EVENTS["launch"])
    return 3.0 * s, -2.0 * s


def write_log(path, *, seed=0, spikes_at=(444, 823), t_end=None, rate_hz=10.0):
    """Write the log; returns the truth dict (spike rows are 1-based data rows of the file)."""
    rng = np.random.default_rng(seed)
    t_end = EVENTS["landing"] + 6.0 if t_end is None else t_end
    t = np.round(np.arange(0.0, t_end, 1.0 / rate_hz), 2)
    h = height(t)
    p = pressure(h) + rng.normal(0, 2.0, t.shape)
    n, e = drift(t)
    lines = ["#" + HEADER]
    lat = lon = alt = None
    written = []
    spike_rows = []
    for i, ti in enumerate(t):
        if abs(ti - round(ti)) < 1e-9:  # a GPS fix every second
            lat = SITE["lat"] + math.degrees(n[i] / 6371000.0)
            lon = SITE["lon"] + math.degrees(e[i] / (6371000.0 * math.cos(math.radians(SITE["lat"]))))
            alt = SITE["elevation"] + h[i] + rng.normal(0, 2.0)
            sec = int(round(ti))
        pi = p[i]
        state = (2 if ti < EVENTS["launch"] else 3 if ti < EVENTS["apogee"] else 6 if ti < EVENTS["main"]
                 else 7 if ti < EVENTS["landing"] else 8)
        names = {2: "pad", 3: "boost", 6: "drogue", 7: "main", 8: "landed"}
        row = len(written) + 1
        if row in spikes_at:
            pi += 900.0  # an ejection charge's pressure pulse
            spike_rows.append(row)
        fields = ["6", " 9999", " 1", "TEST", f"{ti:9.2f}", f"{state:2d}", f"{names[state]:>8}", "   0.00", f"{pi:10.2f}",
                  f"{1300.0:8.2f}", f"{h[i]:8.2f}", "   0.00", " 30.0", " 9", f"{lat:12.7f}", f"{lon:12.7f}",
                  f"{alt:8.1f}", " 2022", "  6", " 24", " 15", f" {sec // 60:2d}", f" {sec % 60:2d}", "  1.4",
                  "2147483647.0", "2147483647.0"]
        line = ",".join(fields)
        lines.append(line)
        written.append(ti)
        if i % 7 == 3:  # a double write
            lines.append(line)
            written.append(ti)
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return {"spike_rows": spike_rows, "n_rows": len(written), "n_double": len(written) - len(t), "t": t, "h": h}
