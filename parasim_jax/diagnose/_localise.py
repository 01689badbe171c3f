"""Where the model fails: the height, time, airspeed or heading range in which a residual's mean
departs from the rest of the record (issue 18).

A whiteness test says *that* a residual is coloured; :func:`localise` says *where*. For each
channel and each coordinate (height, time, airspeed, heading, or any other ``(n,)`` array), the
channel's own samples are ordered by the coordinate and every contiguous run of them (at least
``min_samples`` long, and leaving at least ``min_samples`` outside) is scored by the two-sample
statistic of its mean against the mean of the rest, for residuals standardised by the noise
sigma::

    T(a, b) = (S_in - l S / m) / sqrt(l (m - l) / m),   S_in = sum of z over the run, l its length,

(``z = e / sigma``; m samples in all, S their sum; ``T ~ N(0, 1)`` for one fixed run of white
noise). The run with the largest ``|T|`` is the finding (a scan / epidemic change-point
statistic). Its p-value is Monte Carlo under white Gaussian noise of the same sample count, as
:func:`parasim_jax.diagnose._periodic.spectral_peak` does for its peak:
``p = (1 + #{max|T|_sim >= max|T|_obs}) / (n_sim + 1)``. The null depends only on (m,
min_samples), so it is simulated once per pair and cached (cumulative sums, all runs at once).
Where fewer than 10 simulated maxima reach the observed one, the p-value comes from the tail
``P(M > x) = exp(c0 + 3 log x - x^2 / 2)`` (the ``x^3 phi(x)`` law of a two-parameter scan),
``c0`` fitted to the top 30 % of the simulated maxima, so that a Bonferroni level below
``1 / (n_sim + 1)`` can be reached (0.01 / 24 tests = 4e-4 < 1/1000); those p-values are
marked approximate (``p_from_tail``). Checked against 30 000 white series of 121 samples: at
``|T|`` = 4.5 and 5.0 the fitted tail from 999 series gives 5.3-5.7e-3 and 6.6-7.3e-4 for the
simulated 4.9e-3 and 5.7e-4 (conservative by 10-30 %); at 400 samples 0.7-1.0x.

A finding is ``significant`` when its p-value is below ``level`` divided by the number of
(channel, coordinate) tests (Bonferroni). No separate minimum shift is imposed: at the
Bonferroni level of 6 channels x 4 coordinates the critical ``|T|`` is about 3.9, so a
significant run's mean differs from the rest by at least ``3.9 sigma sqrt(1/l + 1/(m-l))``,
more than ``2 sigma / sqrt(l)`` already.

The same samples ordered by height and by time give nearly the same run in a steady descent
(height is almost linear in time): :class:`Localisation` notes it ("one flight cannot tell
height from time").
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import numpy as np

#: Units and plain words of the usual output channels: (unit, positive words, negative words).
#: NED axes: X north, Y east, Z down; a residual is measured minus predicted.
_CHANNEL_WORDS = {
    "Zdot": ("m/s", "the descent is {a} m/s faster than modelled", "the descent is {a} m/s slower than modelled"),
    "Xdot": ("m/s", "the vehicle moves north {a} m/s faster than modelled",
             "the vehicle moves north {a} m/s slower (or south faster) than modelled"),
    "Ydot": ("m/s", "the vehicle moves east {a} m/s faster than modelled",
             "the vehicle moves east {a} m/s slower (or west faster) than modelled"),
    "X": ("m", "the vehicle is {a} m north of the prediction", "the vehicle is {a} m south of the prediction"),
    "Y": ("m", "the vehicle is {a} m east of the prediction", "the vehicle is {a} m west of the prediction"),
    "Z": ("m", "the vehicle is {a} m below the prediction (lower than modelled)",
          "the vehicle is {a} m above the prediction (higher than modelled)"),
}

#: Coordinate units (heading is given in rad, written in degrees).
_COORD_UNITS = {"height": "m", "time": "s", "airspeed": "m/s", "heading": "deg"}


def _decimals(se: float) -> int:
    if not np.isfinite(se) or se <= 0:
        return 2
    return int(max(0, min(6, -math.floor(math.log10(se)))))


def _p_words(p: float, from_tail: bool) -> str:
    """``"p = 0.003"``; ``"p ~ 2e-06, tail fit"`` beyond the Monte Carlo's resolution."""
    if not from_tail:
        return f"p = {p:.2g}"
    return "p < 1e-12, tail fit" if p < 1e-12 else f"p ~ {p:.1g}, tail fit"


