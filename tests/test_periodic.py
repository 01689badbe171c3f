"""The residual periodicity test: finds a known sinusoid; its false-alarm rate by simulation."""

import numpy as np

from parasim_jax.diagnose._periodic import spectral_peak


def test_finds_a_known_period_and_amplitude_on_irregular_times():
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0, 60, 60))
    x = 5.0 * np.sin(2 * np.pi * t / 12.5 + 0.3) + rng.normal(0, 0.5, t.size)
    pk = spectral_peak(t, x)
    assert abs(pk["period_s"] - 12.5) < 0.5
    assert abs(pk["amplitude"] - 5.0) < 0.4
    assert pk["p_value"] <= 0.01


def test_false_alarm_rate_matches_the_level_on_white_noise():
    # 1000 white series: at the 5 % level about 50 are called periodic (binomial 99.9 % range 29-74)
    rng = np.random.default_rng(1)
    t = np.arange(57.0)
    hits = sum(spectral_peak(t, rng.normal(size=t.size), n_sim=99, seed=i)["p_value"] <= 0.05 for i in range(1000))
    assert 29 <= hits <= 74, hits


def test_too_short_records_give_none():
    assert spectral_peak(np.arange(5.0), np.zeros(5)) is None
