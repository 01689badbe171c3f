"""Flight-data and input-file I/O with validation (CSV + JSON sidecar, see DESIGN.md), and
seeded synthetic flight tests."""

from ._flightdata import (
    FORMAT as FORMAT,
    INPUT_NAMES as INPUT_NAMES,
    PAPER_CHANNELS as PAPER_CHANNELS,
    STANDARD_UNITS as STANDARD_UNITS,
    FlightData as FlightData,
    read_flight_data as read_flight_data,
    write_flight_data as write_flight_data,
)
from ._plausibility import (
    Finding as Finding,
    PlausibilityReport as PlausibilityReport,
    check_plausibility as check_plausibility,
    mask_spikes as mask_spikes,
)
from ._synthetic import (
    GENERATOR_VERSION as GENERATOR_VERSION,
    INITIAL_STATE_NAMES as INITIAL_STATE_NAMES,
    PAPER_BOUNDS as PAPER_BOUNDS,
    TRUE_PARAMS as TRUE_PARAMS,
    GPSNoise as GPSNoise,
    gauss_markov as gauss_markov,
    make_synthetic_flight as make_synthetic_flight,
    make_synthetic_campaign as make_synthetic_campaign,
    noise_floor as noise_floor,
    read_truth as read_truth,
    release_state as release_state,
    synthetic_wind as synthetic_wind,
    true_params as true_params,
    true_wind as true_wind,
    true_effects as true_effects,
    true_y0 as true_y0,
    write_truth as write_truth,
)
from ._wind_io import load_wind_csv as load_wind_csv