@dataclasses.dataclass(frozen=True)
class Segment:
    """The run of one channel's samples, in the order of one coordinate, whose mean residual
    departs most from the rest.

    Attributes:
        channel, coordinate: the names.
        lo, hi: the coordinate's range over the run (``lo <= hi``; height and airspeed [m],
            [m/s], time [s], heading [deg] in [0, 360)).
        n: the run's sample count (of ``n_total`` samples of the channel with that coordinate).
        mean: the run's mean residual (measured - predicted, the channel's unit); ``se``: its
            standard error ``sigma / sqrt(n)``; ``mean_outside``: the mean residual of the rest.
        statistic: ``|T|`` of the run (see the module docstring).
        p_value: Monte Carlo p-value of the largest ``|T|`` under white Gaussian noise
            (``p_from_tail``: below the Monte Carlo's resolution, from the fitted tail).
        significant: ``p_value`` below the Bonferroni level of the localisation.
        rows: indices of the run's samples in the input arrays (not printed).
    """

    channel: str
    coordinate: str
    lo: float
    hi: float
    n: int
    mean: float
    se: float
    mean_outside: float
    p_value: float
    significant: bool
    statistic: float = float("nan")
    n_total: int = 0
    p_from_tail: bool = False
    rows: tuple = dataclasses.field(default=(), repr=False, compare=False)

    def _range_words(self) -> str:
        c, lo, hi = self.coordinate, self.lo, self.hi
        if c == "height":
            return f"between {hi:.0f} and {lo:.0f} m height"
        if c == "time":
            return f"between {lo:.1f} and {hi:.1f} s"
        if c == "airspeed":
            return f"at airspeeds between {lo:.2f} and {hi:.2f} m/s"
        if c == "heading":
            return f"at headings between {lo:.0f} and {hi:.0f} deg"
        return f"at {c} between {lo:.3g} and {hi:.3g}"

    def words(self) -> str:
        """The finding in plain words with the physical quantity and its sign, e.g. "between 600
        and 400 m height the descent is 1.0 m/s faster than modelled (Zdot residual +1.0 +- 0.1
        m/s, +0.0 elsewhere, p = 0.001)"."""
        d = _decimals(self.se)
        unit, pos, neg = _CHANNEL_WORDS.get(self.channel, ("", "the {c} residual is {a} above the model",
                                                             "the {c} residual is {a} below the model"))
        shift = self.mean - self.mean_outside
        a = f"{abs(self.mean):.{d}f}"
        effect = (pos if self.mean >= 0 else neg).format(a=a, c=self.channel)
        u = f" {unit}" if unit else ""
        detail = (f"{self.channel} residual {self.mean:+.{d}f} +- {self.se:.{d}f}{u}, {self.mean_outside:+.{d}f}{u} "
                  f"elsewhere, a shift of {shift:+.{d}f}{u} over {self.n} of {self.n_total} samples, "
                  f"{_p_words(self.p_value, self.p_from_tail)}")
        return f"{self._range_words()} {effect} ({detail})"

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("rows")
        d["words"] = self.words()
        return {k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in d.items()}


