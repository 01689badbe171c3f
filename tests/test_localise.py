"""Localisation of model failures (issue 18): the run of samples, in the order of height, time,
airspeed or heading, where a residual's mean departs from the rest."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import binom

import parasim_jax  # noqa: F401  (float64)
from parasim_jax.diagnose._localise import Segment, localise
from parasim_jax.report._localise_figure import plot_localisation

CHANNELS = ("X", "Y", "Z", "Xdot", "Ydot", "Zdot")
SIGMA = np.array([2.0, 2.0, 1.0, 0.3, 0.3, 0.1])


def _descent(n=121, seed=0):
    """A steady descent of 8 m/s from 1000 m over 120 s, with white residuals of SIGMA."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 120.0, n)
    h = 1000.0 - 8.0 * t
    coords = {"height": h, "time": t, "airspeed": 8.0 + 0.3 * rng.standard_normal(n),
              "heading": rng.uniform(-np.pi, np.pi, n)}
    return rng.standard_normal((n, len(CHANNELS))) * SIGMA, coords


def _interval(p, trials, conf=0.999):
    a = (1 - conf) / 2
    return binom.ppf(a, trials, p) / trials, binom.ppf(1 - a, trials, p) / trials


@pytest.mark.parametrize("shift", [+1.0, -1.0])
def test_a_block_shift_in_a_height_range_is_found_with_its_sign_and_size(shift):
    e, coords = _descent()
    h = coords["height"]
    block = (h <= 600.0) & (h >= 400.0)  # 26 samples
    e[block, 5] += shift * 10 * SIGMA[5]  # Zdot +-1.0 m/s
    loc = localise(e, SIGMA, CHANNELS, coords)
    seg = next(s for s in loc.significant() if s.coordinate == "height")
    assert seg.channel == "Zdot"
    assert abs(seg.hi - 600.0) <= 3 * 8.0 and abs(seg.lo - 400.0) <= 3 * 8.0  # within 3 samples
    assert abs(seg.n - block.sum()) <= 3
    assert abs(seg.mean - shift) < 4 * seg.se and abs(seg.mean_outside) < 0.1
    w = seg.words()
    faster = "faster" if shift > 0 else "slower"
    assert w.startswith(f"between {seg.hi:.0f} and {seg.lo:.0f} m height the descent is ")
    assert f"m/s {faster} than modelled" in w and f"Zdot residual {seg.mean:+.2f} +- {seg.se:.2f} m/s" in w
    assert abs(float(w.split("the descent is ")[1].split(" ")[0]) - 1.0) < 0.1
    assert seg.hi > seg.lo
    # the same samples in time order: one finding each, and the note says they cannot be told apart
    assert any(s.coordinate == "time" and s.channel == "Zdot" for s in loc.significant())
    assert any("one flight cannot tell height from time" in n for n in loc.notes)
    # the strongest findings are the height and time runs of Zdot (a 10-sigma shift also shows, weaker,
    # in the airspeed and heading orders, which scatter the block); no other channel is significant
    assert {(s.channel, s.coordinate) for s in loc.findings[:2]} == {("Zdot", "height"), ("Zdot", "time")}
    assert all(s.statistic < loc.findings[1].statistic for s in loc.findings[2:])
    assert {s.channel for s in loc.significant()} == {"Zdot"}
    assert loc.findings[0].significant and loc.n_tests == 24
    d = json.loads(json.dumps(loc.to_dict()))
    assert d["significant"][0]["channel"] == "Zdot" and d["sentences"][0][0].isupper()


def test_words_have_the_ned_signs():
    def seg(ch, mean, coord="time", lo=10.0, hi=20.0):
        return Segment(ch, coord, lo, hi, 10, mean, 0.1, 0.0, 0.001, True, n_total=100)

    assert "moves north 0.5 m/s faster" in seg("Xdot", 0.5).words()
    assert "moves east 0.5 m/s slower" in seg("Ydot", -0.5).words()
    assert "0.5 m below the prediction" in seg("Z", 0.5).words()
    assert "0.5 m above the prediction" in seg("Z", -0.5).words()
    assert "0.5 m west of the prediction" in seg("Y", -0.5).words()
    assert "the descent is 0.5 m/s slower" in seg("Zdot", -0.5).words()
    assert seg("Zdot", 0.5, "heading", 30.0, 95.0).words().startswith("at headings between 30 and 95 deg")


