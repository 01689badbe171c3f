"""Parameter estimation: named parameters (Eqn 19), the PEM cost (Eqns 20-22), constrained
SPSA with multistart, the paper's 40-start study, gradient-based estimators through
autodiff, and the SPSA-vs-autodiff comparison."""

from ._cost import PEMCost as PEMCost, make_pem_cost as make_pem_cost
from ._parameters import (
    INITIAL_STATE_NAMES as INITIAL_STATE_NAMES,
    MODEL_PARAMETER_NAMES as MODEL_PARAMETER_NAMES,
    PAPER_BOUNDS as PAPER_BOUNDS,
    Parameter as Parameter,
    effect_parameters as effect_parameters,
    ParameterSpace as ParameterSpace,
    paper_parameters as paper_parameters,
)
from ._spsa import (
    AbstractPerturbation as AbstractPerturbation,
    Blocking as Blocking,
    CurvatureScaling as CurvatureScaling,
    GainCalibration as GainCalibration,
    GainSchedule as GainSchedule,
    Rademacher as Rademacher,
    SPSA as SPSA,
    SPSAHistory as SPSAHistory,
    SPSAResult as SPSAResult,
    SPSAState as SPSAState,
    TailAveraging as TailAveraging,
    minimize as minimize,
    multistart as multistart,
)
from ._study import (
    PAPER_TABLE1 as PAPER_TABLE1,
    StudyConfig as StudyConfig,
    StudyResult as StudyResult,
    find_outliers as find_outliers,
    initial_guesses as initial_guesses,
    polish_study as polish_study,
    run_study as run_study,
    table1 as table1,
)
from ._gradient import (
    LOSSES as LOSSES,
    STOP_MESSAGES as STOP_MESSAGES,
    AbstractEstimator as AbstractEstimator,
    BoundedLBFGS as BoundedLBFGS,
    FitHistory as FitHistory,
    FitResult as FitResult,
    FitState as FitState,
    LeastSquaresFit as LeastSquaresFit,
    ProjectedAdam as ProjectedAdam,
    active_mask as active_mask,
    fit as fit,
    fit_multistart as fit_multistart,
    robust_cost as robust_cost,
)
from ._campaign import (
    Campaign as Campaign,
    CampaignResult as CampaignResult,
    fit_campaign as fit_campaign,
    make_campaign as make_campaign,
)
from ._compare import (
    METHODS as METHODS,
    CompareConfig as CompareConfig,
    CompareResult as CompareResult,
    MethodRun as MethodRun,
    compare_methods as compare_methods,
    measure_equivalents as measure_equivalents,
)
