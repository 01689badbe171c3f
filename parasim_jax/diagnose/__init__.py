"""Find what the model is missing: residual analysis, identifiability, and the ranking of
candidate physical effects (score tests, refits, a library-independent force hint)."""

from ._hint import FEATURE_MEANING as FEATURE_MEANING, ForceHint as ForceHint, force_hint as force_hint, stlsq as stlsq
from ._identifiability import Identifiability as Identifiability, identifiability as identifiability
from ._residuals import (
    REGRESSOR_DESCRIPTIONS as REGRESSOR_DESCRIPTIONS,
    ChannelStats as ChannelStats,
    ResidualAnalysis as ResidualAnalysis,
    analyse_residuals as analyse_residuals,
)
from ._search import (
    CandidateModels as CandidateModels,
    CandidateResult as CandidateResult,
    Diagnosis as Diagnosis,
    ModelFit as ModelFit,
    diagnose as diagnose,
    verdict as verdict,
)
from ._stats import acf as acf, ccf as ccf, chi2_sf as chi2_sf, ljung_box as ljung_box, noise_sigma as noise_sigma
from ._localise import Localisation as Localisation, Segment as Segment, localise as localise
from ._nonparametric import (
    AirProfile as AirProfile,
    ForceProfile as ForceProfile,
    air_profile as air_profile,
    force_profile as force_profile,
    height_profile_effect as height_profile_effect,
    time_force_effect as time_force_effect,
)
