"""Plausibility of a flight-test dataset, checked before any fitting.

A fit of the 6-DOF model to a dataset with one glitch in it, or with positions in feet, runs to
the end and returns a confident wrong answer. :func:`check_plausibility` looks for what a test
engineer would look for first and says it in words, naming the column and the CSV row
(row 1 = the first data row):

* **spikes**: a sample far from its neighbours, by the log reader's rule
  (:func:`parasim_jax._signal.spikes`): each sample against the least-squares quadratic through
  the samples within ``SPIKE_WINDOW`` sample spacings of it, flagged when the difference is
  more than ``SPIKE_THRESHOLD`` robust standard deviations (1.4826 x the median absolute
  deviation over the channel) and the largest in its window, repeated without the flagged
  samples. The first and the last sample have neighbours on one side only, where the local
  quadratic follows the sample itself; there a sample is a spike when it is more than
  ``SPIKE_THRESHOLD`` robust standard deviations from the line through the ``EDGE_POINTS``
  samples beside it, and its neighbour is less than half as far off its own line
  (:func:`edge_spikes`).
  A smooth descent,
  even a strongly oscillating one, stays far below it; the false-alarm rate on clean noise is
  measured by simulation (``benchmarks/plausibility.py``, ``tests/test_plausibility.py``).
  :func:`mask_spikes` turns the flagged samples into "not sampled" (NaN), which every fit
  handles.
* **values beyond physical limits** for a descending parachute (speeds, rates, angles);
* **dead channels** (one value for the whole record);
* **a flight below the datum** (NED ``Z > 0``: below the reference altitude);
* **the usual unit and sign mistakes**, from the data's own consistency: positions in feet
  with velocities in m/s (or the reverse), time in milliseconds, ``Z`` given as altitude
  (positive up), a horizontal channel with the opposite sign of its rate, and a wind given as
  the direction it blows *from* (the vehicle then drifts against the recorded wind).

Findings are warnings: nothing here refuses a dataset (the reader already refuses what cannot
be read). The command-line tools print them before the long work, record them in their
``summary.json``, and mask the spikes unless asked not to.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np

from .._signal import GROSS, MAD_TO_SIGMA, local_fit, spikes
from ._flightdata import FlightData

#: Sample spacings on each side of the local quadratic that predicts a sample.
SPIKE_WINDOW = 4
#: Robust standard deviations beyond which a sample is a spike. The rate of false spikes per
#: flight on clean data is measured by simulation (``benchmarks/plausibility.py``); a 1 m GPS
#: glitch on 0.5 m noise is not a spike, a 50 m one is.
SPIKE_THRESHOLD = 8.0
#: Limits beyond which a value is not a parachute descent (NED, SI units).
PHYSICAL_LIMITS = {
    "Xdot": 150.0, "Ydot": 150.0, "Zdot": 150.0,  # m/s: faster than any canopy, with wind
    "p": 20.0, "q": 20.0, "r": 20.0,  # rad/s
    "phi": math.pi, "theta": math.pi / 2 + 1e-9, "psi": 4 * math.pi,  # rad (psi may be unwrapped)
    "X": 1e6, "Y": 1e6, "Z": 1e5,  # m from the origin
}
FEET = 0.3048
_RATE_OF = {"X": "Xdot", "Y": "Ydot", "Z": "Zdot"}


@dataclasses.dataclass(frozen=True)
class Finding:
    """One thing that looks wrong in a dataset.

    Attributes:
        kind: ``"spike"``, ``"beyond_limit"``, ``"dead_channel"``, ``"below_datum"``,
            ``"units"``, ``"time_units"``, ``"sign"``, ``"z_positive_up"`` or ``"wind_from"``.
        channel: the column it concerns (``None`` for the whole dataset).
        rows: 0-based sample indices it concerns (the CSV's row ``i + 1``); at most the first 20.
        message: what was seen and what it probably means, in words.
        values: the numbers behind the message.
    """

    kind: str
    channel: str | None
    rows: tuple[int, ...]
    message: str
    values: Mapping = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "channel": self.channel, "rows": [int(i) for i in self.rows],
                "csv_rows": [int(i) + 1 for i in self.rows], "message": self.message,
                "values": {k: _jsonable(v) for k, v in self.values.items()}}


def _jsonable(v):
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(float(v)) else None
    if isinstance(v, (np.integer, int)):
        return int(v)
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_jsonable(x) for x in v]
    return v


@dataclasses.dataclass(frozen=True)
class PlausibilityReport:
    """What :func:`check_plausibility` found, with the rule it applied.

    Attributes:
        findings: every :class:`Finding`, spikes first.
        spikes: channel -> 0-based indices of its spikes (all of them).
        rule: the thresholds applied (``spike_window``, ``spike_threshold``, limits).
        source: the file the data came from, if known (named in the messages).
    """

    findings: tuple[Finding, ...]
    spikes: Mapping[str, tuple[int, ...]]
    rule: Mapping
    source: str | None = None

    @property
    def ok(self) -> bool:
        """No finding at all."""
        return not self.findings

    @property
    def n_spikes(self) -> int:
        return sum(len(v) for v in self.spikes.values())

    def summary(self) -> str:
        """One line per finding (``"no implausible values found"`` when there is none)."""
        if self.ok:
            return "no implausible values found (spikes, limits, dead channels, datum, units, signs, wind convention)"
        return "\n".join(f"- {f.message}" for f in self.findings)

    def to_dict(self) -> dict:
        return {"ok": self.ok, "source": self.source, "n_spikes": self.n_spikes,
                "spikes": {k: [int(i) for i in v] for k, v in self.spikes.items()},
                "rule": {k: _jsonable(v) if not isinstance(v, Mapping) else {kk: _jsonable(vv) for kk, vv in v.items()}
                         for k, v in self.rule.items()},
                "findings": [f.to_dict() for f in self.findings]}


def _count(v: float) -> str:
    """A number of standard deviations: whole below a million, else in 3 significant digits."""
    return f"{v:.0f}" if v < 1e6 else f"{v:.3g}"


def _row_words(data: FlightData, i: int, source: str | None) -> str:
    where = f"{source}, " if source else ""
    return f"{where}row {i + 1} (t = {float(data.t[i]):.6g} s)"


def spike_scores(t: np.ndarray, x: np.ndarray, window: int = SPIKE_WINDOW,
                 threshold: float = SPIKE_THRESHOLD) -> tuple[np.ndarray, np.ndarray, float]:
    """The spike rule of the log reader (:func:`parasim_jax._signal.spikes`) on one channel
    of a dataset: a least-squares quadratic through the samples within ``window`` sample
    spacings on each side, iterated without the flagged samples, and one robust scale (1.4826
    x the median absolute deviation of the residuals) for the whole record.

    Returns:
        ``(flagged, residual, scale)``: the spikes, ``x`` minus the final local fit (without the
        spikes), and the robust scale.
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    half = window * float(np.median(np.diff(t))) * (1 + 1e-9)
    span = float(t[-1] - t[0]) + 1.0  # one scale block: the whole record
    # the local fits sum x times powers of time: a value near the float limit (one 1e308 cell)
    # would overflow them to inf/NaN and hide every spike; clipped, it is still a spike
    xs = np.clip(x, -GROSS, GROSS)
    flagged = spikes(t, xs, half_window_s=half, threshold=threshold, scale_window_s=span)
    res = x - local_fit(t, xs, half, weights=(~flagged).astype(float))
    keep = res[~flagged]
    scale = MAD_TO_SIGMA * float(np.median(np.abs(keep - np.median(keep)))) if keep.size else 0.0
    return flagged, res, scale


#: Samples in the line that predicts an end sample (:func:`edge_spikes`).
EDGE_POINTS = 6


def _line_predictions(t: np.ndarray, x: np.ndarray, m: int) -> np.ndarray:
    """``x[k] - `` the least-squares line through samples ``k+1 .. k+m`` evaluated at ``t[k]``,
    for ``k = 0 .. n-m-1``."""
    from numpy.lib.stride_tricks import sliding_window_view

    tw = sliding_window_view(t[1:], m)[: t.size - m]
    xw = sliding_window_view(x[1:], m)[: x.size - m]
    tm, xm = tw.mean(axis=1, keepdims=True), xw.mean(axis=1, keepdims=True)
    slope = ((tw - tm) * (xw - xm)).sum(axis=1) / ((tw - tm) ** 2).sum(axis=1)
    return x[: x.size - m] - (xm[:, 0] + slope * (t[: t.size - m] - tm[:, 0]))


def edge_spikes(t: np.ndarray, x: np.ndarray, threshold: float = SPIKE_THRESHOLD,
                points: int = EDGE_POINTS) -> tuple[np.ndarray, np.ndarray, float]:
    """Spikes on the first and the last sample of a channel, which the local-quadratic rule
    cannot see (a quadratic through a sample and its neighbours on one side follows the sample,
    and flags its neighbour instead).

    Each sample ``k`` is predicted by the least-squares line through the ``points`` samples
    after it, ``e_k = x_k - prediction``; ``s`` is the robust standard deviation (1.4826 x the
    median absolute deviation) of all ``e_k`` of the record, so it holds the noise and the
    record's own curvature. The first sample is a spike when ``|e_0| > threshold x s`` while
    the second sample is not off its own line by even half as much (``|e_1| < |e_0| / 2``): a
    spike on the second sample moves ``e_0`` and ``e_1`` alike, a spike on the first only
    ``e_0``. The last sample likewise, with the lines through the samples before it. The
    false-alarm rate on clean flights is measured with the rest of the rule
    (``benchmarks/plausibility.py``, ``tests/test_plausibility.py``).

    Returns:
        ``(flagged, deviation, scale)``: boolean ``(n,)`` (only the ends can be True), ``e`` of
        the flagged samples (0 elsewhere), and the larger of the two ends' ``s``.
    """
    t = np.asarray(t, dtype=float)
    x = np.clip(np.asarray(x, dtype=float), -GROSS, GROSS)
    n = x.size
    flagged, dev, scales = np.zeros(n, dtype=bool), np.zeros(n), [0.0]
    if n < 2 * points + 2:
        return flagged, dev, 0.0
    for end, tt, xx in ((0, t, x), (n - 1, -t[::-1], x[::-1])):
        e = _line_predictions(tt, xx, points)
        s = MAD_TO_SIGMA * float(np.median(np.abs(e - np.median(e))))
        scales.append(s)
        if s > 0 and abs(e[0]) > threshold * s and abs(e[1]) < 0.5 * abs(e[0]):
            flagged[end] = True
            dev[end] = e[0]
    return flagged, dev, max(scales)


def check_plausibility(data: FlightData, *, source: str | None = None, spike_threshold: float = SPIKE_THRESHOLD,
                       spike_window: int = SPIKE_WINDOW) -> PlausibilityReport:
    """Look for spikes, impossible values, dead channels, a flight below the datum and the
    usual unit, sign and wind-convention mistakes (see the module docstring for each rule).

    Args:
        data: the dataset (SI units, NED; NaN = not sampled).
        source: the file it came from, named in the messages.
        spike_threshold: robust standard deviations beyond which a sample is a spike.
        spike_window: neighbours on each side in the spike rule.

    Returns:
        A :class:`PlausibilityReport`; ``report.ok`` when nothing was found.

    Raises:
        ValueError: ``spike_threshold <= 0`` or ``spike_window < 1``.
    """
    if not (math.isfinite(spike_threshold) and spike_threshold > 0):
        raise ValueError(f"spike_threshold must be finite and > 0, got {spike_threshold!r}")
    if not (isinstance(spike_window, (int, np.integer)) and spike_window >= 1):
        raise ValueError(f"spike_window must be an int >= 1, got {spike_window!r}")
    t = np.asarray(data.t, dtype=float)
    findings: list[Finding] = []
    spikes_of: dict[str, tuple[int, ...]] = {}
    clean: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # channel -> (indices, values) without spikes
    where = f"{source}: " if source else ""

    for name, col in data.channels.items():
        idx = np.flatnonzero(~np.isnan(col))
        x = np.asarray(col[idx], dtype=float)
        if x.size >= 3 and np.all(x == x[0]):
            findings.append(Finding("dead_channel", name, (int(idx[0]),),
                                    f"{where}column {name!r} holds one value ({x[0]:.6g}) in all {x.size} samples: a dead "
                                    f"sensor or a filled-in column; leave it out of the fit (--channels)",
                                    {"value": float(x[0]), "n": int(x.size)}))
            clean[name] = (idx, x)
            continue
        bad = np.zeros(x.size, dtype=bool)
        if x.size >= 2 * spike_window + 1:
            edge, edge_dev, edge_scale = edge_spikes(t[idx], x, spike_threshold)
            inner = ~edge  # the rule below without the end samples found spiked, so it does not flag their neighbours
            bad_in, res_in, scale = spike_scores(t[idx][inner], x[inner], spike_window, spike_threshold)
            bad = edge.copy()
            bad[inner] = bad_in
            res = np.zeros(x.size)
            res[inner] = res_in
            for k in np.flatnonzero(edge):
                findings.append(Finding(
                    "spike", name, (int(idx[k]),),
                    f"{where}column {name!r}: a spike at {_row_words(data, int(idx[k]), None)}, the "
                    f"{'first' if k == 0 else 'last'} sample: {x[k]:.6g} is {edge_dev[k]:+.4g} from the line through "
                    f"the {EDGE_POINTS} samples {'after' if k == 0 else 'before'} it, {_count(abs(edge_dev[k]) / edge_scale)} "
                    f"robust standard deviations ({edge_scale:.3g}) of such deviations (rule: more than "
                    f"{spike_threshold:g}, and its neighbour less than half as far off)",
                    {"value": float(x[k]), "deviation": float(edge_dev[k]), "robust_sd": edge_scale, "n_spikes": 1,
                     "end": "first" if k == 0 else "last"}))
            if bad.any():
                spikes_of[name] = tuple(int(i) for i in idx[bad])
            if bad_in.any():
                rows = tuple(int(i) for i in idx[bad & inner])
                k = int(np.argmax(np.abs(res) * (bad & inner)))
                more = f" and {bad_in.sum() - 1} more" if bad_in.sum() > 1 else ""
                findings.append(Finding(
                    "spike", name, rows[:20],
                    f"{where}column {name!r}: a spike at {_row_words(data, int(idx[k]), None)}{more}: "
                    f"{x[k]:.6g} is {res[k]:+.4g} from the local fit through its neighbours, "
                    f"{_count(abs(res[k]) / scale)} robust standard deviations ({scale:.3g}) away (rule: more than "
                    f"{spike_threshold:g})", {"value": float(x[k]), "deviation": float(res[k]), "robust_sd": scale,
                                              "n_spikes": int(bad_in.sum())}))
        clean[name] = (idx[~bad], x[~bad])
        lim = PHYSICAL_LIMITS.get(name)
        if lim is not None:
            over = np.abs(x) > lim
            over &= ~bad  # a spike is reported once
            if over.any():
                k = int(np.argmax(np.where(over, np.abs(x), -np.inf)))
                findings.append(Finding(
                    "beyond_limit", name, tuple(int(i) for i in idx[over][:20]),
                    f"{where}column {name!r}: {int(over.sum())} value(s) beyond {lim:g} {data.units[name]} in magnitude, "
                    f"e.g. {x[k]:.6g} at {_row_words(data, int(idx[k]), None)}: not a parachute descent (wrong units?)",
                    {"limit": lim, "max_abs": float(np.abs(x[k])), "n": int(over.sum())}))

    if "Z" in clean:
        idx, z = clean["Z"]
        below = z > 0
        if below.any():
            findings.append(Finding(
                "below_datum", "Z", tuple(int(i) for i in idx[below][:20]),
                f"{where}column 'Z': {int(below.sum())} sample(s) below the datum (NED Z > 0, up to {z[below].max():.4g} m "
                f"below), from {_row_words(data, int(idx[below][0]), None)}: is the datum altitude (the sidecar's "
                f"datum_altitude_m) above the ground, or is Z altitude above ground instead of NED (positive down)?",
                {"max_below_m": float(z[below].max()), "n": int(below.sum())}))

    _consistency(data, clean, findings, where)
    _wind_convention(data, clean, findings, where)
    rule = {"spike_window": int(spike_window), "spike_threshold": float(spike_threshold),
            "spike_rule": (f"|x_i - the least-squares quadratic through the samples within {spike_window} sample "
                           f"spacings of it| > {spike_threshold:g} x 1.4826 x the median absolute deviation of these "
                           "residuals over the channel, the largest in its window, repeated without the flagged "
                           "samples (the log reader's rule, parasim_jax._signal.spikes)"),
            "physical_limits": dict(PHYSICAL_LIMITS)}
    order = {"spike": 0, "dead_channel": 1, "beyond_limit": 2}
    findings.sort(key=lambda f: order.get(f.kind, 3))
    return PlausibilityReport(tuple(findings), spikes_of, rule, source)


def _slope(a: np.ndarray, b: np.ndarray) -> float:
    """Least-squares slope through the origin of ``a`` on ``b`` (``a ~ k b``)."""
    den = float(np.dot(b, b))
    return float(np.dot(a, b) / den) if den > 0 else float("nan")


def _consistency(data: FlightData, clean, findings, where) -> None:
    """Positions against their rates: feet, milliseconds, signs, Z positive up."""
    t = np.asarray(data.t, dtype=float)
    for pos, rate in _RATE_OF.items():
        if pos not in clean:
            continue
        idx, x = clean[pos]
        if idx.size < 5:
            continue
        v_fd = np.gradient(x, t[idx])
        if rate in clean and clean[rate][0].size >= 5:
            ridx, v = clean[rate]
            v_at = np.interp(t[idx], t[ridx], v)
            if np.sqrt(np.mean(v_at ** 2)) < 0.5:  # too little motion to compare
                continue
            k = _slope(v_fd, v_at)
            fit = 1 - np.sum((v_fd - k * v_at) ** 2) / max(np.sum(v_fd ** 2), 1e-300)
            if not (fit > 0.5):  # the two do not follow each other closely enough to say more
                continue
            for ratio, words in ((1 / FEET, f"'{pos}' looks like feet and '{rate}' like m/s"),
                                 (FEET, f"'{rate}' looks like ft/s while '{pos}' is in m"),
                                 (1e-3, "the times look like milliseconds (the file's 't' must be in s)"),
                                 (1e3, "the times look like kiloseconds, or the positions are in km")):
                if abs(abs(k) / ratio - 1) < 0.15:
                    findings.append(Finding(
                        "time_units" if ratio in (1e-3, 1e3) else "units", pos, (),
                        f"{where}d{pos}/dt from the positions is {abs(k):.4g} x '{rate}': {words}; "
                        "convert to SI before building the dataset",
                        {"ratio": k, "fit_r2": fit}))
                    break
            else:
                if k < 0 and abs(abs(k) - 1) < 0.3:
                    if pos == "Z":
                        msg = (f"{where}'Z' and 'Zdot' have opposite signs (dZ/dt = {k:.3g} x Zdot): one of them is "
                               "positive up; NED Z and Zdot are positive down (a descent has Z rising to 0)")
                    else:
                        msg = (f"{where}'{pos}' and '{rate}' have opposite signs (d{pos}/dt = {k:.3g} x {rate}): one "
                               "of them uses the other sign convention (NED: X north, Y east)")
                    findings.append(Finding("sign", pos, (), msg, {"ratio": k, "fit_r2": fit}))
        if pos == "Z" and not any(f.kind == "sign" and f.channel == "Z" for f in findings):
            # a descent in NED has Z increasing: a steadily falling Z is a climb, or altitude
            dz = float(np.median(v_fd))
            zdot_med = float(np.median(clean["Zdot"][1])) if "Zdot" in clean else None
            if dz < -1.0 and (zdot_med is None or zdot_med < -1.0):
                findings.append(Finding(
                    "z_positive_up", "Z", (),
                    f"{where}'Z' falls by {-dz:.3g} m/s over the record" + ("" if zdot_med is None else
                    f" and 'Zdot' is {zdot_med:.3g} m/s") + ": in NED that is a climb. Is Z the altitude "
                    "(positive up)? NED Z is minus the height above the datum",
                    {"median_dZdt": dz, "median_Zdot": zdot_med}))


def _wind_convention(data: FlightData, clean, findings, where) -> None:
    """A canopy drifts with the air: a drift against the recorded wind suggests a wind given as
    the direction it blows from (meteorological) instead of the air's velocity."""
    if not {"wind_x", "wind_y"} <= set(data.inputs):
        return
    t = np.asarray(data.t, dtype=float)
    drift = []
    for pos in ("X", "Y"):
        rate = _RATE_OF[pos]
        if rate in clean and clean[rate][0].size >= 5:
            drift.append(float(np.mean(clean[rate][1])))
        elif pos in clean and clean[pos][0].size >= 5:
            idx, x = clean[pos]
            drift.append(float((x[-1] - x[0]) / (t[idx][-1] - t[idx][0])))
        else:
            return
    d = np.array(drift)
    w = np.array([float(np.mean(data.inputs["wind_x"])), float(np.mean(data.inputs["wind_y"]))])
    nw, nd = float(np.linalg.norm(w)), float(np.linalg.norm(d))
    if nw < 1.0 or nd < 0.5 * nw:
        return
    cos = float(np.dot(w, d) / (nw * nd))
    if cos < -0.5:
        findings.append(Finding(
            "wind_from", None, (),
            f"{where}the vehicle drifts at ({d[0]:.3g}, {d[1]:.3g}) m/s (north, east) against the mean recorded wind "
            f"({w[0]:.3g}, {w[1]:.3g}) m/s (angle {math.degrees(math.acos(max(-1.0, min(1.0, cos)))):.0f} deg): is the "
            "wind given as the direction it blows FROM? wind_x, wind_y are the air's NED velocity (where it blows to)",
            {"drift": d.tolist(), "mean_wind": w.tolist(), "cos_angle": cos}))


def mask_spikes(data: FlightData, report: PlausibilityReport) -> FlightData:
    """``data`` with every spike of ``report`` marked "not sampled" (NaN), the masked samples
    recorded in ``metadata["masked_spikes"]`` (channel -> 0-based indices).

    Raises:
        ValueError: masking would leave a channel with fewer than 2 samples, or a time row
            with no channel (the dataset's own rules; the message says which).
    """
    if not report.spikes:
        return data
    channels = {k: np.array(v, dtype=float) for k, v in data.channels.items()}
    for name, rows in report.spikes.items():
        channels[name][list(rows)] = np.nan
    # a time row whose only channel was the spike is dropped (FlightData needs one per row)
    keep = ~np.all(np.isnan(np.stack(list(channels.values()), axis=1)), axis=1)
    meta = dict(data.metadata)
    meta["masked_spikes"] = {k: [int(i) for i in v] for k, v in report.spikes.items()}
    if not keep.all():
        meta["dropped_rows"] = [int(i) for i in np.flatnonzero(~keep)]
    return FlightData(t=np.asarray(data.t)[keep], channels={k: v[keep] for k, v in channels.items()},
                      inputs={k: np.asarray(v)[keep] for k, v in data.inputs.items()}, units=dict(data.units),
                      metadata=meta)