def test_heading_is_in_degrees_and_airspeed_range_is_found():
    e, coords = _descent(seed=3)
    fast = coords["airspeed"] > 8.2
    e[fast, 3] += 0.6  # Xdot +0.6 m/s at the highest airspeeds
    loc = localise(e, SIGMA, CHANNELS, coords)
    seg = next(s for s in loc.significant() if s.coordinate == "airspeed")
    assert seg.channel == "Xdot" and seg.mean > 0.3 and seg.lo >= 8.0
    assert "at airspeeds between" in seg.words() and "moves north" in seg.words()
    h = [s for s in loc.findings if s.coordinate == "heading"]
    assert h and all(0.0 <= s.lo <= s.hi < 360.0 for s in h)


def test_white_noise_false_alarm_rate_is_the_nominal_level():
    # one channel, one coordinate: `significant` at level 0.05 is the Monte Carlo test itself
    rng = np.random.default_rng(11)
    n, trials, a = 121, 600, 0.05
    t = np.arange(n, dtype=float)
    hits = [localise(rng.standard_normal((n, 1)), [1.0], ["Zdot"], {"time": t}, level=a).findings[0].significant
            for _ in range(trials)]
    lo, hi = _interval(a, trials)
    assert lo <= np.mean(hits) <= hi, (np.mean(hits), (lo, hi))
    # the family: 6 channels x (height, airspeed) at 0.05 -- Bonferroni, at most nominal
    fam = []
    for _ in range(200):
        e, coords = _descent(seed=int(rng.integers(1 << 30)))
        fam.append(bool(localise(e, SIGMA, CHANNELS, {"height": coords["height"], "airspeed": coords["airspeed"]},
                                 level=a).significant()))
    assert np.mean(fam) <= _interval(a, 200)[1]


def test_multi_rate_input_with_nan():
    e, coords = _descent(seed=5)
    mask = np.ones(e.shape, dtype=bool)
    mask[1::2, :3] = False  # positions at half the rate
    e[~mask] = np.nan
    coords["airspeed"][:10] = np.nan
    h = coords["height"]
    e[(h <= 700) & (h >= 500), 2] += 5.0  # Z 5 m below the prediction, 700-500 m
    loc = localise(e, SIGMA, CHANNELS, coords, mask=mask)
    assert {s.n_total for s in loc.findings if s.channel == "Z" and s.coordinate == "height"} == {61}
    assert {s.n_total for s in loc.findings if s.channel == "Zdot" and s.coordinate == "airspeed"} == {111}
    seg = next(s for s in loc.significant() if s.coordinate == "height")
    assert seg.channel == "Z" and "below the prediction" in seg.words() and abs(seg.hi - 700) <= 24
    loc2 = localise(e, SIGMA, CHANNELS, coords)  # the mask defaults to where e is finite
    assert [s.to_dict() for s in loc2.findings] == [s.to_dict() for s in loc.findings]


def test_bad_shapes_name_the_argument():
    e, coords = _descent()
    with pytest.raises(ValueError, match="residuals must be"):
        localise(e[:, 0], SIGMA, CHANNELS, coords)
    with pytest.raises(ValueError, match="sigma"):
        localise(e, SIGMA[:5], CHANNELS, coords)
    with pytest.raises(ValueError, match="sigma"):
        localise(e, -SIGMA, CHANNELS, coords)
    with pytest.raises(ValueError, match="channels"):
        localise(e, SIGMA, CHANNELS[:5], coords)
    with pytest.raises(ValueError, match="'height'"):
        localise(e, SIGMA, CHANNELS, {"height": coords["height"][:-1]})
    with pytest.raises(ValueError, match="mask"):
        localise(e, SIGMA, CHANNELS, coords, mask=np.ones((3, 6), bool))
    with pytest.raises(ValueError, match="level"):
        localise(e, SIGMA, CHANNELS, coords, level=1.5)


def test_it_is_fast():
    import time

    e, coords = _descent(seed=8)
    t0 = time.perf_counter()
    localise(e, SIGMA, CHANNELS, coords, seed=12345)  # a seed no other test used: the null is built
    assert time.perf_counter() - t0 < 2.0


def test_figure(tmp_path):
    e, coords = _descent()
    h = coords["height"]
    e[(h <= 600) & (h >= 400), 5] += 1.0
    loc = localise(e, SIGMA, CHANNELS, coords)
    fig = plot_localisation(e, CHANNELS, coords, loc, SIGMA, path=tmp_path / "loc.png")
    assert (tmp_path / "loc.png").stat().st_size > 10_000
    axes = fig.axes
    assert len(axes) == 12
    zdot_h = axes[5]
    assert zdot_h.get_ylabel() == "" and axes[0].get_ylabel() == "height [m]"
    # the significant segment is shaded on the Zdot panels only (2 patches: band + segment)
    assert len(zdot_h.patches) == 2 and len(axes[4].patches) == 1
    with pytest.raises(ValueError, match="do not match"):
        plot_localisation(e, CHANNELS[:5], coords, loc, SIGMA)
