"""Periodicity in residuals: moved to :mod:`parasim_jax._signal` (pure signal analysis, which the
descent fit in :mod:`parasim_jax.estimate` uses too); the names are kept importable from here."""

from .._signal import (  # noqa: F401
    _NULL_PEAKS as _NULL_PEAKS,
    MIN_PERIOD as MIN_PERIOD,
    _frequencies as _frequencies,
    _null_peaks as _null_peaks,
    _periodogram as _periodogram,
    p_text as p_text,
    spectral_peak as spectral_peak,
)
