"""Parameter estimation: named parameters (Eqn 19), the PEM cost (Eqns 20-22), constrained
SPSA with multistart, and the paper's 40-start study."""

from ._cost import PEMCost as PEMCost, make_pem_cost as make_pem_cost
from ._parameters import (
    INITIAL_STATE_NAMES as INITIAL_STATE_NAMES,
    MODEL_PARAMETER_NAMES as MODEL_PARAMETER_NAMES,
    PAPER_BOUNDS as PAPER_BOUNDS,
    Parameter as Parameter,
    ParameterSpace as ParameterSpace,
    paper_parameters as paper_parameters,
)
from ._spsa import (
    AbstractPerturbation as AbstractPerturbation,
    GainSchedule as GainSchedule,
    Rademacher as Rademacher,
    SPSA as SPSA,
    SPSAHistory as SPSAHistory,
    SPSAResult as SPSAResult,
    SPSAState as SPSAState,
    minimize as minimize,
    multistart as multistart,
)
from ._study import (
    PAPER_TABLE1 as PAPER_TABLE1,
    StudyConfig as StudyConfig,
    StudyResult as StudyResult,
    find_outliers as find_outliers,
    initial_guesses as initial_guesses,
    run_study as run_study,
    table1 as table1,
)
