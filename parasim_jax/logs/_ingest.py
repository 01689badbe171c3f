"""From a logger's file to a :class:`~parasim_jax.FlightData`: site, atmosphere, events, window.

:func:`ingest` runs these documented steps, each reported in :attr:`Ingested.report`:

1. **Spikes** in the barometer from apogee on (ejection charges, the opening shock's pressure
   transient) by a Hampel-type rule (:func:`~parasim_jax.logs._signal.spikes`: more than 6
   robust sigmas from a local quadratic fit over +-0.5 s). Flagged samples are removed, never
   interpolated, and listed. The ascent is left as it is: its burnout and transonic
   transients are the vehicle's own fast dynamics, and it serves only the events and the
   temperature fit (which is robust).
2. **Site**: the launch point is the median GPS fix on the pad (before launch) unless given;
   the NED origin is that point on the ground, so ``Z = 0`` is the pad and
   ``datum_altitude`` its elevation (m MSL, from the pad's GPS altitude unless given).
3. **The day's atmosphere**: a troposphere referenced to the pad (:class:`SiteAtmosphere`):
   ground pressure = the median pad pressure, lapse rate -6.5 K/km, and the ground
   temperature given, or fitted so that the barometric heights match the GPS heights above
   the pad (the height is proportional to the mean temperature, so this is a one-parameter
   least-squares fit, robustly trimmed; its standard error is reported). The logger's own
   baro altitude (a standard atmosphere) is kept only for comparison.
4. **Events** from the barometric height: launch (first rise past 20 m, backtracked to the
   last sample below 2 m), apogee (the highest point), deployments (the change point of the
   descent rate between apogee and landing: the faster part is under the drogue, the slower
   under the main), landing (the descent rate stays within 0.5 m/s of zero for 3 s). The
   logger's own state changes (AltOS: boost, coast, drogue, main, landed) are reported beside
   them, with the difference.
5. **Window**: ``"main"``: from the main deployment + ``settle_s`` (the opening shock and
   canopy inflation) to the last sample ``min_height_m`` above the landing level (ground
   effects, the landing itself); ``"drogue"``: apogee + ``settle_s`` to 1 s before the main
   deployment; ``(t0, t1)``: as given.
6. **Channels**, each at its own sensor's times inside the window: ``Z`` from the barometer
   (every sample), ``X, Y`` from GPS fixes (pymap3d's geodetic -> NED at the site), and the
   velocities ``Xdot, Ydot`` (GPS) and ``Zdot`` (baro) as local least-squares slopes over
   +-1.5 s and +-0.5 s of samples. Derived velocities have correlated errors: they are data,
   not independent measurements (``metadata["derived"]`` says how each was made).

The result is a multi-rate FlightData: one time grid (the union of the sensors' times in the
window), each channel NaN where its sensor did not sample.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from ..data._flightdata import MIN_SAMPLES, FlightData
from ._readers import RawLog, read_raw_log
from .._signal import MAD_TO_SIGMA, change_point, local_slope, spikes

LAPSE_RATE = -0.0065  # K/m
_T_REF = 288.15  # K, any reference: the baro height is proportional to the mean temperature


@dataclasses.dataclass(frozen=True)
class IngestOptions:
    """Settings of :func:`ingest` (all documented in the module docstring).

    Attributes:
        window: ``"main"``, ``"drogue"`` or ``(t0, t1)`` [s, log time].
        elevation_m: launch-site elevation [m MSL] (default: the pad's median GPS altitude).
        site: ``(latitude, longitude)`` [deg] of the NED origin (default: the pad's median fix).
        temperature_c: ground air temperature [deg C] (default: fitted against GPS).
        lapse_rate: [K/m].
        settle_s: seconds after a deployment before the window may start.
        min_height_m: the window ends this high above the landing level [m].
        spike_threshold: robust sigmas of the Hampel rule.
        max_site_distance_m: GPS fixes farther than this from the site are an error.
    """

    window: str | tuple[float, float] = "main"
    elevation_m: float | None = None
    site: tuple[float, float] | None = None
    temperature_c: float | None = None
    lapse_rate: float = LAPSE_RATE
    settle_s: float = 5.0
    min_height_m: float = 20.0
    spike_threshold: float = 6.0
    max_site_distance_m: float = 50_000.0

    def __post_init__(self):
        w = self.window
        if isinstance(w, str):
            if w not in ("main", "drogue"):
                raise ValueError(f"window must be 'main', 'drogue' or (t0, t1), got {w!r}")
        else:
            try:
                t0, t1 = (float(v) for v in w)
            except (TypeError, ValueError):
                raise ValueError(f"window must be 'main', 'drogue' or (t0, t1) in seconds, got {w!r}") from None
            if not (math.isfinite(t0) and math.isfinite(t1) and t0 < t1):
                raise ValueError(f"window (t0, t1) needs finite t0 < t1, got {w!r}")
        for name in ("settle_s", "min_height_m", "spike_threshold", "max_site_distance_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.temperature_c is not None and not (-90.0 < self.temperature_c < 60.0):
            raise ValueError(f"temperature_c = {self.temperature_c} deg C is not a ground air temperature")
        if self.elevation_m is not None and not (-500.0 < self.elevation_m < 9000.0):
            raise ValueError(f"elevation_m = {self.elevation_m} m is not a launch-site elevation")
        if self.site is not None:
            lat, lon = self.site
            if not (-90 <= lat <= 90 and -180 <= lon <= 360):
                raise ValueError(f"site = {self.site} is not (latitude, longitude) in degrees")


@dataclasses.dataclass(frozen=True, eq=False)
class Ingested:
    """The result of :func:`ingest`.

    Attributes:
        flight: the multi-rate :class:`~parasim_jax.FlightData` of the window.
        report: JSON-serialisable: site, atmosphere, events, window, removed, channels.
        raw: the :class:`RawLog` as read; ``height``: ``(t, baro height above the pad)`` of
            the whole flight after spike removal; ``gps_ned``: ``(t, north, east, down)``.
        atmosphere: the day's :class:`~parasim_jax.SiteAtmosphere` (datum at the pad).
    """

    flight: FlightData
    report: dict
    raw: RawLog
    height: tuple
    gps_ned: tuple | None
    spikes: tuple
    atmosphere: object

    def figure(self):
        """The whole flight with the detected events and the chosen window (a Figure)."""
        from ._figure import ingest_figure

        return ingest_figure(self)


def _site_atmosphere(elevation, temperature, pressure, lapse):
    from ..model._atmosphere import SiteAtmosphere

    return SiteAtmosphere(datum_altitude=elevation, elevation=elevation, temperature=temperature, pressure=pressure,
                          lapse_rate=lapse)


def _launch_index(h: np.ndarray) -> int | None:
    above = np.flatnonzero(h > 20.0)
    if not above.size or above[0] == 0:
        return None
    below = np.flatnonzero(h[: above[0]] < 2.0)
    return int(below[-1]) if below.size else int(above[0])


def _fit_temperature(f_gps: np.ndarray, h_gps: np.ndarray) -> tuple[float, float, float, int]:
    """Least-squares T0 of ``h_gps = T0 f``, trimmed at 3 robust sigmas (3 passes)."""
    keep = np.ones(f_gps.shape, bool)
    for _ in range(3):
        T = float(np.sum(f_gps[keep] * h_gps[keep]) / np.sum(f_gps[keep] ** 2))
        r = h_gps - T * f_gps
        s = MAD_TO_SIGMA * float(np.median(np.abs(r[keep] - np.median(r[keep]))))
        keep = np.abs(r) <= 3 * max(s, 1e-9)
    T = float(np.sum(f_gps[keep] * h_gps[keep]) / np.sum(f_gps[keep] ** 2))
    r = (h_gps - T * f_gps)[keep]
    rms = float(np.sqrt(np.mean(r * r)))
    se = rms / float(np.sqrt(np.sum(f_gps[keep] ** 2)))
    return T, se, rms, int(keep.sum())


def ingest(log: RawLog | str | Path, options: IngestOptions | None = None, *, mapping=None, name: str | None = None,
           **kwargs) -> Ingested:
    """Turn a logger's file into a FlightData of one canopy's descent (see the module docstring).

    Args:
        log: a :class:`RawLog` or a path (read by :func:`read_raw_log`, with ``mapping`` for
            a generic CSV).
        options: :class:`IngestOptions`; or give its fields as keyword arguments.
        name: the dataset's name (default: the file's stem and the window).

    Raises:
        ValueError: naming the file (and row/column where it can): no barometer, no pad
            data and no elevation, GPS fixes far from the site, no deployment found for
            ``window="main"``, a window with too few samples of a channel.
    """
    opts = options if options is not None else IngestOptions(**kwargs)
    if options is not None and kwargs:
        raise ValueError("give either options or keyword arguments, not both")
    raw = log if isinstance(log, RawLog) else read_raw_log(log, mapping)
    path = raw.path
    if "baro" not in raw.sensors:
        raise ValueError(f"{path}: the log has no barometer (pressure or baro height); parasim_jax needs one for Z")
    baro = raw.sensors["baro"]
    if len(baro) < 10:
        raise ValueError(f"{path}: the barometer has {len(baro)} samples; at least 10 are needed")
    removed = list(raw.removed)
    report: dict = {"source": {"file": path.name, "format": raw.format, **dict(raw.info)}}

    # -- 1. spikes (from apogee on: the ascent's burnout and transonic transients are the
    # vehicle's own fast dynamics, and the ascent is only used for events and the T0 fit)
    if "pressure" in baro.values:
        x = baro.values["pressure"]
        floor = 1.0  # Pa: finer than any logger's resolution
    else:
        x = baro.values.get("baro_height", baro.values.get("baro_altitude"))
        floor = 0.05  # m
    from .._signal import rolling_median

    sign = -1.0 if "pressure" in baro.values else 1.0  # pressure falls as the height rises
    top = int(np.argmax(sign * rolling_median(x, 5)))
    descent = np.arange(len(baro)) >= top
    bad = np.zeros(len(baro), bool)
    bad[descent] = spikes(baro.t[descent], x[descent], threshold=opts.spike_threshold, floor=floor)
    spike_t, spike_rows = baro.t[bad], baro.rows[bad]
    if bad.any():
        removed.append({"what": "baro spikes", "count": int(bad.sum()),
                        "reason": f"from apogee on, more than {opts.spike_threshold:g} robust sigmas from a local quadratic "
                                  "fit over +-0.5 s (ejection charges, opening shock); removed, not interpolated",
                        "times_s": [round(float(v), 3) for v in spike_t[:50]],
                        "rows": [int(v) for v in spike_rows[:50]]})
    spike_values = x[bad]
    baro = baro.take(~bad)

    # -- 2. ground level and launch (needs only relative heights) --------------------------
    if "pressure" in baro.values:
        p = baro.values["pressure"]
        h_rel = 44330.8 * (1.0 - (p / np.median(p[: max(3, min(len(p) // 20, 50))])) ** 0.190263)  # provisional
    else:
        h_rel = baro.values.get("baro_height", baro.values.get("baro_altitude"))
        h_rel = h_rel - np.median(h_rel[: max(3, min(len(h_rel) // 20, 50))])
    i_launch = _launch_index(h_rel)
    t_launch = float(baro.t[i_launch]) if i_launch is not None else None
    pad = np.arange(len(baro)) <= (i_launch if i_launch is not None else -1)
    if pad.sum() < 3:
        raise ValueError(f"{path}: the log has no pad data before launch (it starts {h_rel[0]:.0f} m up?); give the "
                         "site elevation and ground pressure explicitly (not supported yet for logs without pad data)")
    # -- GPS and the site
    gps = raw.sensors.get("gps")
    pad_fix = None
    if gps is not None:
        pad_fix = gps.t <= (t_launch if t_launch is not None else -np.inf)
        if pad_fix.sum() == 0:
            pad_fix = None
    if opts.site is not None:
        lat0, lon0 = opts.site
        site_from = "given"
    elif pad_fix is not None:
        lat0 = float(np.median(gps.values["latitude"][pad_fix]))
        lon0 = float(np.median(gps.values["longitude"][pad_fix]))
        site_from = f"median of {int(pad_fix.sum())} GPS fixes on the pad"
    else:
        lat0 = lon0 = None
        site_from = "none (no GPS)"
    gps_pad_alt = float(np.median(gps.values["gps_altitude"][pad_fix])) if pad_fix is not None else None
    if opts.elevation_m is not None:
        elevation, elev_from = float(opts.elevation_m), "given"
    elif gps_pad_alt is not None:
        elevation, elev_from = gps_pad_alt, "median GPS altitude on the pad"
    else:
        raise ValueError(f"{path}: no GPS fix on the pad, so the site elevation is unknown: give elevation_m "
                         "(--elevation)")
    gps_ned = None
    if gps is not None and lat0 is not None:
        import pymap3d

        n_, e_, d_ = pymap3d.geodetic2ned(gps.values["latitude"], gps.values["longitude"], gps.values["gps_altitude"],
                                          lat0, lon0, elevation)
        dist = np.hypot(n_, e_)
        far = np.flatnonzero(dist > opts.max_site_distance_m)
        if far.size:
            j = int(far[0])
            raise ValueError(f"{path}: columns 'latitude'/'longitude', row {int(gps.rows[j])}: the GPS fix "
                             f"({gps.values['latitude'][j]:.6f}, {gps.values['longitude'][j]:.6f}) is {dist[j] / 1000:.1f} km "
                             f"from the site ({lat0:.6f}, {lon0:.6f}); is the site right? (max_site_distance_m = "
                             f"{opts.max_site_distance_m:g})")
        gps_ned = (gps.t, np.asarray(n_), np.asarray(e_), np.asarray(d_))
    report["site"] = {"latitude_deg": lat0, "longitude_deg": lon0, "elevation_m": elevation,
                      "position_from": site_from, "elevation_from": elev_from,
                      "gps_pad_altitude_m": gps_pad_alt}

    # -- 3. the day's atmosphere ---------------------------------------------------------------
    if "pressure" in baro.values:
        p = baro.values["pressure"]
        p0 = float(np.median(p[pad]))
        f = (_site_atmosphere(elevation, _T_REF, p0, opts.lapse_rate).altitude_from_pressure(p) - elevation) / _T_REF
        atm_report = {"model": "site", "pressure_Pa": p0, "lapse_rate_K_per_m": opts.lapse_rate,
                      "pressure_from": f"median of {int(pad.sum())} baro samples on the pad"}
        if opts.temperature_c is not None:
            T0 = opts.temperature_c + 273.15
            atm_report.update(temperature_C=opts.temperature_c, temperature_from="given")
        else:
            if gps is None or gps_pad_alt is None:
                raise ValueError(f"{path}: without GPS the ground temperature cannot be fitted: give temperature_c "
                                 "(--temperature)")
            f_g = np.interp(gps.t, baro.t, f)
            h_g = gps.values["gps_altitude"] - gps_pad_alt
            use = (gps.t > baro.t[0]) & (gps.t < baro.t[-1]) & (h_g > 50.0)
            if use.sum() < 5:
                raise ValueError(f"{path}: only {int(use.sum())} GPS fixes above 50 m: too few to fit the ground "
                                 "temperature; give temperature_c (--temperature)")
            T0, se, rms, used = _fit_temperature(f_g[use], h_g[use])
            if not (180.0 < T0 < 340.0):
                raise ValueError(f"{path}: the ground temperature fitted against GPS is {T0 - 273.15:.1f} deg C, which is not "
                                 "plausible (GPS heights and baro disagree); give temperature_c (--temperature)")
            atm_report.update(temperature_C=T0 - 273.15, temperature_se_C=se,
                              temperature_from=f"fitted: baro heights against {used} GPS heights above 50 m "
                                               f"(RMS difference {rms:.1f} m)")
        atmosphere = _site_atmosphere(elevation, T0, p0, opts.lapse_rate)
        h = T0 * f
        if "baro_altitude" in baro.values:
            logger_h = baro.values["baro_altitude"] - float(np.median(baro.values["baro_altitude"][pad]))
            top = int(np.argmax(h))
            atm_report["logger_standard_atmosphere"] = {
                "apogee_height_m": float(logger_h[top]),
                "note": "the logger's own baro altitude (a standard atmosphere) at the apogee, for comparison"}
        rho_site = float(atmosphere.density(elevation))
        atm_report.update(elevation_m=elevation, density_at_site_kg_m3=rho_site,
                          isa_density_at_site_kg_m3=float(_isa_density(elevation)))
    else:
        raise ValueError(f"{path}: the barometer has no pressure column; mapping a baro height alone is read, but "
                         "ingest needs pressure for the day's atmosphere")
    report["atmosphere"] = atm_report

    # -- 4. events -----------------------------------------------------------------------------
    t = baro.t
    vz = local_slope(t, h, 1.0)
    i_top = int(np.argmax(h))
    events = {"launch": t_launch, "apogee": float(t[i_top])}
    # landing: the first sample after apogee from which the height's slope over +-1.5 s
    # stays within 1 m/s of zero for 3 s (the ground's baro noise is metres peak to peak)
    t_land = None
    v_land = local_slope(t, h, 1.5)
    calm = np.abs(np.nan_to_num(v_land, nan=np.inf)) < 1.0
    low = np.flatnonzero((t > t[i_top]) & calm)
    for j in low:
        k = int(np.searchsorted(t, t[j] + 3.0, side="right"))
        if t[k - 1] - t[j] >= 2.9 and calm[j:k].all():
            t_land = float(t[j])
            break
    events["landing"] = t_land
    t_end = t_land if t_land is not None else float(t[-1])
    seg = np.flatnonzero((t > t[i_top] + 3.0) & (t < t_end - 1.0) & np.isfinite(vz))
    t_main = None
    deploy_note = "no descent after apogee"
    if seg.size >= 20:
        k, explained = change_point(vz[seg])
        fast, slow = float(np.median(vz[seg[:k]])), float(np.median(vz[seg[k:]]))
        if explained > 0.5 and fast < 0 and slow < 0 and abs(fast) > 1.3 * abs(slow):
            # the change point of a two-level fit sits inside the transition: back up to where
            # the descent rate left the drogue's level (half-way up is the deployment)
            t_main = float(t[seg[k]])
            half = 0.5 * (fast + slow)
            before = seg[:k][vz[seg[:k]] < half]
            if before.size:
                t_main = float(t[before[-1]])
            deploy_note = (f"descent rate {fast:.1f} m/s under the drogue, {slow:.1f} m/s under the main "
                           f"(the change point explains {100 * explained:.0f} % of the variance)")
        else:
            deploy_note = (f"one descent phase: no change in descent rate (two-level fit explains {100 * explained:.0f} %, "
                           f"{fast:.1f} vs {slow:.1f} m/s)")
    events["drogue_deployment"] = events["apogee"] if t_main is not None else None
    events["main_deployment"] = t_main
    logger = [{"t": s_t, "state": s} for s_t, s in raw.logger_states]
    cmp = {}
    for ours, theirs in (("launch", "boost"), ("drogue_deployment", "drogue"), ("main_deployment", "main"),
                         ("landing", "landed")):
        tl = next((s_t for s_t, s in raw.logger_states if s == theirs), None)
        if tl is not None and events.get(ours) is not None:
            cmp[ours] = {"logger_state": theirs, "logger_t": tl, "difference_s": events[ours] - tl}
    report["events"] = {"detected": events, "rule": deploy_note, "logger_states": logger, "vs_logger": cmp}

    # -- 5. window -------------------------------------------------------------------------------
    land_level = float(np.median(h[(t >= t_land) & (t <= t_land + 3.0)])) if t_land is not None else float(np.min(h[i_top:]))
    if opts.window == "main":
        if t_main is None:
            raise ValueError(f"{path}: window 'main': no main deployment found ({deploy_note}); give the window as "
                             "T0:T1 seconds")
        w0 = t_main + opts.settle_s
        hi = np.flatnonzero((t > w0) & (t <= t_end) & (h >= land_level + opts.min_height_m))
        w1 = float(t[hi[-1]]) if hi.size else w0
        why = (f"main deployment {t_main:.2f} s + {opts.settle_s:g} s (opening shock and inflation) to the last "
               f"sample {opts.min_height_m:g} m above the landing level")
    elif opts.window == "drogue":
        if t_main is None:
            raise ValueError(f"{path}: window 'drogue': no second deployment found ({deploy_note})")
        w0, w1 = events["apogee"] + opts.settle_s, t_main - 1.0
        why = f"apogee + {opts.settle_s:g} s to 1 s before the main deployment"
    else:
        w0, w1 = (float(v) for v in opts.window)
        why = "given"
        if w1 < t[0] or w0 > t[-1]:
            raise ValueError(f"{path}: the window {w0:g}..{w1:g} s has no data: the log runs {t[0]:g}..{t[-1]:g} s")
    report["window"] = {"name": opts.window if isinstance(opts.window, str) else "given", "t0": w0, "t1": w1,
                        "rule": why, "landing_level_m": land_level}

    # -- 6. channels -------------------------------------------------------------------------------
    inb = (t >= w0) & (t <= w1)
    vz_b = local_slope(t, h, 0.5)
    cols_t = [t[inb]]
    channel_values = {"Z": (t[inb], -h[inb]), "Zdot": (t[inb], -vz_b[inb])}
    derived = {"Z": "-(barometric height above the pad, the day's atmosphere)",
               "Zdot": "minus the least-squares slope of the baro height over +-0.5 s"}
    if gps_ned is not None:
        tg, n_, e_, _ = gps_ned
        ing = (tg >= w0) & (tg <= w1)
        vn, ve = local_slope(tg, n_, 1.5), local_slope(tg, e_, 1.5)
        channel_values.update(X=(tg[ing], n_[ing]), Y=(tg[ing], e_[ing]), Xdot=(tg[ing], vn[ing]), Ydot=(tg[ing], ve[ing]))
        derived.update(X="GPS north of the site (pymap3d geodetic2ned)", Y="GPS east of the site",
                       Xdot="least-squares slope of GPS north over +-1.5 s of fixes",
                       Ydot="least-squares slope of GPS east over +-1.5 s of fixes")
        cols_t.append(tg[ing])
    grid = np.unique(np.concatenate(cols_t))
    channels = {}
    counts = {}
    for c, (tc, vc) in channel_values.items():
        col = np.full(grid.shape, np.nan)
        ok = np.isfinite(vc)
        col[np.searchsorted(grid, tc[ok])] = vc[ok]
        counts[c] = int(np.isfinite(col).sum())
        if counts[c] < MIN_SAMPLES:
            raise ValueError(f"{path}: the window {w0:.2f}..{w1:.2f} s holds {counts[c]} sample(s) of {c}; a "
                             f"flight-data file needs at least {MIN_SAMPLES} per channel (a wrong or too short window, "
                             "or a sensor that stopped?)")
        channels[c] = col
    t_first = grid[0]
    report["channels"] = {c: {"samples": counts[c], "source": derived[c]} for c in channels}
    report["removed"] = removed
    name = name or f"{path.stem} ({report['window']['name']})"
    meta = {
        "name": name,
        "description": f"{raw.format} log {path.name}, window {w0:.2f}..{w1:.2f} s of log time ({why})",
        "source": path.name,
        "time_origin": "log time (s from the logger's launch detection)",
        "datum_altitude_m": elevation,
        "atmosphere": {"model": "site", "elevation_m": elevation, "temperature_C": atm_report["temperature_C"],
                       "pressure_Pa": p0, "lapse_rate_K_per_m": opts.lapse_rate},
        "site": {"latitude_deg": lat0, "longitude_deg": lon0, "elevation_m": elevation},
        "derived": derived,
        "ingest": {"window": [w0, w1], "first_sample_t": float(t_first)},
    }
    flight = FlightData.from_arrays(grid, channels, metadata=meta)
    return Ingested(flight=flight, report=report, raw=raw, height=(t, h), gps_ned=gps_ned,
                    spikes=(spike_t, spike_values), atmosphere=atmosphere)


def _isa_density(altitude):
    from ..model._atmosphere import ISA

    return ISA().density(altitude)