@dataclasses.dataclass
class Localisation:
    """The findings of :func:`localise`.

    Attributes:
        findings: one :class:`Segment` per (channel, coordinate) with enough samples, strongest
            first (smallest p-value, then largest ``|T|``).
        level: the family-wise level; ``n_tests``: the (channel, coordinate) tests it is split
            over; ``n_sim``: Monte Carlo series per sample count; ``min_samples``: the shortest
            run (and the fewest samples left outside it), or ``None`` for the default.
        notes: plain-words remarks (runs that are the same samples in two coordinates).
    """

    findings: list
    level: float
    n_tests: int
    n_sim: int
    min_samples: int | None
    notes: list

    def significant(self) -> list:
        """The significant findings, strongest first."""
        return [s for s in self.findings if s.significant]

    def sentences(self) -> list[str]:
        """The significant findings in words, then the notes; one sentence when nothing is found."""
        sig = self.significant()
        if not sig:
            coords = sorted({s.coordinate for s in self.findings})
            return [f"No range of {', '.join(coords) or 'any coordinate'} where a residual's mean departs from the "
                    f"rest of the record (level {self.level:g} over {self.n_tests} tests)."]
        out = [s.words()[0].upper() + s.words()[1:] + "." for s in sig]
        return out + list(self.notes)

    def summary(self, k: int = 3) -> list[str]:
        """At most ``k`` sentences for a verdict: per channel its strongest significant finding
        (velocity channels first: a velocity offset is the physical quantity; a position
        offset is its integral), written in the coordinate where it is strongest, with the
        range of the same samples in time or height beside it; then one note if the same
        samples form the finding in several coordinates. Empty when nothing is significant."""
        sig = self.significant()
        if not sig:
            return []
        best: dict = {}
        for s in sig:  # strongest first
            best.setdefault(s.channel, s)
        order = sorted(best.values(), key=lambda s: (not s.channel.endswith("dot"), -s.statistic))[:k]
        out, alike = [], False
        for s in order:
            text = s.words()
            same = [o for o in sig if o.channel == s.channel and o.coordinate != s.coordinate
                    and _same_rows(o, s)]
            alike = alike or bool(same)
            other = next((o for o in same if o.coordinate in ("time", "height")), None)
            if other is not None:
                head, _, tail = text.rpartition(" (")
                text = f"{head} (the same samples as {other._range_words()}; {tail}"
            out.append(text[0].upper() + text[1:] + ".")
        if alike:
            out.append("In one steady descent height, time, airspeed and heading order the samples alike, so the "
                       "same range shows in each; another flight (or a different descent profile) would tell "
                       "them apart.")
        return out

    def to_dict(self) -> dict:
        """JSON-safe summary."""
        return {"level": float(self.level), "n_tests": int(self.n_tests), "n_sim": int(self.n_sim),
                "min_samples": self.min_samples, "findings": [s.to_dict() for s in self.findings],
                "significant": [s.to_dict() for s in self.significant()], "notes": list(self.notes),
                "sentences": self.sentences()}


def _same_rows(a: Segment, b: Segment, share: float = 0.8) -> bool:
    ra, rb = set(a.rows), set(b.rows)
    return bool(ra and rb) and len(ra & rb) >= share * max(len(ra), len(rb))


