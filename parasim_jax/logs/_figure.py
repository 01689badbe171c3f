"""The ingest figure: the whole flight, the detected events and the chosen window."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

_EVENT_STYLE = {"launch": "tab:green", "apogee": "tab:purple", "drogue_deployment": "tab:orange",
                "main_deployment": "tab:red", "landing": "tab:brown"}


def ingest_figure(ing) -> Figure:
    """Height above the pad (baro and GPS), descent rate and ground track of the whole log,
    with the events as vertical lines, the window shaded and removed spikes marked."""
    fig = Figure(figsize=(11, 8.5), layout="constrained")
    axs = fig.subplot_mosaic([["h", "track"], ["v", "track"]], width_ratios=[2.2, 1])
    t, h = ing.height
    w = ing.report["window"]
    ev = ing.report["events"]["detected"]
    ax = axs["h"]
    ax.plot(t, h, lw=1, color="k", label="baro height (day's atmosphere)")
    if ing.gps_ned is not None:
        tg, _, _, d = ing.gps_ned
        ax.plot(tg, -d, ".", ms=3, color="tab:blue", label="GPS height")
    st, sv = ing.spikes
    if st.size:
        ax.plot(st, np.interp(st, t, h), "x", color="tab:red", ms=6, label=f"removed spikes ({st.size})")
    from .._signal import local_slope

    v = local_slope(t, h, 1.0)
    axs["v"].plot(t, v, lw=1, color="k")
    for a in (ax, axs["v"]):
        a.axvspan(w["t0"], w["t1"], color="tab:green", alpha=0.12, label=f"window {w['t0']:.1f}..{w['t1']:.1f} s")
        for name, tv in ev.items():
            if tv is not None:
                a.axvline(tv, color=_EVENT_STYLE.get(name, "grey"), lw=1, ls="--", label=name.replace("_", " "))
        a.grid(alpha=0.3)
    ax.set_ylabel("height above the pad [m]")
    ax.set_title(f"{ing.report['source']['file']}: events and window")
    ax.legend(fontsize=7, loc="upper right")
    axs["v"].set_ylabel("vertical speed [m/s]")
    axs["v"].set_xlabel("log time [s]")
    lo = np.nanpercentile(v, 0.5)
    axs["v"].set_ylim(max(lo * 1.1, -400), max(np.nanpercentile(v, 99.5) * 1.1, 5))
    tr = axs["track"]
    if ing.gps_ned is not None:
        tg, n, e, _ = ing.gps_ned
        tr.plot(e, n, lw=0.8, color="grey", label="whole flight")
        inw = (tg >= w["t0"]) & (tg <= w["t1"])
        tr.plot(e[inw], n[inw], ".-", ms=3, color="tab:green", label="window")
        tr.plot([0], [0], "k^", label="site")
        tr.set_aspect("equal", adjustable="datalim")
        tr.legend(fontsize=7)
    tr.set_xlabel("east [m]")
    tr.set_ylabel("north [m]")
    tr.set_title("GPS ground track")
    tr.grid(alpha=0.3)
    return fig