def default_min_samples(m: int) -> int:
    """The shortest run scanned (and the fewest samples left outside it): ``max(5, m // 20)``."""
    return max(5, m // 20)


_PAIRS: dict = {}
_NULL: dict = {}


def _pairs(m: int, k: int):
    """Start and end (exclusive) indices of all runs of length k..m-k in m samples, and
    ``sqrt(l (m - l) / m)``."""
    key = (m, k)
    if key not in _PAIRS:
        a, b = np.triu_indices(m + 1, k=k)
        keep = (b - a) <= m - k
        a, b = a[keep], b[keep]
        ln = (b - a).astype(float)
        _PAIRS[key] = (a, b, ln, np.sqrt(ln * (m - ln) / m))
    return _PAIRS[key]


def _scan(Z: np.ndarray, k: int):
    """``max |T|`` of each row of ``Z (B, m)`` (standardised residuals) and the index of its run."""
    B, m = Z.shape
    a, b, ln, den = _pairs(m, k)
    C = np.concatenate([np.zeros((B, 1)), np.cumsum(Z, axis=1)], axis=1)
    T = np.abs((C[:, b] - C[:, a] - ln * (C[:, m:] / m)) / den)
    i = np.argmax(T, axis=1)
    return T[np.arange(B), i], i


#: Power of ``x`` in the tail law ``P(max |T| > x) ~ C x^3 phi(x)`` of a two-parameter scan
#: (start and length of the run) of Gaussian noise (Siegmund & Venkatraman's approximation).
#: Only ``C`` is fitted: fitting the power too is at the mercy of the few largest of 999 maxima.
TAIL_POWER = 3.0


def _null(m: int, k: int, n_sim: int, seed: int):
    """Sorted simulated ``max |T|`` of white Gaussian noise and the log-constant ``c0`` of the
    tail ``P(M > x) = exp(c0 + 3 log x - x^2 / 2)`` fitted to the top 30 % of them."""
    key = (m, k, n_sim, seed)
    if key not in _NULL:
        rng = np.random.default_rng([seed, m, k, 18])
        chunk = max(1, int(1_000_000 // max(1, _pairs(m, k)[0].size)))
        sims = np.concatenate([_scan(rng.standard_normal((min(chunk, n_sim - i), m)), k)[0]
                               for i in range(0, n_sim, chunk)])
        s = np.sort(sims)[::-1]
        K = max(10, int(0.3 * n_sim))
        x = s[:K]
        surv = np.arange(1, K + 1) / (n_sim + 1)
        c0 = float(np.mean(np.log(surv) + 0.5 * x * x - TAIL_POWER * np.log(x)))
        _NULL[key] = (np.sort(sims), c0)
    return _NULL[key]


def _p_value(t_obs: float, m: int, k: int, n_sim: int, seed: int) -> tuple[float, bool]:
    """Monte Carlo p-value of ``max |T| = t_obs``; from the fitted tail where fewer than 10 of
    the simulated maxima reach it (then also True)."""
    sims, c0 = _null(m, k, n_sim, seed)
    cnt = sims.size - int(np.searchsorted(sims, t_obs, side="left"))
    if cnt >= 10:
        return (1 + cnt) / (n_sim + 1), False
    tail = math.exp(c0 + TAIL_POWER * math.log(max(t_obs, 1e-12)) - 0.5 * t_obs * t_obs)
    return float(min((1 + cnt) / (n_sim + 1), tail)), True


def localise(
    residuals: np.ndarray,
    sigma: Sequence[float],
    channels: Sequence[str],
    coords: Mapping[str, np.ndarray],
    *,
    mask: np.ndarray | None = None,
    level: float = 0.01,
    n_sim: int = 999,
    seed: int = 0,
    min_samples: int | None = None,
) -> Localisation:
    """Find, per channel and coordinate, the range where the residual's mean departs from the rest.

    Args:
        residuals: ``(n, k)`` measured minus predicted, in each channel's unit (m, m/s); NaN
            where a sample is missing.
        sigma: ``(k,)`` noise standard deviation of each channel (same units), > 0; the residuals
            are standardised by it, and the null hypothesis is white Gaussian noise of that sigma.
        channels: the ``k`` channel names (``"X", "Y", "Z", "Xdot", "Ydot", "Zdot"`` get words
            in NED terms; others a generic sentence).
        coords: ``{name: (n,)}``, any of ``"height"`` [m], ``"time"`` [s], ``"airspeed"`` [m/s],
            ``"heading"`` [rad; wrapped to [0, 2 pi) and written in degrees], or other names;
            NaN where unknown (those samples are left out of that coordinate's scan).
        mask: ``(n, k)`` bool, True where channel j was sampled (multi-rate data); default: where
            the residual is finite.
        level: family-wise level; Bonferroni over the (channel, coordinate) tests.
        n_sim: white-noise series of the Monte Carlo null per sample count (>= 99).
        seed: seed of the Monte Carlo.
        min_samples: the shortest run scanned, and the fewest samples left outside it
            (default :func:`default_min_samples` of the sample count, ``max(5, m // 20)``).

    Returns:
        :class:`Localisation`; a (channel, coordinate) with fewer than ``2 min_samples + 1``
        samples is skipped.

    Raises:
        ValueError: a ``residuals`` that is not 2-D, a ``sigma``, ``channels``, ``mask`` or
            coordinate whose shape does not match it (the message names the argument), a
            ``sigma`` that is not finite and positive, a ``level`` outside (0, 1), ``n_sim < 99``.
    """
    e = np.asarray(residuals, dtype=float)
    if e.ndim != 2:
        raise ValueError(f"localise: residuals must be (n, k), got shape {e.shape}")
    n, kch = e.shape
    channels = tuple(channels)
    if len(channels) != kch:
        raise ValueError(f"localise: channels has {len(channels)} names but residuals has {kch} columns")
    sig = np.asarray(sigma, dtype=float)
    if sig.shape != (kch,):
        raise ValueError(f"localise: sigma must have shape ({kch},) (one per channel), got {sig.shape}")
    if not np.all(np.isfinite(sig) & (sig > 0)):
        raise ValueError(f"localise: sigma must be finite and > 0, got {sig.tolist()}")
    if mask is None:
        mask = np.isfinite(e)
    else:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != e.shape:
            raise ValueError(f"localise: mask has shape {mask.shape}, residuals {e.shape}")
        if np.any(~np.isfinite(e[mask])):
            raise ValueError("localise: residuals are NaN or inf where mask says a sample exists")
    cs = {}
    for name, v in coords.items():
        v = np.asarray(v, dtype=float)
        if v.shape != (n,):
            raise ValueError(f"localise: coordinate {name!r} has shape {v.shape}, expected ({n},)")
        cs[name] = np.mod(v, 2 * np.pi) * (180.0 / np.pi) if name == "heading" else v
    if not 0.0 < level < 1.0:
        raise ValueError(f"localise: level must be in (0, 1), got {level}")
    if n_sim < 99:
        raise ValueError(f"localise: n_sim must be >= 99, got {n_sim}")

    raw = []
    for j, ch in enumerate(channels):
        for name, v in cs.items():
            rows = np.flatnonzero(mask[:, j] & np.isfinite(v))
            m = rows.size
            k = default_min_samples(m) if min_samples is None else int(min_samples)
            if k < 1 or m < 2 * k + 1:
                continue
            order = rows[np.argsort(v[rows], kind="stable")]
            z = e[order, j] / sig[j]
            t_obs, i = _scan(z[None, :], k)
            a, b = int(_pairs(m, k)[0][i[0]]), int(_pairs(m, k)[1][i[0]])
            # a run touching an end and its complement give the same |T|: report the shorter one,
            # the part that departs from the majority
            if a == 0 and m - b < b:
                a, b = b, m
            elif b == m and a < m - a:
                a, b = 0, a
            p, from_tail = _p_value(float(t_obs[0]), m, k, n_sim, seed)
            inside = e[order[a:b], j]
            outside = np.concatenate([e[order[:a], j], e[order[b:], j]])
            cv = v[order[a:b]]
            raw.append(dict(channel=ch, coordinate=name, lo=float(np.min(cv)), hi=float(np.max(cv)), n=int(b - a),
                            mean=float(np.mean(inside)), se=float(sig[j] / math.sqrt(b - a)),
                            mean_outside=float(np.mean(outside)), p_value=p, statistic=float(t_obs[0]),
                            n_total=int(m), p_from_tail=from_tail, rows=tuple(int(r) for r in np.sort(order[a:b]))))
    n_tests = max(1, len(raw))
    findings = [Segment(significant=bool(r["p_value"] < level / n_tests), **r) for r in raw]
    order_c = {c: i for i, c in enumerate(cs)}
    findings.sort(key=lambda s: (float(f"{s.p_value:.9g}"), -round(s.statistic, 9), order_c[s.coordinate]))
    notes = []
    sig_f = [s for s in findings if s.significant]
    for i1, s1 in enumerate(sig_f):
        for s2 in sig_f[i1 + 1:]:
            if s1.channel != s2.channel:
                continue
            r1, r2 = set(s1.rows), set(s2.rows)
            if len(r1 & r2) >= 0.8 * len(r1 | r2):
                a_, b_ = sorted((s1.coordinate, s2.coordinate), key=lambda c: (c != "height", c))
                notes.append(f"{s1.channel}: the {s1.coordinate} segment ({s1._range_words()}) and the "
                             f"{s2.coordinate} segment ({s2._range_words()}) are the same samples; one flight cannot "
                             f"tell {a_} from {b_}.")
    return Localisation(findings=findings, level=float(level), n_tests=n_tests, n_sim=int(n_sim),
                        min_samples=min_samples, notes=notes)
